"""Task specification: what a task is made of, independent of the simulator.

A task is a frozen :class:`TaskSpec`. Suites are modules ``tclewm_rl.envs.tasks.<suite>`` that
expose ``TASKS: list[TaskSpec]`` (order = ``task_id``). Example (a complete task)::

    from tclewm_rl.envs import experts
    from tclewm_rl.envs.objects import COLORS, Block, Plate
    from tclewm_rl.envs.predicates import On
    from tclewm_rl.envs.tasks.base import Place, RegionLayout, TaskSpec

    TASK = TaskSpec(
        suite="demo",
        name="put_red_block_on_plate",
        language="put the red block on the plate",
        objects=(Block("red_block", rgba=COLORS["red"]), Plate("plate", rgba=COLORS["white"])),
        layout=RegionLayout({
            "red_block": Place(x=(0.40, 0.50), y=(-0.20, 0.0), yaw=(-0.8, 0.8)),
            "plate": Place(x=(0.50, 0.62), y=(0.05, 0.22)),
        }),
        success=On("red_block", "plate"),
        target="red_block",
        max_steps=220,
        expert=lambda task, rng: experts.pick_and_place(task, "red_block", "plate", rng),
    )
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

import numpy as np

from tclewm_rl.envs.objects import SceneObject
from tclewm_rl.envs.predicates import Predicate
from tclewm_rl.envs.scene import WORKSPACE


@dataclasses.dataclass(frozen=True)
class Pose2D:
    """Placement of an object: position (x, y), yaw [rad] and the height of its origin (bottom face;
    0 = on the table; set it to start an object on top of another one)."""

    x: float
    y: float
    yaw: float = 0.0
    z: float = 0.0


@dataclasses.dataclass(frozen=True)
class Place:
    """Uniform placement region for one object (world frame, metres / radians).

    Examples:
        >>> Place(x=(0.4, 0.5), y=(0.0, 0.1)).sample(np.random.default_rng(0)).x > 0.39
        True
        >>> Place(x=(0.1, 0.2), y=(0.0, 0.1))
        Traceback (most recent call last):
        ...
        ValueError: Place x=(0.1, 0.2), y=(0.0, 0.1) must lie in the workspace x (0.35, 0.72), y (-0.3, 0.3)
    """

    x: tuple[float, float]
    y: tuple[float, float]
    yaw: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        (wx0, wx1), (wy0, wy1) = WORKSPACE
        if not (wx0 <= self.x[0] <= self.x[1] <= wx1 and wy0 <= self.y[0] <= self.y[1] <= wy1):
            raise ValueError(
                f"Place x={self.x}, y={self.y} must lie in the workspace x {WORKSPACE[0]}, y {WORKSPACE[1]}"
            )
        if self.yaw[0] > self.yaw[1]:
            raise ValueError(f"Place yaw={self.yaw} must be (low, high) with low <= high")

    def sample(self, rng: np.random.Generator) -> Pose2D:
        return Pose2D(float(rng.uniform(*self.x)), float(rng.uniform(*self.y)), float(rng.uniform(*self.yaw)))


class Layout(Protocol):
    """Samples planar poses for every object (the randomized part of the initial state)."""

    def sample(self, rng: np.random.Generator, objects: Mapping[str, SceneObject]) -> dict[str, Pose2D]: ...


def _separated(poses: Mapping[str, Pose2D], objects: Mapping[str, SceneObject], gap: float) -> bool:
    names = list(poses)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            d = math.hypot(poses[a].x - poses[b].x, poses[a].y - poses[b].y)
            if d < objects[a].footprint_radius + objects[b].footprint_radius + gap:
                return False
    return True


@dataclasses.dataclass(frozen=True)
class RegionLayout:
    """Each object uniformly in its own :class:`Place`, re-drawn until footprints are ``gap`` apart.

    Args:
        regions: object name -> :class:`Place` (objects not named here are an error at env build).
        gap: minimum clearance between object footprints [m] (the default leaves room for the
            fingers around a grasped object).
        max_tries: rejection-sampling budget before giving up with an error.
    """

    regions: Mapping[str, Place]
    gap: float = 0.04
    max_tries: int = 1000

    def sample(self, rng, objects):
        for _ in range(self.max_tries):
            poses = {name: place.sample(rng) for name, place in self.regions.items()}
            if _separated(poses, objects, self.gap):
                return poses
        raise RuntimeError(
            f"RegionLayout could not place {list(self.regions)} without overlap in {self.max_tries} tries; "
            "widen the regions or reduce gap"
        )


@dataclasses.dataclass(frozen=True)
class ChoiceLayout:
    """One of several layouts, chosen uniformly per episode (e.g. LIBERO-spatial scene variants)."""

    layouts: Sequence[Layout]

    def sample(self, rng, objects):
        return self.layouts[int(rng.integers(len(self.layouts)))].sample(rng, objects)


ExpertFactory = Callable[["TaskSpec", np.random.Generator], Any]


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """Everything that defines a task.

    Attributes:
        suite: suite name (``"spatial"``, ``"object"``, ``"goal"``, ``"long"``).
        name: task name, unique within the suite (snake_case).
        language: the instruction, lower case, no trailing period.
        objects: object/fixture specs (:mod:`tclewm_rl.envs.objects`), names unique.
        layout: initial-placement sampler (:class:`RegionLayout`, :class:`ChoiceLayout` or your own).
        success: :class:`~tclewm_rl.envs.predicates.Predicate` evaluated every step.
        target: the task's main object (nominal for a task that moves none, e.g. pressing); the
            ``grasped`` stage is defined by ``grasp_targets``, which defaults to it.
        max_steps: episode length limit (truncation) in control steps (20 Hz).
        expert: ``expert(task, rng) -> experts.Plan`` building one episode's scripted plan.
        joint_init: articulated joint (``"<fixture>_<joint>"``) -> (low, high) initial fraction of its
            range, sampled uniformly (default: every fixture joint starts at fraction 0).
        grasp_targets: the movable objects whose lift (>= 3 cm above its settled height, any one of
            them) is the task's ``grasped`` stage (paper: stage-wise analysis); ``None`` (default):
            ``(target,)``; ``()``: the task has no lift stage (pressing, pushing, drawers), so it is
            left out of the grasp rate and of placement-given-grasp. A fixture is never lifted and is
            refused.

    Examples:
        >>> from tclewm_rl.envs.registry import get_task
        >>> get_task("goal", "put_red_block_in_bowl").grasp_targets
        ('red_block',)
        >>> get_task("goal", "press_button").has_lift_stage
        False
        >>> get_task("long", "put_red_block_in_bowl_and_blue_block_on_plate").grasp_targets
        ('red_block', 'blue_block')
    """

    suite: str
    name: str
    language: str
    objects: tuple[SceneObject, ...]
    layout: Layout
    success: Predicate
    target: str
    max_steps: int
    expert: ExpertFactory
    joint_init: Mapping[str, tuple[float, float]] = dataclasses.field(default_factory=dict)
    grasp_targets: tuple[str, ...] | None = None

    def __post_init__(self):
        names = [o.name for o in self.objects]
        if len(set(names)) != len(names):
            raise ValueError(f"task {self.name!r}: object names {names} must be unique")
        if self.target not in names:
            raise ValueError(f"task {self.name!r}: target={self.target!r} must be one of the objects {names}")
        if self.max_steps < 1:
            raise ValueError(f"task {self.name!r}: max_steps={self.max_steps} must be >= 1")
        grasp = (self.target,) if self.grasp_targets is None else tuple(self.grasp_targets)
        object.__setattr__(self, "grasp_targets", grasp)
        objects = self.object_map
        for g in grasp:
            if g not in objects:
                raise ValueError(f"task {self.name!r}: grasp target {g!r} must be one of the objects {names}")
            if objects[g].fixed:
                raise ValueError(
                    f"task {self.name!r}: grasp target {g!r} is a fixture and is never lifted; name the "
                    "movable objects the task lifts, or grasp_targets=() for a task without a lift stage"
                )
        if not self.name.isidentifier():
            raise ValueError(f"task name={self.name!r} must be snake_case (a Python identifier)")

    @property
    def object_map(self) -> dict[str, SceneObject]:
        return {o.name: o for o in self.objects}

    @property
    def has_lift_stage(self) -> bool:
        """Whether the task lifts an object (its ``grasped`` stage is defined)."""
        return bool(self.grasp_targets)

    @property
    def full_name(self) -> str:
        return f"{self.suite}/{self.name}"
