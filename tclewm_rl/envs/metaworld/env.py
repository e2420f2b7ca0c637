"""One Meta-World v3 task as a TorchRL ``EnvBase`` (batch size ``[]``), following the env contract of
:mod:`tclewm_rl.envs.benchmark`.

Keys: ``("pixels", camera)`` uint8 ``[3, H, W]``; ``("proprio", "ee_pos")`` [3] (hand xyz) and
``("proprio", "gripper_distance")`` [1] (finger distance / 0.1 m, clipped to [0, 1]): the first 4
values of Meta-World's observation, what CortexBench feeds its policy; ``("privileged", "state")``
[39]: Meta-World's full goal-observable observation (hand, gripper, objects, the previous frame's
18 values, goal), which the scripted expert and the oracle arm read; ``"success"`` bool [1] from
Meta-World's ``info["success"]``; ``"reward"`` float32 [1] = success (as on our own suites; Meta-World's
shaped reward is not used by any stage); ``"task_id"``, ``"step"``, ``"done"/"terminated"/"truncated"``.

Initial states are seeds: Meta-World draws a task's layout (object and goal positions) from its
env's seeded generator (``seeded_rand_vec``), so evaluation init state ``i`` is the layout drawn
after ``seed(INIT_STATE_SEEDS[i])``, the same on every machine; ``reset()`` without an index draws a
seed from the env's own generator (never one of the evaluation seeds).

Rendering uses ``mujoco.Renderer`` on Meta-World's own model and data (never dm_control's
``physics.render`` in the same process: frames come back corrupted) with shadows, reflections and
multisampling off by default (:class:`~tclewm_rl.envs.scene.RenderConfig`): Meta-World's default
scene (4096 shadow maps, 4x multisampling, reflections) steps and renders at 11-13 steps/s at 64 px
on this project's machine, the fast settings at 81-93.
"""

from __future__ import annotations

import logging
import math
import warnings

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from tclewm_rl import keys
from tclewm_rl.envs.scene import RenderConfig

logger = logging.getLogger(__name__)

INIT_STATE_INDEX = "init_state_index"
EPISODE_LENGTH = 500  # Meta-World's max_path_length and CortexBench's rollout length
N_INIT_STATES = 50  # fixed evaluation layouts per task (Meta-World's own MT1 also fixes 50 goals)
# Evaluation seeds, disjoint from what reset() draws for training layouts (see _draw_seed).
INIT_STATE_SEEDS: tuple[int, ...] = tuple(1_000_000 + i for i in range(N_INIT_STATES))
STATE_DIM = 39
ACTION_DIM = 4
GRIPPER_INDEX = 3
GRIPPER_DISTANCE = (keys.PROPRIO, "gripper_distance")  # [1]
PROPRIO_KEYS: tuple[tuple[str, str], ...] = (keys.EE_POS, GRIPPER_DISTANCE)
STATE = (keys.PRIVILEGED, "state")  # [39]

# CortexBench's camera, defined only in the Meta-World fork it pins (suraj-nair-1/metaworld, commit
# 4e896a5 "Adding more cameras", xyz_base.xml): <camera name="top_cap2" mode="targetbody"
# target="tablelink" pos="0 0.9 0.6"/>. Farama's v3 has the same "tablelink" body (at 0 0.6 0) but
# not the camera, so it is rebuilt here as a free camera: MuJoCo's targetbody mode points the camera
# at the target body's origin with no roll (x axis orthogonal to world z), which is exactly a free
# camera with that look-at point, distance, azimuth and elevation, and the same default fovy (45).
TOP_CAP2_POS = (0.0, 0.9, 0.6)
TOP_CAP2_TARGET_BODY = "tablelink"
TOP_CAP2 = "top_cap2"
DEFAULT_CAMERA = TOP_CAP2
# Meta-World's own named cameras (Farama v3 xyz_base.xml), renderable as they are.
NAMED_CAMERAS = ("topview", "corner", "corner2", "corner3", "corner4", "behindGripper", "gripperPOV")
CAMERAS = (TOP_CAP2, *NAMED_CAMERAS)
MAX_IMAGE_SIZE = 1024


def _flag_spec() -> Categorical:
    return Categorical(2, shape=(1,), dtype=torch.bool)


def free_camera_looking_at(pos, target):
    """``(lookat, distance, azimuth, elevation)`` of a MuJoCo free camera at ``pos`` looking at ``target``.

    A free camera sits at ``lookat - distance * (cos(el) cos(az), cos(el) sin(az), sin(el))`` (degrees).

    Examples:
        >>> lookat, d, az, el = free_camera_looking_at((0.0, 0.9, 0.6), (0.0, 0.6, 0.0))
        >>> round(d, 4), round(az, 1), round(el, 2)
        (0.6708, -90.0, -63.43)
    """
    pos, target = np.asarray(pos, dtype=float), np.asarray(target, dtype=float)
    fwd = target - pos
    distance = float(np.linalg.norm(fwd))
    if distance == 0:
        raise ValueError(f"camera at {pos.tolist()} cannot look at itself")
    fwd /= distance
    azimuth = math.degrees(math.atan2(fwd[1], fwd[0]))
    elevation = math.degrees(math.asin(float(np.clip(fwd[2], -1.0, 1.0))))
    return target, distance, azimuth, elevation


def _task_class(task: str):
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    from tclewm_rl.envs.metaworld.mend import mended_class

    return mended_class(ALL_V3_ENVIRONMENTS[task])


class MetaWorldEnv(EnvBase):
    """A Meta-World v3 task (module docstring for keys, init states and rendering).

    Args:
        task: Meta-World's task name, e.g. ``"drawer-open-v3"``.
        task_id: value of the ``"task_id"`` entry (index within the benchmark's task list).
        image_size: image side in pixels.
        cameras: cameras to render, from :data:`CAMERAS`; ``()`` drops the pixel keys.
        render: :class:`~tclewm_rl.envs.scene.RenderConfig` (fast settings by default).
        seed: seed of the generator that draws training layouts (``None``: nondeterministic).
        max_steps: truncation horizon (at most Meta-World's 500).
        terminate_on_success: end an episode when it succeeds. Off by default, as in CortexBench,
            which reads success at the last of 500 steps.
        eval_init_states: every reset takes the next evaluation init state (0, 1, ..., 49, 0, ...).
        device: torch device of the output tensors.

    Examples:
        >>> env = MetaWorldEnv("reach-v3", cameras=(), seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "privileged", "state"].shape, td["next", "proprio", "ee_pos"].shape
        (torch.Size([3, 39]), torch.Size([3, 3]))
    """

    def __init__(
        self,
        task: str,
        *,
        task_id: int = 0,
        image_size: int = 64,
        cameras: tuple[str, ...] = (DEFAULT_CAMERA,),
        render: RenderConfig | None = None,
        seed: int | None = None,
        max_steps: int | None = None,
        terminate_on_success: bool = False,
        eval_init_states: bool = False,
        device: str | torch.device = "cpu",
    ):
        super().__init__(device=device, batch_size=torch.Size([]))
        cameras = tuple(cameras)
        unknown = [c for c in cameras if c not in CAMERAS]
        if unknown or len(set(cameras)) != len(cameras):
            raise ValueError(f"cameras={cameras!r}: expected distinct names from {list(CAMERAS)}")
        if not isinstance(image_size, int) or not 1 <= image_size <= MAX_IMAGE_SIZE:
            raise ValueError(f"image_size={image_size!r} must be an int in [1, {MAX_IMAGE_SIZE}]")
        self.max_steps = int(max_steps or EPISODE_LENGTH)
        if not 1 <= self.max_steps <= EPISODE_LENGTH:
            raise ValueError(
                f"max_steps={max_steps!r} must be in [1, {EPISODE_LENGTH}] (Meta-World refuses to step past "
                f"its max_path_length of {EPISODE_LENGTH})"
            )
        self.task = task
        self.task_id = int(task_id)
        self.image_size = image_size
        self.cameras = cameras
        self.render_config = render or RenderConfig()
        self.terminate_on_success = terminate_on_success
        self.eval_init_states = eval_init_states
        self.rng = np.random.default_rng(seed)
        self._next_init = 0
        self.init_state_index = -1
        self.steps = 0
        self.mw = self._build_task_env(task)
        self._renderer = None
        self._make_specs()

    @staticmethod
    def _build_task_env(task: str):
        env = _task_class(task)(render_mode=None)
        # Goal-observable, as CortexBench's *-goal-observable envs and as the scripted policies need
        # (they read the goal from the last 3 values); the cached observation space is recomputed
        # so that step() does not clip the goal to the hidden-goal zeros.
        env._partially_observable = False
        if "sawyer_observation_space" in env.__dict__:
            del env.sawyer_observation_space
        env._set_task_called = True
        # Layouts from the env's seeded generator (np_random), not frozen and not the global numpy RNG.
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        return env

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        f32 = torch.float32
        obs = {}
        if self.cameras:
            H = W = self.image_size
            obs[keys.PIXELS] = Composite(
                {c: Bounded(0, 255, shape=(3, H, W), dtype=torch.uint8) for c in self.cameras}
            )
        obs[keys.PROPRIO] = Composite(
            {
                keys.EE_POS[1]: Unbounded(shape=(3,), dtype=f32),
                GRIPPER_DISTANCE[1]: Unbounded(shape=(1,), dtype=f32),
            }
        )
        obs[keys.PRIVILEGED] = Composite({STATE[1]: Unbounded(shape=(STATE_DIM,), dtype=f32)})
        obs[keys.TASK_ID] = Unbounded(shape=(), dtype=torch.int64)
        obs[keys.STEP] = Unbounded(shape=(), dtype=torch.int64)
        obs[keys.SUCCESS] = _flag_spec()
        self.observation_spec = Composite(obs)
        self.action_spec = Bounded(-1.0, 1.0, shape=(ACTION_DIM,), dtype=f32)
        self.reward_spec = Unbounded(shape=(1,), dtype=f32)
        self.done_spec = Composite(
            {keys.DONE: _flag_spec(), keys.TERMINATED: _flag_spec(), keys.TRUNCATED: _flag_spec()}
        )

    @property
    def control_dt(self) -> float:
        """Seconds per control step (Meta-World: 5 physics steps of 2.5 ms)."""
        return float(self.mw.model.opt.timestep * self.mw.frame_skip)

    # ------------------------------------------------------------------ rendering
    def _make_renderer(self):
        import mujoco

        model = self.mw.model
        cfg = self.render_config
        # Offscreen buffer and quality are read when the GL context is made, so set them first.
        model.vis.quality.offsamples = cfg.multisamples
        if not cfg.shadows:
            model.vis.quality.shadowsize = 0
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), self.image_size)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), self.image_size)
        renderer = mujoco.Renderer(model, self.image_size, self.image_size)
        flags = renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = cfg.shadows
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = cfg.reflections
        cams = {}
        for name in self.cameras:
            if name == TOP_CAP2:
                cam = mujoco.MjvCamera()
                cam.type = mujoco.mjtCamera.mjCAMERA_FREE
                target = self.mw.data.body(TOP_CAP2_TARGET_BODY).xpos.copy()
                lookat, distance, azimuth, elevation = free_camera_looking_at(TOP_CAP2_POS, target)
                cam.lookat[:], cam.distance, cam.azimuth, cam.elevation = lookat, distance, azimuth, elevation
                cams[name] = cam
            else:
                cams[name] = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        self._cams = cams
        return renderer

    def render_frames(self) -> dict[str, np.ndarray]:
        """The current frame of each camera, uint8 ``[3, H, W]``."""
        if self._renderer is None:
            self._renderer = self._make_renderer()
        out = {}
        for name, cam in self._cams.items():
            self._renderer.update_scene(self.mw.data, camera=cam)
            out[name] = np.ascontiguousarray(self._renderer.render().transpose(2, 0, 1))
        return out

    # ------------------------------------------------------------------ helpers
    def _obs_td(self, state: np.ndarray, success: bool) -> TensorDict:
        f32 = torch.float32
        state_t = torch.as_tensor(np.asarray(state, dtype=np.float32))
        out = {
            keys.PROPRIO: {keys.EE_POS[1]: state_t[:3].clone(), GRIPPER_DISTANCE[1]: state_t[3:4].clone()},
            keys.PRIVILEGED: {STATE[1]: state_t.to(f32)},
            keys.TASK_ID: torch.tensor(self.task_id, dtype=torch.int64),
            keys.STEP: torch.tensor(self.steps, dtype=torch.int64),
            keys.SUCCESS: torch.tensor([bool(success)]),
        }
        if self.cameras:
            out[keys.PIXELS] = {c: torch.from_numpy(img) for c, img in self.render_frames().items()}
        return TensorDict(out, batch_size=[], device=self.device)

    def _draw_seed(self) -> int:
        # A training layout's seed, never one of the evaluation seeds (so that no demonstration
        # starts where an evaluation rollout does).
        while True:
            seed = int(self.rng.integers(0, 2**31 - 1))
            if seed not in INIT_STATE_SEEDS:
                return seed

    def reset_to_seed(self, seed: int) -> np.ndarray:
        """Meta-World's layout for ``seed``; returns the 39-D state."""
        self.mw.seed(int(seed))
        state, _ = self.mw.reset()
        self.steps = 0
        return state

    # ------------------------------------------------------------------ EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        index = kwargs.pop(INIT_STATE_INDEX, None)
        if kwargs:
            raise TypeError(f"unexpected reset arguments {sorted(kwargs)}; supported: {INIT_STATE_INDEX}")
        if index is None and tensordict is not None and INIT_STATE_INDEX in tensordict.keys():
            index = int(tensordict.get(INIT_STATE_INDEX).reshape(-1)[0])
        if index is None and self.eval_init_states:
            index = self._next_init
            self._next_init = (self._next_init + 1) % N_INIT_STATES
        if index is not None and int(index) >= 0:
            index = int(index)
            if index >= N_INIT_STATES:
                raise IndexError(
                    f"{INIT_STATE_INDEX}={index} out of range: {self.task} has {N_INIT_STATES} evaluation "
                    f"init states (0 to {N_INIT_STATES - 1})"
                )
            state = self.reset_to_seed(INIT_STATE_SEEDS[index])
            self.init_state_index = index
        else:
            state = self.reset_to_seed(self._draw_seed())
            self.init_state_index = -1
        td = self._obs_td(state, False)
        false = torch.zeros(1, dtype=torch.bool, device=self.device)
        td.set(keys.DONE, false.clone())
        td.set(keys.TERMINATED, false.clone())
        td.set(keys.TRUNCATED, false.clone())
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION)
        if action.shape != (ACTION_DIM,):
            raise ValueError(
                f"action must have shape ({ACTION_DIM},), got {tuple(action.shape)}; "
                "for several envs use ParallelEnv/SerialEnv"
            )
        action_np = action.detach().cpu().double().numpy()
        if not np.all(np.isfinite(action_np)):
            raise ValueError(f"action must be finite, got {action_np.tolist()}; check the policy output")
        if self.steps >= self.max_steps:
            raise RuntimeError(f"episode of {self.task} already ended at step {self.steps}; reset the env")
        # Meta-World clips the xyz part itself but passes the gripper value straight to the actuators.
        state, _, _, _, info = self.mw.step(np.clip(action_np, -1.0, 1.0))
        self.steps += 1
        success = bool(info["success"])
        td = self._obs_td(state, success)
        terminated = success and self.terminate_on_success
        truncated = self.steps >= self.max_steps and not terminated
        td.set(keys.REWARD, torch.tensor([float(success)], dtype=torch.float32, device=self.device))
        td.set(keys.TERMINATED, torch.tensor([terminated], device=self.device))
        td.set(keys.TRUNCATED, torch.tensor([truncated], device=self.device))
        td.set(keys.DONE, torch.tensor([terminated or truncated], device=self.device))
        return td

    def _set_seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.mw.close()
        super().close(raise_if_closed=raise_if_closed)
