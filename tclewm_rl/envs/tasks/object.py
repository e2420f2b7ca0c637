"""The ``object`` suite (LIBERO-Object-shaped): many different grocery items, pick the named one.

Every task's scene holds the named target, four distractor groceries and a wicker-coloured basket
(a fixture). The ten targets are LIBERO-Object's ten items, rebuilt from MuJoCo primitives with
distinct colours and shapes: cans and bottles are :class:`~tclewm_rl.envs.objects.Cylinder` s of
different radii/heights, cartons and boxes are :class:`~tclewm_rl.envs.objects.Block` s of
different proportions. The instruction is always "pick up the <item> and place it in the basket",
so the language (and the appearance of the item) is the only thing telling tasks apart.

Initial states: the basket stands on the left or the right half of the workspace (a
:class:`~tclewm_rl.envs.tasks.base.ChoiceLayout` of two variants), and the five groceries are
scattered uniformly over the whole workspace, re-drawn until every footprint is ``_GAP`` clear of
the others and of the basket. Boxes are yawed within ``±_BOX_YAW`` so the gripper always closes
across their short side.

The expert is :func:`carry_to_basket`: :func:`~tclewm_rl.envs.experts.pick`, a transfer at a safe
height over the basket (the straight-line carry of ``pick_and_place`` descends while moving and can
clip tall bottles standing next to the basket), then :func:`~tclewm_rl.envs.experts.place_in`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np

from tclewm_rl.envs import experts
from tclewm_rl.envs.objects import COLORS, Basket, Block, Cylinder, SceneObject
from tclewm_rl.envs.predicates import In
from tclewm_rl.envs.tasks.base import ChoiceLayout, Place, Pose2D, TaskSpec

SUITE = "object"
BASKET = "basket"

# Grocery catalogue (LIBERO-Object's items). Blocks: size = half sizes, the short side along the
# local y axis (the gripper closes along it at yaw 0).
GROCERIES: dict[str, SceneObject] = {
    o.name: o
    for o in (
        Cylinder("alphabet_soup", rgba=COLORS["gray"], radius=0.025, half_height=0.032, mass=0.12),
        Block("cream_cheese", rgba=COLORS["cyan"], size=(0.026, 0.018, 0.015), mass=0.06),
        Cylinder("salad_dressing", rgba=COLORS["green"], radius=0.019, half_height=0.045, mass=0.1),
        Cylinder("bbq_sauce", rgba=COLORS["brown"], radius=0.021, half_height=0.04, mass=0.1),
        Cylinder("ketchup", rgba=COLORS["red"], radius=0.018, half_height=0.048, mass=0.1),
        Cylinder("tomato_sauce", rgba=COLORS["pink"], radius=0.028, half_height=0.025, mass=0.1),
        Block("butter", rgba=COLORS["yellow"], size=(0.03, 0.017, 0.015), mass=0.06),
        Block("milk", rgba=COLORS["white"], size=(0.021, 0.021, 0.038), mass=0.1),
        Block("chocolate_pudding", rgba=COLORS["purple"], size=(0.02, 0.02, 0.016), mass=0.06),
        Block("orange_juice", rgba=COLORS["orange"], size=(0.021, 0.021, 0.04), mass=0.1),
    )
}

# Each task's four distractors (fixed per task, like LIBERO-Object's per-task scenes; every item
# appears as a distractor in four tasks).
DISTRACTORS: dict[str, tuple[str, ...]] = {
    "alphabet_soup": ("cream_cheese", "ketchup", "butter", "orange_juice"),
    "cream_cheese": ("alphabet_soup", "bbq_sauce", "milk", "tomato_sauce"),
    "salad_dressing": ("alphabet_soup", "chocolate_pudding", "butter", "tomato_sauce"),
    "bbq_sauce": ("salad_dressing", "milk", "cream_cheese", "orange_juice"),
    "ketchup": ("bbq_sauce", "tomato_sauce", "chocolate_pudding", "cream_cheese"),
    "tomato_sauce": ("ketchup", "butter", "salad_dressing", "milk"),
    "butter": ("alphabet_soup", "ketchup", "chocolate_pudding", "orange_juice"),
    "milk": ("butter", "salad_dressing", "bbq_sauce", "alphabet_soup"),
    "chocolate_pudding": ("milk", "orange_juice", "ketchup", "salad_dressing"),
    "orange_juice": ("chocolate_pudding", "tomato_sauce", "bbq_sauce", "cream_cheese"),
}

_BASKET_RGBA = (0.72, 0.56, 0.36, 1.0)  # wicker
_GAP = 0.045  # clearance between footprints: room for the open fingers around any item
_BOX_YAW = 0.6  # |yaw| of boxes < pi/4: the grasp closes across the short side
_ITEMS_X, _ITEMS_Y = (0.38, 0.68), (-0.28, 0.28)
_BASKET_X, _BASKET_Y = (0.46, 0.60), (0.13, 0.19)  # mirrored in y for the right-hand variant


def _item_place(obj: SceneObject) -> Place:
    yaw = (-_BOX_YAW, _BOX_YAW) if isinstance(obj, Block) else (-np.pi, np.pi)
    return Place(x=_ITEMS_X, y=_ITEMS_Y, yaw=yaw)


@dataclasses.dataclass(frozen=True)
class ScatterLayout:
    """Objects placed one after another, each re-drawn in its :class:`Place` until its footprint
    is ``gap`` clear of those already placed (a joint rejection of six objects, as
    :class:`~tclewm_rl.envs.tasks.base.RegionLayout` does, almost never succeeds) and its centre
    within ``max_reach`` of the robot base (the workspace's far corners, ~0.73 m away, are out of
    reach of a top-down grasp: measured, the tool stalls ~3 cm short at 0.70 m).

    Examples:
        >>> region = Place(x=(0.4, 0.6), y=(-0.2, 0.2))
        >>> objs = {n: Block(n) for n in "ab"}
        >>> p = ScatterLayout({"a": region, "b": region}).sample(np.random.default_rng(0), objs)
        >>> d = math.hypot(p["a"].x - p["b"].x, p["a"].y - p["b"].y)
        >>> bool(d >= 2 * objs["a"].footprint_radius + 0.04)
        True
    """

    regions: Mapping[str, Place]
    gap: float = 0.04
    max_reach: float = 0.67  # max horizontal distance of an object centre from the robot base [m]
    tries_per_object: int = 200
    restarts: int = 50

    def __post_init__(self):
        if self.max_reach <= 0.35:
            raise ValueError(
                f"ScatterLayout max_reach={self.max_reach} must exceed 0.35 m (the workspace edge)"
            )

    def sample(self, rng: np.random.Generator, objects: Mapping[str, SceneObject]) -> dict[str, Pose2D]:
        for _ in range(self.restarts):
            poses: dict[str, Pose2D] = {}
            for name, place in self.regions.items():
                r = objects[name].footprint_radius + self.gap
                for _ in range(self.tries_per_object):
                    p = place.sample(rng)
                    if math.hypot(p.x, p.y) > self.max_reach:
                        continue
                    if all(math.hypot(p.x - q.x, p.y - q.y) >= r + objects[n].footprint_radius
                           for n, q in poses.items()):  # fmt: skip
                        poses[name] = p
                        break
                else:
                    break
            if len(poses) == len(self.regions):
                return poses
        raise RuntimeError(
            f"ScatterLayout could not place {list(self.regions)} {self.gap} m apart in {self.restarts} "
            "restarts; widen the regions or reduce gap"
        )


def _layout(items: tuple[SceneObject, ...]) -> ChoiceLayout:
    variants = []
    for side in (1.0, -1.0):
        y = tuple(sorted(side * v for v in _BASKET_Y))
        regions = {BASKET: Place(x=_BASKET_X, y=y)}
        regions.update({o.name: _item_place(o) for o in items})
        variants.append(ScatterLayout(regions, gap=_GAP))
    return ChoiceLayout(variants)


def carry_to_basket(task: TaskSpec, obj: str, rng: np.random.Generator, container: str = BASKET):
    """Pick ``obj``, carry it level at a safe height until it is over ``container``, drop it in.
    Returns the :class:`~tclewm_rl.envs.experts.Plan`.

    The carry height keeps the held item's bottom 4-6 cm above the tallest thing in the scene, so
    it never clips a standing bottle on the way.
    """
    style = experts.Style.sample(rng)
    gz, _ = experts.grasp_point(task, obj)
    tallest = max(o.height for o in task.objects if o.name != obj)
    carry_z = tallest + gz + float(rng.uniform(0.04, 0.06))  # tool height of the transfer
    lift = max(0.08, carry_z - gz)  # the tool starts ~gz above the table
    off = rng.normal(0.0, 0.01, 2)

    def over(o):
        p, _ = o.pose(container)
        return np.array([p[0] + off[0], p[1] + off[1], carry_z]), experts.yaw_of_tool(o.ee_quat)

    transfer = experts.MoveTo(over, grip=experts.CLOSE, speed=style.speed, tol=0.02, max_steps=120,
                              noise=style.noise, rng=rng)  # fmt: skip
    pick = experts.pick(task, obj, rng, style, lift=lift)
    return experts.Plan(pick + [transfer] + experts.place_in(task, obj, container, rng, style))


def _task(target: str, max_steps: int) -> TaskSpec:
    items = (GROCERIES[target],) + tuple(GROCERIES[d] for d in DISTRACTORS[target])
    basket = Basket(BASKET, rgba=_BASKET_RGBA, inner_half=(0.075, 0.075), wall_height=0.06)
    item = target.replace("_", " ")
    return TaskSpec(
        suite=SUITE,
        name=f"pick_{target}_place_basket",
        language=f"pick up the {item} and place it in the basket",
        objects=items + (basket,),
        layout=_layout(items),
        success=In(target, BASKET),
        target=target,
        max_steps=max_steps,
        expert=lambda task, rng: carry_to_basket(task, target, rng),
    )


TASKS: list[TaskSpec] = [_task(name, 280) for name in GROCERIES]
