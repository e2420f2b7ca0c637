"""TorchRL ``EnvBase`` over :class:`~tclewm_rl.envs.core.TableTopSim`.

Keys (``tclewm_rl.keys``; see docs/design.md): ``("pixels", "agentview" | "wrist")`` uint8 ``[3, H, W]``,
``("proprio", "ee_pos" [3] | "ee_quat" [4] (w, x, y, z, w >= 0) | "gripper_qpos" [2] |
"joint_pos" [6] | "joint_vel" [6])``, ``("privileged", "<object>_pose" [7] | "<fixture>_<joint>" [1])``,
``"task_id"`` int64 ``[]``, ``"step"`` int64 ``[]`` (control steps since reset), ``"success"`` and
``"grasped"`` bool ``[1]`` (also under ``"next"`` after a step), ``"reward"`` float32 ``[1]`` (1 on
success), ``"done"/"terminated"/"truncated"`` bool ``[1]``. ``terminated`` = success (when
``terminate_on_success``), ``truncated`` = ``max_steps`` reached.

Initial states: ``env.reset()`` samples a randomized layout from the env's seeded generator;
``env.reset(init_state_index=i)`` (or a reset tensordict holding ``"init_state_index"``) starts from
the task's fixed evaluation state ``i`` (:mod:`tclewm_rl.envs.init_states`). With
``eval_init_states=True`` every reset takes the next evaluation state in turn (0, 1, ..., 49, 0, ...),
which is how to evaluate inside ``ParallelEnv``/collectors.
"""

from __future__ import annotations

import logging

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from tclewm_rl import keys
from tclewm_rl.envs import registry
from tclewm_rl.envs.controller import ControllerConfig
from tclewm_rl.envs.core import TableTopSim
from tclewm_rl.envs.scene import RenderConfig
from tclewm_rl.envs.tasks.base import TaskSpec

logger = logging.getLogger(__name__)

INIT_STATE_INDEX = "init_state_index"


def _flag_spec() -> Categorical:
    return Categorical(2, shape=(1,), dtype=torch.bool)


class TableTopEnv(EnvBase):
    """One task of the benchmark as a TorchRL environment (batch size ``[]``).

    Args:
        task: the :class:`~tclewm_rl.envs.tasks.base.TaskSpec`.
        task_id: value of the ``"task_id"`` entry (index within the suite).
        image_size: camera image side (64 default; see ``core.SUPPORTED_IMAGE_SIZES``).
        cameras: cameras to render; ``()`` drops the pixel keys (fast, e.g. for expert statistics).
        render: :class:`~tclewm_rl.envs.scene.RenderConfig` (fast settings by default).
        controller: :class:`~tclewm_rl.envs.controller.ControllerConfig`.
        seed: seed of the layout sampler (``None``: nondeterministic).
        max_steps: truncation horizon (default: the task's ``max_steps``).
        terminate_on_success: end the episode as soon as the success predicate holds (LIBERO).
        eval_init_states: every reset uses the next fixed evaluation init state.
        device: torch device of the output tensors.

    Examples:
        >>> from tclewm_rl.envs import make_env
        >>> env = make_env("smoke", "pick_place_bowl", seed=0, cameras=())
        >>> td = env.rollout(3)
        >>> td["next", "proprio", "ee_pos"].shape
        torch.Size([3, 3])
    """

    def __init__(
        self,
        task: TaskSpec,
        *,
        task_id: int = 0,
        image_size: int = 64,
        cameras: tuple[str, ...] = keys.CAMERAS,
        render: RenderConfig | None = None,
        controller: ControllerConfig | None = None,
        seed: int | None = None,
        max_steps: int | None = None,
        terminate_on_success: bool = True,
        eval_init_states: bool = False,
        device: str | torch.device = "cpu",
    ):
        super().__init__(device=device, batch_size=torch.Size([]))
        self.task = task
        self.task_id = int(task_id)
        self.max_steps = int(max_steps or task.max_steps)
        if self.max_steps < 1:
            raise ValueError(f"max_steps={max_steps} must be >= 1")
        self.terminate_on_success = terminate_on_success
        self.eval_init_states = eval_init_states
        self.sim = TableTopSim(task, image_size=image_size, cameras=tuple(cameras), render=render,
                               controller=controller)  # fmt: skip
        self.image_size = image_size
        self.cameras = tuple(cameras)
        self._init_states = None
        self._next_init = 0
        self.init_state_index = -1
        self.rng = np.random.default_rng(seed)
        self._make_specs()

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        H = W = self.image_size
        n_j = len(self.sim.arm_qadr)
        obs = {}
        if self.cameras:
            obs[keys.PIXELS] = Composite(
                {c: Bounded(0, 255, shape=(3, H, W), dtype=torch.uint8) for c in self.cameras}
            )
        f32 = torch.float32
        obs[keys.PROPRIO] = Composite(
            {
                keys.EE_POS[1]: Unbounded(shape=(3,), dtype=f32),
                keys.EE_QUAT[1]: Unbounded(shape=(4,), dtype=f32),
                keys.GRIPPER_QPOS[1]: Unbounded(shape=(2,), dtype=f32),
                keys.JOINT_POS[1]: Unbounded(shape=(n_j,), dtype=f32),
                keys.JOINT_VEL[1]: Unbounded(shape=(n_j,), dtype=f32),
            }
        )
        priv = self.sim.privileged()
        obs[keys.PRIVILEGED] = Composite({k: Unbounded(shape=v.shape, dtype=f32) for k, v in priv.items()})
        obs[keys.TASK_ID] = Unbounded(shape=(), dtype=torch.int64)
        obs[keys.STEP] = Unbounded(shape=(), dtype=torch.int64)
        obs[keys.SUCCESS] = _flag_spec()
        obs[keys.GRASPED] = _flag_spec()
        self.observation_spec = Composite(obs)
        self.action_spec = Bounded(-1.0, 1.0, shape=(keys.ACTION_DIM,), dtype=f32)
        self.reward_spec = Unbounded(shape=(1,), dtype=f32)
        self.done_spec = Composite(
            {keys.DONE: _flag_spec(), keys.TERMINATED: _flag_spec(), keys.TRUNCATED: _flag_spec()}
        )

    @property
    def privileged_keys(self) -> list[str]:
        return list(self.observation_spec[keys.PRIVILEGED].keys())

    # ------------------------------------------------------------------ helpers
    def _obs_td(self, obs: dict) -> TensorDict:
        f32 = torch.float32
        out = {
            keys.PROPRIO: {
                keys.EE_POS[1]: torch.as_tensor(obs["ee_pos"], dtype=f32),
                keys.EE_QUAT[1]: torch.as_tensor(obs["ee_quat"], dtype=f32),
                keys.GRIPPER_QPOS[1]: torch.as_tensor(obs["gripper_qpos"], dtype=f32),
                keys.JOINT_POS[1]: torch.as_tensor(obs["joint_pos"], dtype=f32),
                keys.JOINT_VEL[1]: torch.as_tensor(obs["joint_vel"], dtype=f32),
            },
            keys.PRIVILEGED: {k: torch.as_tensor(v, dtype=f32) for k, v in obs["privileged"].items()},
            keys.TASK_ID: torch.tensor(self.task_id, dtype=torch.int64),
            keys.STEP: torch.tensor(self.sim.steps, dtype=torch.int64),
            keys.SUCCESS: torch.tensor([obs["success"]]),
            keys.GRASPED: torch.tensor([obs["grasped"]]),
        }
        if self.cameras:
            out[keys.PIXELS] = {c: torch.from_numpy(img) for c, img in self.sim.render().items()}
        return TensorDict(out, batch_size=[], device=self.device)

    def init_states(self):
        """The task's fixed evaluation init states (loaded lazily)."""
        if self._init_states is None:
            from tclewm_rl.envs.init_states import load_init_states

            self._init_states = load_init_states(self.task.suite, self.task.name)
        return self._init_states

    # ------------------------------------------------------------------ EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        index = kwargs.pop(INIT_STATE_INDEX, None)
        if kwargs:
            raise TypeError(f"unexpected reset arguments {sorted(kwargs)}; supported: {INIT_STATE_INDEX}")
        if index is None and tensordict is not None and INIT_STATE_INDEX in tensordict.keys():
            index = int(tensordict.get(INIT_STATE_INDEX).reshape(-1)[0])
        if index is None and self.eval_init_states:
            index = self._next_init
            self._next_init = (self._next_init + 1) % len(self.init_states())
        if index is not None and int(index) >= 0:
            states = self.init_states()
            index = int(index)
            if index >= len(states):
                raise IndexError(f"{INIT_STATE_INDEX}={index} out of range: {self.task.full_name} has "
                                 f"{len(states)} evaluation init states")  # fmt: skip
            self.sim.reset(state=states[index])
            self.init_state_index = index
        else:
            self.sim.reset(rng=self.rng)
            self.init_state_index = -1
        td = self._obs_td(self.sim.observe())
        false = torch.zeros(1, dtype=torch.bool, device=self.device)
        td.set(keys.DONE, false.clone())
        td.set(keys.TERMINATED, false.clone())
        td.set(keys.TRUNCATED, false.clone())
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION)
        if action.shape != (keys.ACTION_DIM,):
            raise ValueError(
                f"action must have shape ({keys.ACTION_DIM},), got {tuple(action.shape)}; "
                "for several envs use ParallelEnv/SerialEnv"
            )
        action_np = action.detach().cpu().double().numpy()
        if not np.all(np.isfinite(action_np)):
            raise ValueError(f"action must be finite, got {action_np.tolist()}; check the policy output")
        obs = self.sim.step(action_np)
        td = self._obs_td(obs)
        success = bool(obs["success"])
        terminated = success and self.terminate_on_success
        truncated = self.sim.steps >= self.max_steps and not terminated
        td.set(keys.REWARD, torch.tensor([float(success)], dtype=torch.float32, device=self.device))
        td.set(keys.TERMINATED, torch.tensor([terminated], device=self.device))
        td.set(keys.TRUNCATED, torch.tensor([truncated], device=self.device))
        td.set(keys.DONE, torch.tensor([terminated or truncated], device=self.device))
        return td

    def _set_seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.sim.close()
        super().close(raise_if_closed=raise_if_closed)


def make_env(
    suite: str, task: str, *, image_size: int = 64, seed: int | None = None, **kwargs
) -> TableTopEnv:
    """Build ``suite/task`` as a TorchRL env (see :class:`TableTopEnv` for ``kwargs``).

    Examples:
        >>> env = make_env("smoke", "pick_place_bowl", seed=0)
        >>> env.reset()["pixels", "agentview"].shape
        torch.Size([3, 64, 64])
    """
    spec = registry.get_task(suite, task)
    return TableTopEnv(
        spec, task_id=registry.task_id(suite, task), image_size=image_size, seed=seed, **kwargs
    )


def _base_env(env) -> TableTopEnv:
    seen = env
    while not isinstance(seen, TableTopEnv):
        nxt = getattr(seen, "base_env", None)
        if nxt is None or nxt is seen:
            raise TypeError(
                f"make_expert needs a TableTopEnv (or a TransformedEnv around one), got "
                f"{type(env).__name__}; for ParallelEnv/SerialEnv of one task pass one single env "
                "of that task: the expert is batched"
            )
        seen = nxt
    return seen


def make_expert(env, *, seed: int | None = None):
    """Scripted expert of ``env``'s task as a batched ``TensorDictModule`` writing ``"action"``.

    Works on the env itself, on a ``TransformedEnv`` around it, and — built from one single env —
    on ``ParallelEnv``/``SerialEnv``/collectors of that same task (it reads only observation keys).

    Examples:
        >>> env = make_env("smoke", "pick_place_bowl", seed=0, cameras=())
        >>> expert = make_expert(env, seed=0)
        >>> env.rollout(2, expert)["action"].shape
        torch.Size([2, 7])
    """
    from tclewm_rl.envs.experts import make_expert_module

    base = _base_env(env)
    return make_expert_module(base.task, base.privileged_keys, seed=seed)
