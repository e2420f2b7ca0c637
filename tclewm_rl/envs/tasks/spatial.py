"""The ``spatial`` suite (LIBERO-Spatial-shaped): the same five objects in ten layouts.

Every task holds two identical black blocks (``block_a``, the target, and ``block_b``, its twin), a
white plate, a blue bowl and a yellow can. Only the target's *spatial relation* to the other objects
tells the two blocks apart ("pick up the black block between the bowl and the plate and place it on
the plate"), so a policy must read the layout and the instruction. Each task has two layout variants
(mirrored in y where the relation allows it, shifted in x for left/right relations) and every object
is jittered by +-2 cm (blocks also in yaw) per episode.
"""

from __future__ import annotations

from tclewm_rl.envs import experts
from tclewm_rl.envs.objects import COLORS, Block, Bowl, Cylinder, Plate
from tclewm_rl.envs.predicates import On
from tclewm_rl.envs.tasks.base import ChoiceLayout, Place, RegionLayout, TaskSpec

OBJECTS = (
    Block("block_a", rgba=COLORS["black"]),
    Block("block_b", rgba=COLORS["black"]),
    Plate("plate", rgba=COLORS["white"], radius=0.07),
    Bowl("bowl", rgba=COLORS["blue"], radius=0.065),
    Cylinder("can", rgba=COLORS["yellow"]),
)
JITTER = 0.02
BLOCK_YAW = (-0.7, 0.7)
MAX_STEPS = 220


def _layout(
    nominal: dict[str, tuple[float, float]], *, dx: float = 0.0, mirror: bool = False
) -> RegionLayout:
    regions = {}
    for name, (x, y) in nominal.items():
        x, y = x + dx, (-y if mirror else y)
        yaw = BLOCK_YAW if name.startswith("block") else (0.0, 0.0)
        regions[name] = Place(x=(x - JITTER, x + JITTER), y=(y - JITTER, y + JITTER), yaw=yaw)
    return RegionLayout(regions, gap=0.03)


def _task(
    name: str, relation: str, nominal: dict[str, tuple[float, float]], *, lateral: bool = False
) -> TaskSpec:
    variants = [_layout(nominal), _layout(nominal, dx=-0.03) if lateral else _layout(nominal, mirror=True)]
    return TaskSpec(
        suite="spatial",
        name=name,
        language=f"pick up the black block {relation} and place it on the plate",
        objects=OBJECTS,
        layout=ChoiceLayout(variants),
        success=On("block_a", "plate"),
        target="block_a",
        max_steps=MAX_STEPS,
        expert=lambda task, rng: experts.pick_and_place(task, "block_a", "plate", rng),
    )


# Nominal (x, y) per object; +x away from the robot, +y the robot's left.
TASKS: list[TaskSpec] = [
    _task("pick_block_between_bowl_and_plate", "between the bowl and the plate", {
        "bowl": (0.45, 0.20), "plate": (0.45, -0.16), "block_a": (0.45, 0.02),
        "block_b": (0.64, -0.06), "can": (0.66, 0.15)}),
    _task("pick_block_next_to_can", "next to the can", {
        "can": (0.62, -0.18), "block_a": (0.62, -0.08), "block_b": (0.42, 0.20),
        "bowl": (0.62, 0.15), "plate": (0.42, -0.04)}),
    _task("pick_block_left_of_bowl", "on the left of the bowl", {
        "bowl": (0.56, 0.0), "block_a": (0.56, 0.13), "block_b": (0.56, -0.13),
        "plate": (0.41, -0.20), "can": (0.68, 0.22)}, lateral=True),
    _task("pick_block_right_of_bowl", "on the right of the bowl", {
        "bowl": (0.56, 0.0), "block_a": (0.56, -0.13), "block_b": (0.56, 0.13),
        "plate": (0.41, 0.20), "can": (0.68, -0.22)}, lateral=True),
    _task("pick_block_in_front_of_plate", "in front of the plate", {
        "plate": (0.61, 0.13), "block_a": (0.43, 0.13), "bowl": (0.62, -0.14),
        "block_b": (0.43, -0.14), "can": (0.41, 0.0)}),
    _task("pick_block_behind_bowl", "behind the bowl", {
        "bowl": (0.47, -0.13), "block_a": (0.64, -0.13), "plate": (0.46, 0.14),
        "block_b": (0.64, 0.14), "can": (0.41, 0.01)}),
    _task("pick_block_closest_to_robot", "closest to the robot", {
        "block_a": (0.41, 0.04), "block_b": (0.66, -0.06), "plate": (0.52, -0.18),
        "bowl": (0.55, 0.17), "can": (0.67, 0.07)}),
    _task("pick_block_farthest_from_robot", "farthest from the robot", {
        "block_a": (0.66, -0.06), "block_b": (0.41, 0.04), "plate": (0.52, -0.18),
        "bowl": (0.55, 0.17), "can": (0.67, 0.07)}),
    _task("pick_block_between_can_and_bowl", "between the can and the bowl", {
        "can": (0.62, -0.20), "bowl": (0.62, 0.14), "block_a": (0.62, -0.04),
        "plate": (0.42, -0.08), "block_b": (0.42, 0.16)}),
    _task("pick_block_next_to_plate", "next to the plate", {
        "plate": (0.45, -0.12), "block_a": (0.45, 0.04), "bowl": (0.62, 0.17),
        "block_b": (0.62, 0.01), "can": (0.67, -0.18)}),
]  # fmt: skip
