"""The ``goal`` suite (LIBERO-Goal-shaped): one fixed scene, ten different goals.

Every task builds the same scene (:data:`SCENE_OBJECTS`, the same objects at the same nominal
places, each jittered by a few centimetres per episode by :data:`SCENE_LAYOUT`), so only the
instruction tells the tasks apart — the property LIBERO-Goal tests (a policy must read the goal).
The goals cover placing (in the bowl, on the plate), stacking, lifting the bowl by its wall,
pushing, pressing, and opening and closing the drawer (``close_drawer`` starts with the drawer
70-100 % open, every other task with it closed: the only difference between the tasks' scenes).

Scene, seen from the robot (base at the origin facing +x; +y is the robot's left):

* left: the ``drawer`` (a small cabinet at the table's left edge, its drawer sliding out
  towards the table centre, i.e. towards the ``agentview`` camera);
* near row: the white ``bowl`` (centre) and the ``yellow_can`` (right);
* middle: the ``red_block`` (left) and the ``blue_block`` (right), the ``button`` at the right edge;
* far row: the ``plate`` (left) and the green ``goal_mat`` the can is pushed onto (right).

The drawer's whole travel is kept free (:class:`FixtureLayout`), so opening it never pushes an
object. The skills :func:`push_to`, :func:`press`, :func:`pick_rim`/:func:`set_down_on` (bowl by
its wall) and :func:`pick_place`, the :class:`Mat` target area and its :class:`OnMat` predicate
are reused by :mod:`tclewm_rl.envs.tasks.long`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np

from tclewm_rl.envs import experts
from tclewm_rl.envs.experts import CLOSE, ExpertObs, Grip, MoveTo, Plan, Primitive, Style
from tclewm_rl.envs.objects import COLORS, Block, Bowl, Button, Cylinder, Drawer, Plate, SceneObject
from tclewm_rl.envs.predicates import Closed, In, On, Open, Predicate, Pressed, Stacked, _within_support
from tclewm_rl.envs.tasks.base import Place, Pose2D, RegionLayout, TaskSpec

SUITE = "goal"


# ------------------------------------------------------------------------------ scene pieces
@dataclasses.dataclass(frozen=True)
class Mat(SceneObject):
    """A flat coloured target area on the table (visual only: it never collides), a fixture.

    Examples:
        >>> Mat("goal_mat", half=(0.06, 0.06)).support_half
        (0.06, 0.06)
    """

    half: tuple[float, float] = (0.06, 0.06)

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "fixed", True)
        if any(h <= 0 for h in self.half):
            raise ValueError(f"Mat half={self.half} must be positive (metres)")

    @property
    def half_extents(self):
        return (self.half[0], self.half[1], 0.0005)

    def _populate(self, root):
        root.worldbody.add("geom", name="geom", type="box", size=[*self.half, 0.0005], pos=[0, 0, 0.0005],
                           rgba=self.rgba, contype=0, conaffinity=0, group=1)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class OnMat(Predicate):
    """``obj``'s centre over the :class:`Mat` ``mat`` while resting on the table (not lifted)."""

    obj: str
    mat: str
    max_height: float = 0.01

    def __call__(self, sim):
        return _within_support(sim, self.obj, self.mat) and sim.pos(self.obj)[2] <= self.max_height

    def describe(self):
        return f"{self.obj} on {self.mat}"


def swept_box(spec: SceneObject) -> tuple[float, float, float, float]:
    """Area a fixture can ever occupy, ``(x_lo, x_hi, y_lo, y_hi)`` in its own frame: the
    bounding box, and for a :class:`~tclewm_rl.envs.objects.Drawer` also the fully opened tray.

    Examples:
        >>> swept_box(Drawer("d", half=(0.07, 0.09, 0.045), travel=0.08))
        (-0.158, 0.07, -0.09, 0.09)
    """
    hx, hy, _ = spec.half_extents
    x_lo = -hx - (spec.wall + spec.travel if isinstance(spec, Drawer) else 0.0)
    return (round(x_lo, 6), hx, -hy, hy)


def clearance_to_box(pose: Pose2D, box: tuple[float, float, float, float], xy) -> float:
    """Distance [m] from the point ``xy`` (world) to ``box`` (:func:`swept_box`) placed at ``pose``;
    0 inside."""
    c, s = math.cos(pose.yaw), math.sin(pose.yaw)
    dx, dy = xy[0] - pose.x, xy[1] - pose.y
    u, v = c * dx + s * dy, -s * dx + c * dy  # the point in the box frame
    x_lo, x_hi, y_lo, y_hi = box
    return math.hypot(u - min(max(u, x_lo), x_hi), v - min(max(v, y_lo), y_hi))


@dataclasses.dataclass(frozen=True)
class FixtureLayout:
    """Large fixtures in their own :class:`~tclewm_rl.envs.tasks.base.Place`, the other objects by a
    :class:`~tclewm_rl.envs.tasks.base.RegionLayout`, every footprint disc ``gap`` clear of each
    fixture's :func:`swept_box` (a footprint disc would badly over-reserve a cabinet whose drawer
    slides out of one side only).

    Args:
        fixtures: fixture name -> :class:`~tclewm_rl.envs.tasks.base.Place` (not in ``movable``).
        movable: the layout of all other objects.
        gap: minimum clearance between a footprint disc and a fixture's swept box [m].
        max_tries: rejection-sampling budget before giving up with an error.

    Examples:
        >>> lay = FixtureLayout({"d": Place(x=(0.6, 0.6), y=(0.2, 0.2))},
        ...                     RegionLayout({"b": Place(x=(0.4, 0.6), y=(-0.2, 0.2))}))
        >>> objs = {"d": Drawer("d"), "b": Block("b")}
        >>> p = lay.sample(np.random.default_rng(0), objs)
        >>> clearance_to_box(p["d"], swept_box(objs["d"]), (p["b"].x, p["b"].y)) >= 0.028 + lay.gap
        True
    """

    fixtures: Mapping[str, Place]
    movable: RegionLayout
    gap: float = 0.02
    max_tries: int = 1000

    def __post_init__(self):
        both = sorted(set(self.fixtures) & set(self.movable.regions))
        if both:
            raise ValueError(f"FixtureLayout: {both} placed both as fixtures and by movable; name each once")
        if self.gap < 0 or self.max_tries < 1:
            raise ValueError(f"FixtureLayout gap={self.gap} must be >= 0 and max_tries={self.max_tries} >= 1")

    def sample(self, rng, objects):
        for _ in range(self.max_tries):
            poses = {name: place.sample(rng) for name, place in self.fixtures.items()}
            loose = self.movable.sample(rng, objects)
            if all(
                clearance_to_box(poses[f], swept_box(objects[f]), (p.x, p.y))
                >= objects[n].footprint_radius + self.gap
                for f in self.fixtures
                for n, p in loose.items()
            ):
                return {**poses, **loose}
        raise RuntimeError(
            f"FixtureLayout could not keep {list(self.movable.regions)} {self.gap} m clear of the fixtures "
            f"{list(self.fixtures)} in {self.max_tries} tries; move the regions apart or reduce gap"
        )


def press(task, button: str, rng, style: Style | None = None) -> list[Primitive]:
    """Skill: close the fingers, come down on the :class:`~tclewm_rl.envs.objects.Button` cap with
    the fingertips, push it ``80-95 %`` of its travel, hold briefly and rise again."""
    style = style or Style.sample(rng)
    spec = task.object_map[button]
    depth = float(rng.uniform(0.8, 0.95)) * spec.travel
    off = experts._jitter(rng, style)
    cap_h = 2 * spec.cap_half_height
    tip = experts.robot_lib.FINGERTIP_BELOW_TCP
    frozen: dict[str, float] = {}

    def over(o, dz):
        p, _ = o.pose(f"{button}_cap")  # cap body origin = bottom of the cap
        frozen.setdefault("yaw", float(_wrap_pi(experts.yaw_of_tool(o.ee_quat))))
        return p + off + [0, 0, cap_h + tip + dz], frozen["yaw"]

    return [
        MoveTo(lambda o: over(o, style.approach), grip=CLOSE, speed=style.speed, tol=0.01, noise=style.noise,
               rng=rng),
        MoveTo(lambda o: over(o, 0.01), grip=CLOSE, speed=min(style.speed, 0.5), tol=0.005, max_steps=40),
        MoveTo(lambda o: over(o, -depth - 0.003), grip=CLOSE, speed=0.25, tol=0.003, max_steps=30),
        Grip(CLOSE, int(rng.integers(2, 5)), yaw=lambda o: frozen["yaw"]),
        MoveTo(lambda o: over(o, style.approach), grip=CLOSE, speed=style.speed, tol=0.015, max_steps=40),
    ]  # fmt: skip


class PushTo(Primitive):
    """Push ``obj`` along the table to ``goal(obs) -> xy`` with the closed fingers.

    The tool stands behind the object on the line from the goal through the object and leads the
    object by ``lead`` metres, so the push direction is re-aimed every step (self-correcting).
    Finishes once the object is within ``done_tol`` of the goal.
    """

    def __init__(self, obj: str, goal, *, contact: float, z: float, speed: float, lead: float = 0.02,
                 done_tol: float = 0.02, max_steps: int = 140, noise: float = 0.0,
                 rng: np.random.Generator | None = None):  # fmt: skip
        self.obj, self.goal, self.contact, self.z, self.lead, self.done_tol = (
            obj,
            goal,
            contact,
            z,
            lead,
            done_tol,
        )
        self.yaw: float | None = None

        def target(o: ExpertObs):
            p, _ = o.pose(self.obj)
            d = self._dir(o)
            xy = p[:2] - d * (self.contact - self.lead)
            return np.array([xy[0], xy[1], self.z]), self.yaw

        self._move = MoveTo(
            target, grip=CLOSE, speed=speed, tol=1e-9, max_steps=max_steps, noise=noise, rng=rng
        )
        self.max_steps = max_steps

    def _dir(self, o: ExpertObs) -> np.ndarray:
        p, _ = o.pose(self.obj)
        d = np.asarray(self.goal(o), dtype=np.float64)[:2] - p[:2]
        n = np.linalg.norm(d)
        return d / n if n > 1e-6 else np.array([1.0, 0.0])

    def act(self, obs, t):
        p, _ = obs.pose(self.obj)
        to_goal = np.asarray(self.goal(obs), dtype=np.float64)[:2] - p[:2]
        if self.yaw is None:
            self.yaw = experts.yaw_of_tool(obs.ee_quat)
            self._d0 = to_goal / max(np.linalg.norm(to_goal), 1e-6)
        # done when close, or once the object has passed the goal along the initial push direction
        # (re-aiming after an overshoot would push from the far side and chase the object around).
        if np.linalg.norm(to_goal) < self.done_tol or float(to_goal @ self._d0) < 0.0:
            return None
        a = self._move.act(obs, t)
        # slow down over the last centimetres: a fast push lets the object slide past the goal
        a[:3] *= min(1.0, 0.25 + np.linalg.norm(to_goal) / 0.06)
        return a


def push_to(task, obj: str, goal, rng: np.random.Generator, style: Style | None = None) -> list[Primitive]:
    """Skill: push the upright ``obj`` to ``goal(obs) -> xy`` (closed fingers, low on the object).

    The fingers face the push direction with their broad side (tool yaw chosen so that the finger
    slide axis is perpendicular to the push), touch the object below its centre of mass (no
    tipping) and retreat upwards at the end.
    """
    style = style or Style.sample(rng)
    spec = task.object_map[obj]
    radius = spec.footprint_radius if isinstance(spec, Cylinder) else max(spec.half_extents[:2])
    finger_half = 0.011  # half width of a finger link along the push direction
    contact = radius + finger_half
    # fingertips 1-2 cm above the table: lower pushes caught the can edge and knocked it over
    z = experts.MIN_TCP_Z + float(rng.uniform(0.008, 0.014))
    back = float(rng.uniform(0.012, 0.022))  # small: starting close to the base risks bad IK
    frozen: dict[str, np.ndarray] = {}

    def direction(o):
        p, _ = o.pose(obj)
        d = np.asarray(goal(o), dtype=np.float64)[:2] - p[:2]
        return d / max(np.linalg.norm(d), 1e-6)

    def push_yaw(d) -> float:
        # yaw 0 = fingers slide along world y, so the flat finger faces look along +-x.
        y = math.atan2(d[1], d[0])
        return (y + math.pi / 2) % math.pi - math.pi / 2

    def start(o, height):
        if "start" not in frozen:
            p, _ = o.pose(obj)
            d = direction(o)
            frozen["start"] = np.append(p[:2] - d * (contact + back), 0.0)
            frozen["yaw"] = push_yaw(d)
        return frozen["start"] + [0, 0, height], float(frozen["yaw"])

    def up(o):
        p = o.ee_pos.copy()
        p[2] = max(p[2], spec.height + style.approach)
        return p, float(frozen["yaw"])

    return [
        MoveTo(lambda o: start(o, z + style.approach), grip=CLOSE, speed=style.speed, tol=0.01,
               noise=style.noise, rng=rng),
        MoveTo(lambda o: start(o, z), grip=CLOSE, speed=min(style.speed, 0.6), tol=0.005, max_steps=60),
        PushTo(obj, goal, contact=contact, z=z, speed=min(style.speed, 0.7),
               lead=float(rng.uniform(0.015, 0.025)), noise=style.noise * 0.5, rng=rng),
        MoveTo(up, grip=CLOSE, speed=style.speed, tol=0.015, max_steps=40),
    ]  # fmt: skip


def pick_rim(task, container: str, rng, style: Style | None = None, lift: float = 0.1) -> list[Primitive]:
    """Skill: grasp the wall of a :class:`~tclewm_rl.envs.objects.Bowl` from above and lift it.

    The fingers straddle the wall segment facing the table centre (``-y`` side of the bowl, the
    side the robot reaches most easily), sliding radially, the pads covering the top of the wall.
    """
    style = style or Style.sample(rng)
    spec = task.object_map[container]
    r = spec.radius - spec.wall / 2
    gz = spec.wall_height - 0.016 + float(rng.uniform(-0.002, 0.002))
    along = float(rng.uniform(-0.004, 0.004))  # along the wall (tangential) offset
    grip_open = 1.0 - 2.0 * (spec.wall / 2 + 0.014) / 0.045
    frozen: dict[str, np.ndarray] = {}

    def grasp_xy(o):
        p, q = o.pose(container)
        a = experts.yaw_of(q)
        # wall point at angle -pi/2 in the bowl frame; any rotation of the bowl is followed.
        c, s = math.cos(a), math.sin(a)
        local = np.array([along, -r])
        return p[:2] + np.array([c * local[0] - s * local[1], s * local[0] + c * local[1]]), a

    def above(o):
        xy, a = grasp_xy(o)
        return np.append(xy, p_z(o) + gz + style.approach), _wrap_pi(a)

    def at(o):
        xy, a = grasp_xy(o)
        frozen.setdefault("yaw", _wrap_pi(a))
        return np.append(xy, p_z(o) + gz), float(frozen["yaw"])

    def p_z(o):
        return float(o.pose(container)[0][2])

    def up(o):
        if "up" not in frozen:
            frozen["up"] = o.ee_pos + [0, 0, lift]
        return frozen["up"], float(frozen["yaw"])

    return [
        MoveTo(above, grip=grip_open, speed=style.speed, tol=0.01, noise=style.noise, rng=rng),
        MoveTo(at, grip=grip_open, speed=min(style.speed, 0.5), tol=0.004, max_steps=60),
        Grip(CLOSE, int(rng.integers(7, 11)), yaw=lambda o: float(frozen["yaw"])),
        MoveTo(up, grip=CLOSE, speed=min(style.speed, 0.7), tol=0.01, max_steps=60),
    ]


def _wrap_pi(a: float) -> float:
    """Tool yaw equivalent to ``a`` modulo the gripper's half-turn symmetry, in [-pi/2, pi/2)."""
    return (a + math.pi / 2) % math.pi - math.pi / 2


def set_down_on(task, obj: str, dest: str, rng, style: Style | None = None, clearance: float = 0.01):
    """Skill: carry the held ``obj`` (grasped anywhere) so that its origin comes over ``dest``'s
    centre, lower it until its bottom is ``clearance`` above ``dest``'s support surface, release."""
    style = style or Style.sample(rng)
    off = experts._jitter(rng, style)
    frozen: dict[str, np.ndarray | float] = {}

    def rel(o):
        # tool-to-object offset measured once when the carry starts (the grasp may have slipped);
        # re-measuring it every step would chase a swinging object (positive feedback).
        if "rel" not in frozen:
            p, _ = o.pose(obj)
            frozen["rel"] = o.ee_pos - p
        return frozen["rel"]

    def over(o, extra):
        d, _ = o.pose(dest)
        r = rel(o)
        if "dz" not in frozen:
            frozen["dz"] = float(r[2])
        z = d[2] + task.object_map[dest].support_height + clearance + frozen["dz"] + extra
        return np.array([d[0] + r[0] + off[0], d[1] + r[1] + off[1], z]), experts.yaw_of_tool(o.ee_quat)

    def retreat(o):
        p = o.ee_pos.copy()
        p[2] = max(p[2], task.object_map[dest].height + task.object_map[obj].height + 0.06)
        return p, experts.yaw_of_tool(o.ee_quat)

    return [
        MoveTo(lambda o: over(o, style.approach * 0.6), grip=CLOSE, speed=min(style.speed, 0.8), tol=0.012,
               max_steps=120, noise=style.noise * 0.5, rng=rng),
        MoveTo(lambda o: over(o, 0.0), grip=CLOSE, speed=min(style.speed, 0.5), tol=0.006, max_steps=60),
        Grip(experts.OPEN, int(rng.integers(6, 10))),
        MoveTo(retreat, grip=experts.OPEN, speed=style.speed, tol=0.015, max_steps=40),
    ]  # fmt: skip


def move_bowl_onto(task, bowl: str, dest: str, rng, style: Style | None = None):
    style = style or Style.sample(rng)
    return pick_rim(task, bowl, rng, style) + set_down_on(task, bowl, dest, rng, style)


def mat_centre(mat: str, jitter: np.ndarray | None = None):
    """Goal function: the centre of ``mat`` (plus a fixed per-episode offset)."""

    def goal(o: ExpertObs):
        p, _ = o.pose(mat)
        return p[:2] + (0.0 if jitter is None else jitter)

    return goal


def pick_place(task, obj: str, dest: str, rng, style: Style | None = None, inside: bool | None = None):
    """``pick`` + ``place_in``/``place_on`` sharing one :class:`~tclewm_rl.envs.experts.Style`."""
    style = style or Style.sample(rng)
    if inside is None:
        inside = isinstance(task.object_map[dest], Bowl)
    lift = max(0.10, task.object_map[dest].height + 0.06)
    place = experts.place_in if inside else experts.place_on
    return experts.pick(task, obj, rng, style, lift=lift) + place(task, obj, dest, rng, style)


def push_onto_mat(task, obj: str, mat: str, rng, style: Style | None = None):
    jit = rng.uniform(-0.01, 0.01, 2)
    return push_to(task, obj, mat_centre(mat, jit), rng, style)


# ------------------------------------------------------------------------------ the scene
SCENE_OBJECTS: tuple[SceneObject, ...] = (
    Block("red_block", rgba=COLORS["red"]),
    Block("blue_block", rgba=COLORS["blue"]),
    Cylinder("yellow_can", rgba=COLORS["yellow"]),
    Bowl("bowl", rgba=COLORS["white"], mass=0.12),  # light: it is lifted by its wall
    Plate("plate", rgba=COLORS["gray"]),
    Mat("goal_mat", rgba=COLORS["green"], half=(0.05, 0.06)),
    Button("button", rgba=COLORS["gray"]),
    # a compact cabinet (16 x 14 x 9 cm, 8 cm of travel): the default one leaves no room on this table
    Drawer("drawer", rgba=COLORS["brown"], half=(0.07, 0.08, 0.045), travel=0.08),
)

SCENE_LAYOUT = FixtureLayout(
    # on the robot's left, opening towards the table centre (-y): the agentview camera faces its front
    {"drawer": Place(x=(0.42, 0.44), y=(0.265, 0.285), yaw=(math.pi / 2 - 0.05, math.pi / 2 + 0.05))},
    RegionLayout(
        {
            "bowl": Place(x=(0.39, 0.42), y=(-0.025, 0.0)),
            "plate": Place(x=(0.635, 0.665), y=(0.15, 0.18)),
            "red_block": Place(x=(0.53, 0.56), y=(0.03, 0.06), yaw=(-0.6, 0.6)),
            "blue_block": Place(x=(0.52, 0.55), y=(-0.08, -0.05), yaw=(-0.6, 0.6)),
            "yellow_can": Place(x=(0.42, 0.46), y=(-0.185, -0.15)),
            "goal_mat": Place(x=(0.61, 0.65), y=(-0.18, -0.15)),
            "button": Place(x=(0.50, 0.54), y=(-0.27, -0.24)),
        },
        gap=0.02,
    ),
)


def _task(name, language, success, target, max_steps, expert, joint_init=None, grasp_targets=None):
    return TaskSpec(suite=SUITE, name=name, language=language, objects=SCENE_OBJECTS, layout=SCENE_LAYOUT,
                    success=success, target=target, max_steps=max_steps, expert=expert,
                    joint_init=joint_init or {}, grasp_targets=grasp_targets)  # fmt: skip


def _placing(name, language, success, obj, dest, max_steps) -> TaskSpec:
    return _task(name, language, success, obj, max_steps, lambda t, rng: Plan(pick_place(t, obj, dest, rng)))


TASKS: list[TaskSpec] = [
    _placing("put_red_block_in_bowl", "put the red block in the bowl",
             In("red_block", "bowl"), "red_block", "bowl", 220),
    _placing("put_red_block_on_plate", "put the red block on the plate",
             On("red_block", "plate"), "red_block", "plate", 220),
    _placing("put_blue_block_in_bowl", "put the blue block in the bowl",
             In("blue_block", "bowl"), "blue_block", "bowl", 220),
    _placing("stack_red_block_on_blue_block", "stack the red block on the blue block",
             Stacked("red_block", "blue_block"), "red_block", "blue_block", 220),
    _placing("put_yellow_can_on_plate", "put the yellow can on the plate",
             On("yellow_can", "plate"), "yellow_can", "plate", 250),
    # pushed, never lifted: no lift stage (left out of the grasp rate)
    _task("push_yellow_can_onto_green_mat", "push the yellow can onto the green mat",
          OnMat("yellow_can", "goal_mat"), "yellow_can", 200,
          lambda t, rng: Plan(push_onto_mat(t, "yellow_can", "goal_mat", rng)), grasp_targets=()),
    # no object is lifted when pressing: no lift stage (the target is nominal)
    _task("press_button", "press the button", Pressed("button_press"), "red_block", 110,
          lambda t, rng: Plan(press(t, "button", rng)), grasp_targets=()),
    _task("put_bowl_on_plate", "put the bowl on the plate", On("bowl", "plate"), "bowl", 240,
          lambda t, rng: Plan(move_bowl_onto(t, "bowl", "plate", rng))),
    # the drawer is a fixture, never lifted: no lift stage
    _task("open_drawer", "open the drawer", Open("drawer_slide", 0.6), "drawer", 200,
          lambda t, rng: Plan(experts.open_drawer(t, "drawer", rng)), grasp_targets=()),
    _task("close_drawer", "close the drawer", Closed("drawer_slide", 0.1), "drawer", 200,
          lambda t, rng: Plan(experts.close_drawer(t, "drawer", rng)),
          joint_init={"drawer_slide": (0.7, 1.0)},  # the only task starting with the drawer open
          grasp_targets=()),
]  # fmt: skip
