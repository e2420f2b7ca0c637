"""Scripted experts: waypoint state machines over privileged object poses.

An expert *plan* is a list of :class:`Primitive` s run in order, built fresh for every episode by
the task's ``expert(task, rng)`` factory from reusable skills (:func:`pick`, :func:`place_on`,
:func:`place_in`, :func:`pick_and_place`, ...). Every skill draws its own randomization from
``rng``: speed (fraction of the maximum per-step motion), approach/retreat heights, grasp height and
xy offsets, and a small Gaussian noise on the arm part of every action; the demonstrations are
therefore diverse while staying successful.

Primitives see an :class:`ExpertObs` (the proprio and ``privileged`` observations of one env) and
return an action in ``[-1, 1]^7`` or ``None`` when finished. :func:`make_expert` wraps a task's
plans as a batched, stateful ``TensorDictModule`` reading exactly the env's observation keys: a new
plan starts whenever an element's ``"step"`` counter is 0 (right after reset), so the module works
with single envs, ``ParallelEnv``/``SerialEnv`` of the same task and TorchRL collectors.

Writing a skill::

    def touch(task, obj, rng):
        return [MoveTo(above(obj, 0.1), grip=-1.0, speed=rng.uniform(0.6, 1.0)),
                MoveTo(above(obj, 0.02), grip=-1.0, speed=0.4)]
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Sequence

import mujoco
import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from tclewm_rl import keys
from tclewm_rl.envs import robot as robot_lib
from tclewm_rl.envs.controller import ControllerConfig

logger = logging.getLogger(__name__)

# Tool orientation at yaw 0: approach axis (hand z) down, fingers slide along world y.
R_DOWN = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
_CTRL = ControllerConfig()
OPEN, CLOSE = -1.0, 1.0
MIN_TCP_Z = robot_lib.FINGERTIP_BELOW_TCP + 0.004  # keep fingertips off the table


@dataclasses.dataclass
class ExpertObs:
    """One env's observations as the expert sees them (numpy, float64)."""

    ee_pos: np.ndarray  # [3]
    ee_quat: np.ndarray  # [4] w, x, y, z
    gripper_qpos: np.ndarray  # [2]
    privileged: dict[str, np.ndarray]

    def pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(position [3], quaternion [4]) of object or part ``name``."""
        key = f"{name}_pose"
        if key not in self.privileged:
            raise KeyError(f"no privileged pose {key!r}; available: {sorted(self.privileged)}")
        v = self.privileged[key]
        return v[:3], v[3:7]

    def joint(self, name: str) -> float:
        return float(self.privileged[name][0])


def yaw_of(quat: np.ndarray) -> float:
    w, x, y, z = quat
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def grasp_yaw(quat: np.ndarray, symmetry: float = math.pi / 2) -> float:
    """Gripper yaw closest to 0 that is aligned with the object's yaw modulo ``symmetry``."""
    y = yaw_of(quat)
    return (y + symmetry / 2) % symmetry - symmetry / 2


def rot_error(quat_cur: np.ndarray, yaw: float) -> np.ndarray:
    """World-frame axis-angle taking the current tool orientation to ``Rz(yaw) @ R_DOWN``."""
    c, s = math.cos(yaw), math.sin(yaw)
    r_t = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R_DOWN
    r_c = np.empty(9)
    mujoco.mju_quat2Mat(r_c, quat_cur)
    r_e = r_t @ r_c.reshape(3, 3).T
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, r_e.flatten())
    v = np.empty(3)
    mujoco.mju_quat2Vel(v, q, 1.0)
    return v


Target = Callable[[ExpertObs], tuple[np.ndarray, float]]


class Primitive:
    """One stage of a plan. ``act`` returns an action or ``None`` once the stage is done."""

    max_steps: int = 100

    def act(self, obs: ExpertObs, t: int) -> np.ndarray | None:
        raise NotImplementedError


class MoveTo(Primitive):
    """Servo the tool point to ``target(obs) -> (pos, yaw)`` holding the gripper command ``grip``.

    Args:
        target: callable returning the goal position [3] and tool yaw [rad] (re-evaluated every step,
            so targets follow moving objects).
        grip: gripper command during the motion.
        speed: fraction of the controller's max per-step translation/rotation.
        tol: position tolerance [m] (and ``tol * 5`` rad orientation tolerance) to finish.
        max_steps: give up (and continue with the next stage) after this many steps.
        noise: std of Gaussian noise added to the arm action components.
        rng: noise generator.
    """

    def __init__(
        self,
        target: Target,
        *,
        grip: float,
        speed: float = 1.0,
        tol: float = 0.006,
        max_steps: int = 80,
        noise: float = 0.0,
        rng: np.random.Generator | None = None,
    ):
        self.target, self.grip, self.speed, self.tol = target, grip, speed, tol
        self.max_steps, self.noise = max_steps, noise
        self.rng = rng or np.random.default_rng(0)

    def act(self, obs, t):
        pos, yaw = self.target(obs)
        pos = np.array(pos, dtype=np.float64)
        pos[2] = max(pos[2], MIN_TCP_Z)
        dp = pos - obs.ee_pos
        dr = rot_error(obs.ee_quat, yaw)
        if np.linalg.norm(dp) < self.tol and np.linalg.norm(dr) < 5 * self.tol:
            return None
        a = np.zeros(7)
        vp = 0.8 * dp / _CTRL.max_dpos
        n = np.linalg.norm(vp)
        if n > self.speed:
            vp *= self.speed / n
        vr = 0.8 * dr / _CTRL.max_drot
        n = np.linalg.norm(vr)
        if n > 1.0:
            vr /= n
        a[:3], a[3:6], a[6] = vp, vr, self.grip
        if self.noise > 0:
            a[:6] += self.rng.normal(0.0, self.noise, 6) * (np.abs(a[:6]) > 0.05)
        return np.clip(a, -1.0, 1.0)


class Grip(Primitive):
    """Hold the arm still (keeping the orientation) and command the gripper for ``steps`` steps."""

    def __init__(self, grip: float, steps: int, yaw: Callable[[ExpertObs], float] | None = None):
        self.grip, self.max_steps, self.yaw = grip, steps, yaw

    def act(self, obs, t):
        if t >= self.max_steps:
            return None
        a = np.zeros(7)
        if self.yaw is not None:
            a[3:6] = np.clip(0.8 * rot_error(obs.ee_quat, self.yaw(obs)) / _CTRL.max_drot, -1, 1)
        a[6] = self.grip
        return a


class Plan:
    """Runs primitives in order; a primitive that exceeds its ``max_steps`` is skipped (logged)."""

    def __init__(self, primitives: Sequence[Primitive]):
        self.primitives = list(primitives)
        self.index, self.t = 0, 0
        self._last_grip = OPEN

    @property
    def done(self) -> bool:
        return self.index >= len(self.primitives)

    def act(self, obs: ExpertObs) -> np.ndarray:
        while not self.done:
            prim = self.primitives[self.index]
            a = prim.act(obs, self.t) if self.t < prim.max_steps else None
            if a is not None:
                self.t += 1
                self._last_grip = float(a[6])
                return a
            if self.t >= prim.max_steps and not isinstance(prim, Grip):
                logger.debug("expert stage %d (%s) timed out", self.index, type(prim).__name__)
            self.index, self.t = self.index + 1, 0
        a = np.zeros(7)
        a[6] = self._last_grip
        return a


# ------------------------------------------------------------------------------ skills
@dataclasses.dataclass
class Style:
    """Per-episode randomization of a skill (drawn with :meth:`sample`)."""

    speed: float = 0.9
    approach: float = 0.10  # height of approach/retreat waypoints above the grasp/place point [m]
    noise: float = 0.03
    xy_jitter: float = 0.003

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Style:
        return cls(speed=float(rng.uniform(0.6, 1.0)), approach=float(rng.uniform(0.07, 0.12)),
                   noise=float(rng.uniform(0.0, 0.05)), xy_jitter=0.003)  # fmt: skip


def _jitter(rng, style) -> np.ndarray:
    return np.append(rng.normal(0.0, style.xy_jitter, 2), 0.0)


def grasp_point(task, obj: str) -> tuple[float, float]:
    """(height of the tool point above the object origin, yaw symmetry) for grasping ``obj``."""
    spec = task.object_map[obj]
    h = spec.height
    z = min(max(h / 2, MIN_TCP_Z), h - 0.012) if h > 0.03 else h / 2
    sym = math.pi / 2 if type(spec).__name__ == "Block" else 2 * math.pi
    return z, sym


def pregrasp_grip(task, obj: str, margin: float = 0.015) -> float:
    """Gripper command opening each finger to the object's half width + ``margin`` (not wider:
    wide-open fingers clip neighbouring objects)."""
    hx, hy, _ = task.object_map[obj].half_extents
    opening = min(max(hx, hy) + margin, robot_lib.FINGER_RANGE[1])
    return float(1.0 - 2.0 * opening / robot_lib.FINGER_RANGE[1])


def pick(task, obj: str, rng: np.random.Generator, style: Style | None = None, lift: float = 0.12):
    """Approach ``obj`` from above, descend, close, lift ``lift`` m. Returns primitives."""
    style = style or Style.sample(rng)
    gz, sym = grasp_point(task, obj)
    gz += float(rng.uniform(-0.004, 0.004))
    off = _jitter(rng, style)
    # The grasp yaw is frozen once the descent starts so that closing fingers do not chase the
    # object's rotation as it is squeezed.
    frozen: dict[str, float] = {}

    def yaw_now(o):
        return grasp_yaw(o.pose(obj)[1], sym) if sym < math.pi else 0.0

    def above(o):
        p, _ = o.pose(obj)
        return p + off + [0, 0, gz + style.approach], yaw_now(o)

    def at(o):
        p, _ = o.pose(obj)
        frozen.setdefault("yaw", yaw_now(o))
        return p + off + [0, 0, gz], frozen["yaw"]

    def up(o):
        if "up" not in frozen:
            frozen["up"] = o.ee_pos + [0, 0, lift]
        return frozen["up"], frozen["yaw"]

    pre = pregrasp_grip(task, obj)
    return [
        MoveTo(above, grip=pre, speed=style.speed, tol=0.01, noise=style.noise, rng=rng),
        MoveTo(at, grip=pre, speed=min(style.speed, 0.5), tol=0.004, max_steps=60),
        Grip(CLOSE, int(rng.integers(6, 10)), yaw=lambda o: frozen["yaw"]),
        MoveTo(up, grip=CLOSE, speed=style.speed, tol=0.01, max_steps=60, noise=style.noise, rng=rng),
    ]


def _release_over(task, obj: str, dest: str, height: float, rng, style: Style):
    spec = task.object_map[obj]
    gz, _ = grasp_point(task, obj)
    off = _jitter(rng, style)
    # release with the object bottom `height` above the destination support surface
    rel = task.object_map[dest].support_height + gz + height

    def over(o):
        p, _ = o.pose(dest)
        return p + off + [0, 0, rel + style.approach * 0.6], _hold_yaw(o)

    def down(o):
        p, _ = o.pose(dest)
        return p + off + [0, 0, rel], _hold_yaw(o)

    def retreat(o):
        p = o.ee_pos.copy()
        p[2] = max(p[2], task.object_map[dest].height + spec.height + 0.06)
        return p, _hold_yaw(o)

    return [
        MoveTo(over, grip=CLOSE, speed=style.speed, tol=0.012, max_steps=100, noise=style.noise, rng=rng),
        MoveTo(down, grip=CLOSE, speed=min(style.speed, 0.6), tol=0.006, max_steps=60),
        Grip(OPEN, int(rng.integers(5, 9))),
        MoveTo(retreat, grip=OPEN, speed=style.speed, tol=0.015, max_steps=40),
    ]


def _hold_yaw(o: ExpertObs) -> float:
    """Keep the current tool yaw (modulo the gripper's 180 deg symmetry)."""
    return yaw_of_tool(o.ee_quat)


def yaw_of_tool(quat: np.ndarray) -> float:
    """Yaw of the tool frame relative to ``R_DOWN`` (the hand's y axis angle in the xy plane)."""
    r = np.empty(9)
    mujoco.mju_quat2Mat(r, quat)
    r = r.reshape(3, 3)
    return math.atan2(r[1, 1], r[0, 1]) - math.pi / 2


def place_on(task, obj: str, support: str, rng, style: Style | None = None):
    """Carry the held ``obj`` over ``support`` and set it down on top."""
    return _release_over(task, obj, support, 0.012, rng, style or Style.sample(rng))


def place_in(task, obj: str, container: str, rng, style: Style | None = None):
    """Carry the held ``obj`` over ``container`` and drop it inside (released just above the floor)."""
    return _release_over(task, obj, container, 0.02, rng, style or Style.sample(rng))


def pick_and_place(task, obj: str, dest: str, rng, *, inside: bool | None = None) -> Plan:
    """Pick ``obj`` and put it on/in ``dest`` (``inside`` defaults to "dest is a container")."""
    from tclewm_rl.envs.objects import Basket, Bowl

    style = Style.sample(rng)
    if inside is None:
        inside = isinstance(task.object_map[dest], Bowl | Basket)
    lift = max(0.10, task.object_map[dest].height + 0.06)
    place = place_in if inside else place_on
    return Plan(pick(task, obj, rng, style, lift=lift) + place(task, obj, dest, rng, style))


# ------------------------------------------------------------------------------ TorchRL module
class ExpertPolicy(nn.Module):
    """Batched, stateful scripted expert for one task (tensors in, action tensor out).

    Args:
        task: the :class:`~tclewm_rl.envs.tasks.base.TaskSpec` whose ``expert`` factory builds plans.
        privileged_keys: names under ``"privileged"`` in the order they are passed to ``forward``.
        seed: seed of the expert's own randomization (independent of the env's seed).
    """

    def __init__(self, task, privileged_keys: Sequence[str], seed: int | None = None):
        super().__init__()
        self.task = task
        self.privileged_keys = list(privileged_keys)
        self.rng = np.random.default_rng(seed)
        self.plans: dict[int, Plan] = {}

    def forward(self, step, ee_pos, ee_quat, gripper_qpos, *privileged):
        batch = ee_pos.shape[:-1]
        step_np = step.reshape(-1).cpu().numpy()
        flat = [
            t.reshape(-1, t.shape[-1]).detach().cpu().double().numpy()
            for t in (ee_pos, ee_quat, gripper_qpos)
        ]
        priv = [t.reshape(-1, t.shape[-1]).detach().cpu().double().numpy() for t in privileged]
        out = np.zeros((len(step_np), keys.ACTION_DIM), dtype=np.float32)
        for i in range(len(step_np)):
            if step_np[i] == 0 or i not in self.plans:
                self.plans[i] = self.task.expert(self.task, self.rng)
            obs = ExpertObs(flat[0][i], flat[1][i], flat[2][i],
                            {k: p[i] for k, p in zip(self.privileged_keys, priv)})  # fmt: skip
            out[i] = self.plans[i].act(obs)
        return torch.as_tensor(out, device=ee_pos.device).reshape(*batch, keys.ACTION_DIM)


def make_expert_module(task, privileged_keys: Sequence[str], seed: int | None = None) -> TensorDictModule:
    """Wrap :class:`ExpertPolicy` as a ``TensorDictModule`` writing ``"action"``."""
    policy = ExpertPolicy(task, privileged_keys, seed)
    in_keys = [keys.STEP, keys.EE_POS, keys.EE_QUAT, keys.GRIPPER_QPOS]
    in_keys += [(keys.PRIVILEGED, k) for k in privileged_keys]
    return TensorDictModule(policy, in_keys=in_keys, out_keys=[keys.ACTION])


# ------------------------------------------------------------------------------ fixture skills
def _fixture_yaw(o: ExpertObs, name: str) -> float:
    return yaw_of(o.pose(name)[1])


def _grasp_yaw_for(fixture_yaw: float) -> float:
    """Tool yaw with the fingers closing along the fixture's local y (modulo the gripper's pi)."""
    return (fixture_yaw + math.pi / 2) % math.pi - math.pi / 2


def _drawer_move(
    task, drawer: str, rng, *, to_fraction: float, style: Style | None = None
) -> list[Primitive]:
    """Grasp ``drawer``'s handle and slide it to ``to_fraction`` of its travel, release, retreat."""
    style = style or Style.sample(rng)
    spec = task.object_map[drawer]
    handle = f"{drawer}_handle"
    dz = spec.handle_half[2] + 0.004  # tool point above the handle body origin
    frozen: dict[str, np.ndarray] = {}

    def yaw(o):
        return _grasp_yaw_for(_fixture_yaw(o, drawer))

    def above(o):
        return o.pose(handle)[0] + [0, 0, dz + style.approach], yaw(o)

    def at(o):
        return o.pose(handle)[0] + [0, 0, dz], yaw(o)

    def slide(o):
        if "goal" not in frozen:
            # handle position when the joint is at the requested fraction (drawer opens along local -x)
            q = o.joint(f"{drawer}_slide")
            psi = _fixture_yaw(o, drawer)
            delta = (to_fraction * spec.travel - q) * np.array([-math.cos(psi), -math.sin(psi), 0.0])
            frozen["goal"] = o.pose(handle)[0] + delta + [0, 0, dz]
        return frozen["goal"], yaw(o)

    def up(o):
        if "up" not in frozen:
            frozen["up"] = o.ee_pos + [0, 0, style.approach]
        return frozen["up"], yaw(o)

    pre = float(1.0 - 2.0 * (spec.handle_half[1] + 0.015) / robot_lib.FINGER_RANGE[1])
    return [
        MoveTo(above, grip=pre, speed=style.speed, tol=0.01, max_steps=120, noise=style.noise, rng=rng),
        MoveTo(at, grip=pre, speed=min(style.speed, 0.5), tol=0.004, max_steps=60),
        Grip(CLOSE, int(rng.integers(6, 10)), yaw=yaw),
        MoveTo(slide, grip=CLOSE, speed=min(style.speed, 0.6), tol=0.006, max_steps=80),
        Grip(OPEN, int(rng.integers(5, 8)), yaw=yaw),
        MoveTo(up, grip=OPEN, speed=style.speed, tol=0.015, max_steps=40),
    ]


def open_drawer(task, drawer: str, rng, style: Style | None = None) -> list[Primitive]:
    """Pull ``drawer`` open (to ~90 % of its travel)."""
    return _drawer_move(task, drawer, rng, to_fraction=float(rng.uniform(0.85, 0.95)), style=style)


def close_drawer(task, drawer: str, rng, style: Style | None = None) -> list[Primitive]:
    """Push ``drawer`` closed (grasping the handle)."""
    return _drawer_move(task, drawer, rng, to_fraction=-0.02, style=style)


def press_button(task, button: str, rng, style: Style | None = None) -> list[Primitive]:
    """Close the gripper, come down on ``button``'s cap, press it fully, come back up."""
    style = style or Style.sample(rng)
    spec = task.object_map[button]
    tip = robot_lib.FINGERTIP_BELOW_TCP
    off = _jitter(rng, style)

    def above(o):
        return o.pose(button)[0] + off + [0, 0, spec.cap_top_z + tip + style.approach], 0.0

    def press(o):
        return o.pose(button)[0] + off + [0, 0, spec.cap_top_z + tip - spec.travel - 0.004], 0.0

    def up(o):
        return o.pose(button)[0] + off + [0, 0, spec.cap_top_z + tip + style.approach], 0.0

    return [
        MoveTo(above, grip=CLOSE, speed=style.speed, tol=0.01, max_steps=100, noise=style.noise, rng=rng),
        MoveTo(press, grip=CLOSE, speed=min(style.speed, 0.4), tol=0.003, max_steps=40),
        MoveTo(up, grip=CLOSE, speed=style.speed, tol=0.015, max_steps=40),
    ]


class Unless(Primitive):
    """Skip ``inner`` if ``cond(obs)`` holds when it starts (e.g. a retry that is not needed)."""

    def __init__(self, cond: Callable[[ExpertObs], bool], inner: Primitive):
        self.cond, self.inner, self.max_steps = cond, inner, inner.max_steps
        self._skip: bool | None = None

    def act(self, obs, t):
        if t == 0:
            self._skip = bool(self.cond(obs))
        return None if self._skip else self.inner.act(obs, t)


def _push_once(task, obj, goal, rng, style, height, skip_if_within):
    spec = task.object_map[obj]
    frozen: dict[str, np.ndarray] = {}
    back = spec.footprint_radius + 0.03
    z = max(height, MIN_TCP_Z)

    def direction(o):
        if "dir" not in frozen:
            d = goal - o.pose(obj)[0][:2]
            frozen["dir"] = d / max(np.linalg.norm(d), 1e-6)
        return frozen["dir"]

    def yaw(o):
        # fingers (hand y) across the push direction: two contact points on the pushed face
        d = direction(o)
        return (math.atan2(d[1], d[0]) + math.pi / 2) % math.pi - math.pi / 2

    def behind_high(o):
        p = o.pose(obj)[0][:2] - back * direction(o)
        return np.array([p[0], p[1], z + style.approach]), yaw(o)

    def behind(o):
        p = o.pose(obj)[0][:2] - back * direction(o)
        return np.array([p[0], p[1], z]), yaw(o)

    def through(o):
        p = goal - (spec.footprint_radius + 0.012) * direction(o)
        return np.array([p[0], p[1], z]), yaw(o)

    def up(o):
        return o.ee_pos + [0, 0, 0.05], yaw(o)

    def done(o):
        return np.linalg.norm(o.pose(obj)[0][:2] - goal) < skip_if_within

    grip = float(1.0 - 2.0 * 0.015 / robot_lib.FINGER_RANGE[1])  # 3 cm between the fingertips
    prims = [
        MoveTo(
            behind_high, grip=grip, speed=style.speed, tol=0.01, max_steps=120, noise=style.noise, rng=rng
        ),
        MoveTo(behind, grip=grip, speed=min(style.speed, 0.6), tol=0.006, max_steps=50),
        MoveTo(through, grip=grip, speed=min(style.speed, 0.5), tol=0.006, max_steps=120),
        MoveTo(up, grip=grip, speed=style.speed, tol=0.02, max_steps=20),
    ]
    return [Unless(done, p) for p in prims] if skip_if_within > 0 else prims


def push_to(
    task, obj: str, goal_xy, rng, style: Style | None = None, height: float = 0.02, attempts: int = 2
) -> list[Primitive]:
    """Push ``obj`` along the table to ``goal_xy`` with the fingertips (approach from behind, fingers
    across the push direction). Later ``attempts`` re-aim from where the object ended up and are
    skipped when it is already within 2 cm of the goal."""
    style = style or Style.sample(rng)
    goal = np.asarray(goal_xy, dtype=float)
    prims = _push_once(task, obj, goal, rng, style, height, 0.0)
    for _ in range(attempts - 1):
        prims += _push_once(task, obj, goal, rng, style, height, 0.02)
    return prims


def stack(task, obj: str, base: str, rng) -> Plan:
    """Pick ``obj`` and stack it on ``base``."""
    style = Style.sample(rng)
    lift = task.object_map[base].height + 0.07
    return Plan(pick(task, obj, rng, style, lift=lift) + place_on(task, obj, base, rng, style))
