"""The simulator behind every task: scene assembly (dm_control ``mjcf``), physics stepping with the
EE-delta controller, observations, success/stage flags and rendering (``mujoco.Renderer``).

This layer is pure numpy; :mod:`tclewm_rl.envs.torchrl_env` wraps it as a TorchRL ``EnvBase``.
Rendering uses ``mujoco.Renderer`` only (never dm_control's ``physics.render``; the two must not
be mixed in one process), one renderer per simulator for both cameras.
"""

from __future__ import annotations

import dataclasses
import logging

import mujoco
import numpy as np

from tclewm_rl import keys
from tclewm_rl.envs import robot as robot_lib
from tclewm_rl.envs import scene as scene_lib
from tclewm_rl.envs.controller import ControllerConfig, EEDeltaController
from tclewm_rl.envs.tasks.base import Pose2D, TaskSpec

logger = logging.getLogger(__name__)

SUPPORTED_IMAGE_SIZES: tuple[int, ...] = (64, 96, 128, 224, 256)
GRASP_LIFT = 0.03  # the "grasped" stage: a grasp target lifted >= 3 cm above its settled height


@dataclasses.dataclass
class SimState:
    """A full initial state: joint positions plus the poses of mocap-mounted fixtures.

    Velocities are zero; :meth:`TableTopSim.reset` applies the state then lets the scene settle for
    ``settle_steps`` control steps with the arm holding still (deterministic), so a stored
    :class:`SimState` reproduces the same episode start on any machine.
    """

    qpos: np.ndarray  # [nq]
    mocap_pos: np.ndarray  # [nmocap, 3]
    mocap_quat: np.ndarray  # [nmocap, 4]


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def _canonical_quat(q: np.ndarray) -> np.ndarray:
    return -q if q[0] < 0 else q


class SimView:
    """Read-only access to the scene by object name, for predicates and analysis."""

    def __init__(self, sim: TableTopSim):
        self._sim = sim

    def pos(self, name: str) -> np.ndarray:
        return self._sim.data.xpos[self._sim.body_id(name)].copy()

    def quat(self, name: str) -> np.ndarray:
        return _canonical_quat(self._sim.data.xquat[self._sim.body_id(name)].copy())

    def joint(self, name: str) -> float:
        return float(self._sim.data.qpos[self._sim.joint_qadr(name)])

    def joint_fraction(self, name: str) -> float:
        lo, hi = self._sim.joint_range(name)
        return (self.joint(name) - lo) / (hi - lo)

    def joint_fraction_max(self, name: str) -> float:
        """Largest fraction this joint reached since reset (buttons spring back)."""
        return self._sim.joint_max_fraction(name)

    def in_contact(self, a: str, b: str) -> bool:
        return self._sim.in_contact(a, b)

    def touches_gripper(self, name: str) -> bool:
        return self._sim.touches_gripper(name)

    def settled_z(self, name: str) -> float:
        return self._sim.settled_z[name]

    def spec(self, name: str):
        return self._sim.task.object_map[name]

    @property
    def ee_pos(self) -> np.ndarray:
        return self._sim.data.site_xpos[self._sim.tcp_id].copy()


class TableTopSim:
    """Builds and runs one task's scene.

    Args:
        task: the :class:`TaskSpec`.
        image_size: square image side for both cameras (one of ``SUPPORTED_IMAGE_SIZES``).
        cameras: which cameras :meth:`render` draws (subset of ``keys.CAMERAS``; ``()`` = no rendering).
        render: :class:`~tclewm_rl.envs.scene.RenderConfig`.
        controller: :class:`~tclewm_rl.envs.controller.ControllerConfig`.
        settle_steps: control steps the scene settles after an initial state is applied.
        arm_noise: uniform noise [rad] added to the home joint configuration in sampled states.

    Examples:
        >>> from tclewm_rl.envs.registry import get_task
        >>> sim = TableTopSim(get_task("smoke", "pick_place_bowl"), cameras=())
        >>> sim.reset(np.random.default_rng(0))
        >>> obs = sim.step(np.zeros(7))
        >>> obs["ee_pos"].shape, obs["success"]
        ((3,), False)
    """

    def __init__(
        self,
        task: TaskSpec,
        *,
        image_size: int = 64,
        cameras: tuple[str, ...] = keys.CAMERAS,
        render: scene_lib.RenderConfig | None = None,
        controller: ControllerConfig | None = None,
        settle_steps: int = 10,
        arm_noise: float = 0.02,
    ):
        if image_size not in SUPPORTED_IMAGE_SIZES:
            raise ValueError(
                f"image_size={image_size!r} is not supported; choose one of {SUPPORTED_IMAGE_SIZES}"
            )
        bad = [c for c in cameras if c not in keys.CAMERAS]
        if bad or len(set(cameras)) != len(cameras):
            raise ValueError(f"cameras={cameras!r} must be distinct names from {keys.CAMERAS}")
        self.task = task
        self.image_size = image_size
        self.cameras = tuple(cameras)
        self.render_config = render or scene_lib.RenderConfig()
        self.controller_config = controller or ControllerConfig()
        self.settle_steps = settle_steps
        self.arm_noise = arm_noise
        self.names = robot_lib.RobotNames()
        self.model = self._compile()
        self.data = mujoco.MjData(self.model)
        self.control_dt = self.model.opt.timestep * scene_lib.CONTROL_SUBSTEPS
        self.controller = EEDeltaController(
            self.model, self.data, self.names, self.controller_config, self.control_dt
        )
        self._index()
        self.view = SimView(self)
        self.settled_z: dict[str, float] = {}
        self._renderer = None
        self._contacts_at = -1
        self._contact_pairs: set[tuple[int, int]] = set()
        self.steps = 0

    # ---------------------------------------------------------------- building
    def _compile(self) -> mujoco.MjModel:
        arena = scene_lib.build_arena(self.render_config, max_image_size=max(SUPPORTED_IMAGE_SIZES))
        arena.attach(robot_lib.build_robot())
        for obj in self.task.objects:
            frame = arena.attach(obj.build())
            if obj.fixed:
                frame.mocap = "true"
            else:
                frame.add("freejoint")
        return mujoco.MjModel.from_xml_string(arena.to_xml_string(), arena.get_assets())

    def _index(self) -> None:
        m = self.model
        self.tcp_id = m.site(self.names.tcp_site).id
        self.arm_qadr = self.controller.qadr
        self.arm_dofadr = self.controller.dofadr
        self.finger_qadr = self.controller.finger_qadr
        self.home = np.array(robot_lib.HOME_QPOS)
        self.wrap_mask = np.array([j in robot_lib.WRAPPING_JOINTS for j in robot_lib.ARM_JOINTS])
        self._body_ids: dict[str, int] = {}
        self._obj_of_body = np.full(m.nbody, -1)
        self._obj_index: dict[str, int] = {}
        self._free_qadr: dict[str, int] = {}
        self._mocap_id: dict[str, int] = {}
        self._joint_info: dict[str, tuple[int, float, float]] = {}
        for k, obj in enumerate(self.task.objects):
            bid = m.body(f"{obj.name}/").id
            self._body_ids[obj.name] = bid
            self._obj_index[obj.name] = k
            for part in obj.parts:
                self._body_ids[f"{obj.name}_{part}"] = m.body(f"{obj.name}/{part}").id
            for j in obj.joints:
                jid = m.joint(f"{obj.name}/{j}").id
                lo, hi = m.jnt_range[jid]
                self._joint_info[f"{obj.name}_{j}"] = (int(m.jnt_qposadr[jid]), float(lo), float(hi))
            if obj.fixed:
                self._mocap_id[obj.name] = int(m.body_mocapid[bid])
            else:
                jid = m.body_jntadr[bid]
                self._free_qadr[obj.name] = int(m.jnt_qposadr[jid])
        robot_root = m.body("jaco/").id
        for b in range(m.nbody):
            root = m.body_rootid[b]
            for name, bid in self._body_ids.items():
                if root == bid and name in self._obj_index:
                    self._obj_of_body[b] = self._obj_index[name]
        self._geom_obj = self._obj_of_body[m.geom_bodyid]  # [ngeom], -1 = not an object
        self._robot_geom = m.body_rootid[m.geom_bodyid] == robot_root
        gripper_bodies = {m.body(n).id for n in (self.names.hand_body, "jaco/finger_left_body",
                                                  "jaco/finger_right_body")}  # fmt: skip
        self._gripper_geom = np.isin(m.geom_bodyid, list(gripper_bodies))
        self._max_frac: dict[str, float] = {}
        self._badqacc = 0

    # ---------------------------------------------------------------- names
    def body_id(self, name: str) -> int:
        try:
            return self._body_ids[name]
        except KeyError:
            raise KeyError(f"no object or part {name!r} in task {self.task.full_name}; "
                           f"known: {sorted(self._body_ids)}") from None  # fmt: skip

    def joint_qadr(self, name: str) -> int:
        return self._joint_info[self._check_joint(name)][0]

    def joint_range(self, name: str) -> tuple[float, float]:
        _, lo, hi = self._joint_info[self._check_joint(name)]
        return lo, hi

    def joint_max_fraction(self, name: str) -> float:
        return self._max_frac[self._check_joint(name)]

    def _check_joint(self, name: str) -> str:
        if name not in self._joint_info:
            raise KeyError(f"no articulated joint {name!r} in task {self.task.full_name}; "
                           f"known: {sorted(self._joint_info)}")  # fmt: skip
        return name

    # ---------------------------------------------------------------- contacts
    def _pairs(self) -> set[tuple[int, int]]:
        if self._contacts_at != self.steps:
            pairs = set()
            d = self.data
            g1 = d.contact.geom1[: d.ncon]
            g2 = d.contact.geom2[: d.ncon]
            for a, b in zip(g1, g2):
                oa, ob = self._geom_obj[a], self._geom_obj[b]
                ga = -2 if self._gripper_geom[a] else oa
                gb = -2 if self._gripper_geom[b] else ob
                pairs.add((min(ga, gb), max(ga, gb)))
            self._contact_pairs = pairs
            self._contacts_at = self.steps
        return self._contact_pairs

    def in_contact(self, a: str, b: str) -> bool:
        ia, ib = self._obj_index[a], self._obj_index[b]
        return (min(ia, ib), max(ia, ib)) in self._pairs()

    def touches_gripper(self, name: str) -> bool:
        return (-2, self._obj_index[name]) in self._pairs()

    # ---------------------------------------------------------------- states
    def sample_state(self, rng: np.random.Generator) -> SimState:
        """Draw a randomized initial state from the task's layout (no physics is run)."""
        objects = self.task.object_map
        poses = self.task.layout.sample(rng, objects)
        missing = set(objects) - set(poses)
        if missing:
            raise ValueError(
                f"layout of {self.task.full_name} placed {sorted(poses)} but not {sorted(missing)}"
            )
        qpos = self.model.qpos0.copy()
        qpos[self.arm_qadr] = self.home + rng.uniform(-self.arm_noise, self.arm_noise, 6)
        qpos[self.finger_qadr] = robot_lib.FINGER_RANGE[1]
        mocap_pos = np.zeros((self.model.nmocap, 3))
        mocap_quat = np.tile([1.0, 0, 0, 0], (self.model.nmocap, 1))
        for name, pose in poses.items():
            self._place(name, pose, qpos, mocap_pos, mocap_quat)
        for jname, (lo, hi) in self.task.joint_init.items():
            adr, jlo, jhi = self._joint_info[self._check_joint(jname)]
            qpos[adr] = jlo + rng.uniform(lo, hi) * (jhi - jlo)
        return SimState(qpos, mocap_pos, mocap_quat)

    def _place(self, name: str, pose: Pose2D, qpos, mocap_pos, mocap_quat) -> None:
        pos = np.array([pose.x, pose.y, pose.z + 1e-4])
        quat = _yaw_quat(pose.yaw)
        if name in self._mocap_id:
            mocap_pos[self._mocap_id[name]] = pos
            mocap_quat[self._mocap_id[name]] = quat
        else:
            adr = self._free_qadr[name]
            qpos[adr : adr + 3] = pos
            qpos[adr + 3 : adr + 7] = quat

    def get_state(self) -> SimState:
        d = self.data
        return SimState(d.qpos.copy(), d.mocap_pos.copy(), d.mocap_quat.copy())

    def reset(self, rng: np.random.Generator | None = None, state: SimState | None = None) -> None:
        """Apply ``state`` (or a state sampled with ``rng``), settle, and record settled heights."""
        if state is None:
            if rng is None:
                raise ValueError("reset needs either rng (to sample a state) or state")
            state = self.sample_state(rng)
        if state.qpos.shape != (self.model.nq,) or state.mocap_pos.shape != (self.model.nmocap, 3):
            raise ValueError(
                f"state does not fit task {self.task.full_name}: qpos {state.qpos.shape} "
                f"vs ({self.model.nq},), "
                f"mocap_pos {state.mocap_pos.shape} vs ({self.model.nmocap}, 3); regenerate the init states"
            )
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = state.qpos
        self.data.mocap_pos[:] = state.mocap_pos
        self.data.mocap_quat[:] = state.mocap_quat
        mujoco.mj_forward(self.model, self.data)
        self.controller.reset()
        self.controller.q_des = self.data.qpos[self.arm_qadr].copy()
        self._badqacc = int(self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
        self.steps = 0
        self._max_frac = {j: 0.0 for j in self._joint_info}
        hold = np.zeros(7, dtype=np.float64)
        hold[6] = -1.0
        for _ in range(self.settle_steps):
            self._physics_step(hold, set_action=False)
        self.settled_z = {o.name: float(self.data.xpos[self._body_ids[o.name], 2]) for o in self.task.objects}
        self.steps = 0
        self._contacts_at = -1
        self._update_max_frac()

    # ---------------------------------------------------------------- stepping
    def _physics_step(self, action: np.ndarray, set_action: bool = True) -> None:
        if set_action:
            self.controller.set_action(action)
        else:
            self.controller.finger_target = robot_lib.FINGER_RANGE[1] * (1.0 - action[6]) / 2.0
        m, d = self.model, self.data
        for _ in range(scene_lib.CONTROL_SUBSTEPS):
            self.controller.apply()
            mujoco.mj_step(m, d)
        bad = int(d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
        if bad != self._badqacc or not np.all(np.isfinite(d.qpos)):
            raise RuntimeError(
                f"physics became unstable in task {self.task.full_name} at step {self.steps} "
                "(MuJoCo reported bad accelerations or non-finite state); this is a bug, please report it "
                "with the seed/init state"
            )
        self.steps += 1

    def _update_max_frac(self) -> None:
        for j, (adr, lo, hi) in self._joint_info.items():
            self._max_frac[j] = max(self._max_frac[j], (float(self.data.qpos[adr]) - lo) / (hi - lo))

    def step(self, action: np.ndarray) -> dict:
        """Advance one control step (``CONTROL_SUBSTEPS`` physics steps) and return observations."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (keys.ACTION_DIM,):
            raise ValueError(
                f"action must have shape ({keys.ACTION_DIM},) = (dpos 3, daxis-angle 3, gripper 1), "
                f"got {action.shape}"
            )
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action must be finite, got {action.tolist()}; check the policy output")
        self._physics_step(np.clip(action, -1.0, 1.0))
        self._update_max_frac()
        return self.observe()

    # ---------------------------------------------------------------- observations
    def joint_pos(self) -> np.ndarray:
        q = self.data.qpos[self.arm_qadr]
        wrapped = self.home + (q - self.home + np.pi) % (2 * np.pi) - np.pi
        return np.where(self.wrap_mask, wrapped, q)

    def privileged(self) -> dict[str, np.ndarray]:
        d = self.data
        out = {}
        for name, bid in self._body_ids.items():
            out[f"{name}_pose"] = np.concatenate([d.xpos[bid], _canonical_quat(d.xquat[bid])])
        for j, (adr, _, _) in self._joint_info.items():
            out[j] = d.qpos[adr : adr + 1].copy()
        return out

    def success(self) -> bool:
        return bool(self.task.success(self.view))

    def grasped(self) -> bool:
        """Any of the task's ``grasp_targets`` lifted >= 3 cm above its settled height (paper's
        stage-wise analysis); always False for a task without a lift stage."""
        z = self.data.xpos[:, 2]
        return any(z[self._body_ids[t]] - self.settled_z[t] >= GRASP_LIFT for t in self.task.grasp_targets)

    def observe(self) -> dict:
        d = self.data
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, d.site_xmat[self.tcp_id])
        return {
            "ee_pos": d.site_xpos[self.tcp_id].copy(),
            "ee_quat": _canonical_quat(quat),
            "gripper_qpos": d.qpos[self.finger_qadr].copy(),
            "joint_pos": self.joint_pos(),
            "joint_vel": d.qvel[self.arm_dofadr].copy(),
            "privileged": self.privileged(),
            "success": self.success(),
            "grasped": bool(self.grasped()),
        }

    # ---------------------------------------------------------------- rendering
    def render(self) -> dict[str, np.ndarray]:
        """Both cameras as uint8 ``[3, H, W]`` arrays (one renderer, created on first use)."""
        if not self.cameras:
            return {}
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
            flags = self._renderer.scene.flags
            flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.render_config.shadows
            flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = self.render_config.reflections
            flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False
            self._scene_option = mujoco.MjvOption()
            self._cam_ids = {
                c: self.model.camera(c if c == keys.AGENTVIEW else self.names.wrist_camera).id
                for c in self.cameras
            }
        out = {}
        for cam, cid in self._cam_ids.items():
            self._renderer.update_scene(self.data, camera=cid, scene_option=self._scene_option)
            out[cam] = np.ascontiguousarray(self._renderer.render().transpose(2, 0, 1))
        return out

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
