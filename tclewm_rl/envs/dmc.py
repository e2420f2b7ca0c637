"""DeepMind Control tasks as a benchmark (``--suite dmc``): ``reacher-easy``, ``reacher-hard``.

The env is a small TorchRL ``EnvBase`` over ``dm_control.suite.load(domain, task)`` following the env
contract of :mod:`tclewm_rl.envs.benchmark`:

- ``("pixels", "fixed")`` uint8 ``[3, H, W]``: dm_control's own ``fixed`` camera (the one
  stable-worldmodel renders, camera id 0), drawn with ``mujoco.Renderer`` on ``physics.model.ptr`` /
  ``physics.data.ptr``. dm_control's ``physics.render`` is never called: its GL context and
  ``mujoco.Renderer``'s (which our LIBERO-shaped suites use) corrupt each other's frames when they share
  a process, so a process that holds both kinds of env must render both through ``mujoco.Renderer``.
- ``("proprio", "joint_pos")`` and ``("proprio", "joint_vel")`` ``[2]``: the arm's joint angles and
  velocities, what the arm's own sensors give. dm_control's third observation, ``to_target``, is
  left out: it gives away the target ball's position, which the pixels show anyway and which the
  joint-angle goal protocol (:mod:`tclewm_rl.planning.swm_protocol`) does not score.
- ``("privileged", "qpos" [nq] | "qvel" [nv] | "target_pos" [2])``: the joint angles (the state the
  goal protocol's success compares), the velocities and the target ball's position: all of the
  physics state, so :meth:`DMCEnv.reset` ``(state=...)`` restores a recorded step exactly.
- ``"action"`` ``[2]`` in ``[-1, 1]`` (reacher's actuators' own control range), no gripper.
- ``"success"``: the task's own reward is 1 (reacher: the finger touches the target ball). The data
  policy's episodes never end on it (``terminate_on_success`` is off by default, as LeWM's fixed
  200-step episodes).

One env step repeats its action for ``action_repeat`` dm_control control steps (2, as
stable-worldmodel's ``DMControlWrapper``, whose steps LeWM's frame skip 5, goal offset 25 and budget 50
count): 0.04 s, 25 Hz for reacher. Fixed evaluation init states come from the task's own episode
initialisation with a seed derived from ``(task, index)`` alone, so ``reset(init_state_index=i)`` is
deterministic and no file is needed; a plain ``reset()`` draws from the env's seeded generator.

Examples:
    >>> from tclewm_rl.envs.benchmark import get_benchmark
    >>> bench = get_benchmark("dmc")
    >>> env = bench.make_env("reacher-easy", seed=0)
    >>> td = env.rollout(3, bench.make_expert(env, seed=0))
    >>> td["next", "pixels", "fixed"].shape, td["action"].shape
    (torch.Size([3, 3, 64, 64]), torch.Size([3, 2]))
    >>> env.close()
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict, TensorDictBase  # noqa: E402
from tensordict.nn import TensorDictModuleBase  # noqa: E402
from torchrl.data import Bounded, Categorical, Composite, Unbounded  # noqa: E402
from torchrl.envs import EnvBase  # noqa: E402

from tclewm_rl import keys  # noqa: E402
from tclewm_rl.envs.benchmark import Benchmark, BenchmarkSpec  # noqa: E402
from tclewm_rl.envs.scene import RenderConfig  # noqa: E402

__all__ = ["DEFAULT_VISUALS", "DMCBenchmark", "DMCEnv", "RandomDataPolicy", "TASKS"]

CAMERA = "fixed"  # dm_control reacher's camera 0, stable-worldmodel's view
TASKS: tuple[str, ...] = ("reacher-easy", "reacher-hard")
ACTION_REPEAT = 2  # stable-worldmodel's DMControlWrapper.action_repeat
EPISODE_LENGTH = 200  # stable-worldmodel's Reacher data: max_episode_steps 200
FRAME_SKIP = 5  # LeWM's dmc frameskip
N_INIT_STATES = 50
INIT_STATE_INDEX = "init_state_index"
# SeedSequence entropy of the fixed evaluation init states: a training reset seeds the task's
# RandomState with one 32-bit word from the env's generator, an evaluation state with this 4-word
# state, so the two never coincide by construction of numpy's init_by_array vs init_genrand
_EVAL_ENTROPY = 0x5EED_D3C0
# dm_control's own look: mujoco's default scene (shadows, reflections) and reacher's 4x MSAA
DEFAULT_VISUALS = RenderConfig(shadows=True, reflections=True, multisamples=4)
PRIVILEGED_KEYS = ("qpos", "qvel", "target_pos")


def _flag() -> Categorical:
    return Categorical(2, shape=(1,), dtype=torch.bool)


def split_task(task: str) -> tuple[str, str]:
    """``"reacher-easy"`` -> ``("reacher", "easy")``; an unknown name lists the valid ones."""
    if task not in TASKS:
        raise ValueError(f"unknown dmc task {task!r}; valid tasks: {list(TASKS)}")
    domain, _, name = task.partition("-")
    return domain, name


class DMCEnv(EnvBase):
    """One dm_control suite task as a TorchRL env (batch size ``[]``; keys in the module docstring).

    Args:
        task: ``"<domain>-<task>"``, one of :data:`TASKS`.
        task_id: value of ``"task_id"``.
        image_size: camera image side.
        cameras: ``("fixed",)`` or ``()`` (no pixels: fast).
        render: visual options (:class:`~tclewm_rl.envs.scene.RenderConfig`; fast by default,
            :data:`DEFAULT_VISUALS` for dm_control's own look).
        seed: seed of the random resets (``None``: nondeterministic).
        max_steps: truncation horizon in env steps (default :data:`EPISODE_LENGTH`).
        action_repeat: dm_control control steps per env step.
        terminate_on_success: end the episode when the task's reward reaches 1.
        eval_init_states: every reset takes the next fixed evaluation init state.
        device: device of the output tensors.
    """

    def __init__(
        self,
        task: str = "reacher-easy",
        *,
        task_id: int = 0,
        image_size: int = 64,
        cameras: tuple[str, ...] = (CAMERA,),
        render: RenderConfig | None = None,
        seed: int | None = None,
        max_steps: int | None = None,
        action_repeat: int = ACTION_REPEAT,
        terminate_on_success: bool = False,
        eval_init_states: bool = False,
        device: str | torch.device = "cpu",
    ):
        from dm_control import suite

        super().__init__(device=device, batch_size=torch.Size([]))
        domain, name = split_task(task)
        cameras = tuple(cameras)
        if cameras not in ((), (CAMERA,)):
            raise ValueError(f"cameras={cameras!r}: dmc envs have one camera, ({CAMERA!r},), or () for none")
        for field, value in (("image_size", image_size), ("action_repeat", action_repeat)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{field}={value!r} must be an int >= 1")
        self.task, self.task_id = task, int(task_id)
        self.image_size, self.cameras = image_size, cameras
        self.render_config = render or RenderConfig()
        self.max_steps = int(max_steps or EPISODE_LENGTH)
        if self.max_steps < 1:
            raise ValueError(f"max_steps={max_steps} must be >= 1")
        self.action_repeat = action_repeat
        self.terminate_on_success = terminate_on_success
        self.eval_init_states = eval_init_states
        # no time limit of dm_control's own: truncation is ours (max_steps), so a dm_env LAST step
        # never asks for a reset in the middle of a goal-protocol run
        self._dm = suite.load(domain, name, task_kwargs={"time_limit": float("inf")})
        self.physics = self._dm.physics
        self.rng = np.random.default_rng(seed)
        self.steps, self._next_init, self.init_state_index = 0, 0, -1
        self._renderer = None
        self._reward = 0.0
        spec = self._dm.action_spec()
        if not (np.all(spec.minimum == -1.0) and np.all(spec.maximum == 1.0)):
            raise ValueError(f"{task}: action bounds {spec.minimum}..{spec.maximum} are not [-1, 1]")
        self.action_dim = int(spec.shape[0])
        self._make_specs()

    @property
    def control_hz(self) -> float:
        """Env steps per second: 1 / (dm_control's control timestep x action_repeat)."""
        return 1.0 / (self._dm.control_timestep() * self.action_repeat)

    def _make_specs(self) -> None:
        f32, H = torch.float32, self.image_size
        m = self.physics.model
        obs = {
            keys.PROPRIO: Composite(
                {
                    keys.JOINT_POS[1]: Unbounded(shape=(m.nq,), dtype=f32),
                    keys.JOINT_VEL[1]: Unbounded(shape=(m.nv,), dtype=f32),
                }
            ),
            keys.PRIVILEGED: Composite(
                {
                    "qpos": Unbounded(shape=(m.nq,), dtype=f32),
                    "qvel": Unbounded(shape=(m.nv,), dtype=f32),
                    "target_pos": Unbounded(shape=(2,), dtype=f32),
                }
            ),
            keys.TASK_ID: Unbounded(shape=(), dtype=torch.int64),
            keys.STEP: Unbounded(shape=(), dtype=torch.int64),
            keys.SUCCESS: _flag(),
        }
        if self.cameras:
            obs[keys.PIXELS] = Composite({CAMERA: Bounded(0, 255, shape=(3, H, H), dtype=torch.uint8)})
        self.observation_spec = Composite(obs)
        self.action_spec = Bounded(-1.0, 1.0, shape=(self.action_dim,), dtype=f32)
        self.reward_spec = Unbounded(shape=(1,), dtype=f32)
        self.done_spec = Composite({keys.DONE: _flag(), keys.TERMINATED: _flag(), keys.TRUNCATED: _flag()})

    # ------------------------------------------------------------------ state
    def get_state(self) -> dict[str, np.ndarray]:
        """The whole physics state (float64 copies): ``qpos``, ``qvel``, ``target_pos``."""
        p = self.physics
        return {"qpos": p.data.qpos.copy(), "qvel": p.data.qvel.copy(),
                "target_pos": p.named.model.geom_pos["target", ["x", "y"]].copy()}  # fmt: skip

    def _set_state(self, state) -> None:
        p = self.physics
        want = {k: np.asarray(torch.as_tensor(state[k]).double().cpu(), dtype=np.float64).reshape(-1)
                for k in PRIVILEGED_KEYS}  # fmt: skip
        for k, n in (("qpos", p.model.nq), ("qvel", p.model.nv), ("target_pos", 2)):
            if want[k].shape != (n,) or not np.all(np.isfinite(want[k])):
                raise ValueError(f"state[{k!r}] must be {n} finite values, got {want[k].tolist()}")
        with p.reset_context():  # sets the arrays, then mj_forward
            p.data.qpos[:] = want["qpos"]
            p.data.qvel[:] = want["qvel"]
            p.named.model.geom_pos["target", ["x", "y"]] = want["target_pos"]

    def _init_state(self, index: int) -> None:
        if not 0 <= index < N_INIT_STATES:
            raise IndexError(f"{INIT_STATE_INDEX}={index} out of range: {self.task} has {N_INIT_STATES} "
                             "evaluation init states")  # fmt: skip
        words = np.random.SeedSequence(_EVAL_ENTROPY, spawn_key=(TASKS.index(self.task), index))
        self._dm.task.random.seed(words.generate_state(4))
        self._dm.reset()

    # ------------------------------------------------------------------ observations
    def render(self) -> dict[str, np.ndarray]:
        """``{"fixed": uint8 [3, H, W]}`` through ``mujoco.Renderer`` (never ``physics.render``)."""
        import mujoco

        if not self.cameras:
            return {}
        if self._renderer is None:
            model = self.physics.model.ptr
            # MSAA is read from the model when the renderer's GL context is made
            model.vis.quality.offsamples = self.render_config.multisamples
            self._renderer = mujoco.Renderer(model, self.image_size, self.image_size)
            flags = self._renderer.scene.flags
            flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.render_config.shadows
            flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = self.render_config.reflections
            self._cam_id = model.camera(CAMERA).id
        self._renderer.update_scene(self.physics.data.ptr, camera=self._cam_id)
        return {CAMERA: np.ascontiguousarray(self._renderer.render().transpose(2, 0, 1))}

    def _success(self) -> bool:
        return self._reward >= 1.0

    def _obs(self) -> TensorDict:
        f32 = torch.float32
        state = self.get_state()
        out = {
            keys.PROPRIO: {
                keys.JOINT_POS[1]: torch.as_tensor(state["qpos"], dtype=f32),
                keys.JOINT_VEL[1]: torch.as_tensor(state["qvel"], dtype=f32),
            },
            keys.PRIVILEGED: {k: torch.as_tensor(v, dtype=f32) for k, v in state.items()},
            keys.TASK_ID: torch.tensor(self.task_id, dtype=torch.int64),
            keys.STEP: torch.tensor(self.steps, dtype=torch.int64),
            keys.SUCCESS: torch.tensor([self._success()]),
        }
        if self.cameras:
            out[keys.PIXELS] = {c: torch.from_numpy(img) for c, img in self.render().items()}
        return TensorDict(out, batch_size=[], device=self.device)

    # ------------------------------------------------------------------ EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        index = kwargs.pop(INIT_STATE_INDEX, None)
        state = kwargs.pop("state", None)
        if kwargs:
            raise TypeError(
                f"unexpected reset arguments {sorted(kwargs)}; supported: {INIT_STATE_INDEX}, state"
            )
        if index is None and tensordict is not None and INIT_STATE_INDEX in tensordict.keys():
            index = int(tensordict.get(INIT_STATE_INDEX).reshape(-1)[0])
        if index is None and self.eval_init_states and state is None:
            index, self._next_init = self._next_init, (self._next_init + 1) % N_INIT_STATES
        if index is not None and int(index) >= 0:
            self._init_state(int(index))
            self.init_state_index = int(index)
        else:
            self._dm.task.random.seed(int(self.rng.integers(2**32)))
            self._dm.reset()
            self.init_state_index = -1
        if state is not None:  # a recorded step, restored exactly (see get_state)
            self._set_state(state)
        self.steps = 0
        self._reward = float(self._dm.task.get_reward(self.physics))
        td = self._obs()
        for k in (keys.DONE, keys.TERMINATED, keys.TRUNCATED):
            td.set(k, torch.zeros(1, dtype=torch.bool, device=self.device))
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION)
        if action.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},), got {tuple(action.shape)}; "
                             "for several envs use ParallelEnv/SerialEnv")  # fmt: skip
        a = action.detach().cpu().double().numpy()
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a.tolist()}; check the policy output")
        a = np.clip(a, -1.0, 1.0)
        for _ in range(self.action_repeat):
            ts = self._dm.step(a)
        self._reward = float(ts.reward or 0.0)
        self.steps += 1
        td = self._obs()
        success = self._success()
        terminated = success and self.terminate_on_success
        truncated = self.steps >= self.max_steps and not terminated
        dev = self.device
        td.set(keys.REWARD, torch.tensor([self._reward], dtype=torch.float32, device=dev))
        td.set(keys.TERMINATED, torch.tensor([terminated], device=dev))
        td.set(keys.TRUNCATED, torch.tensor([truncated], device=dev))
        td.set(keys.DONE, torch.tensor([terminated or truncated], device=dev))
        return td

    def _set_seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close(raise_if_closed=raise_if_closed)


class RandomDataPolicy(TensorDictModuleBase):
    """The data policy: uniform actions in ``[-1, 1]^A``, seeded (LeWM's Reacher data is a random
    policy's). Batched: one action per batch row of the input (read off ``"step"``).

    Examples:
        >>> pol = RandomDataPolicy(2, seed=0)
        >>> a = pol(TensorDict({"step": torch.zeros(4, dtype=torch.int64)}, [4]))["action"]
        >>> a.shape, bool(a.abs().max() <= 1)
        (torch.Size([4, 2]), True)
    """

    in_keys = [keys.STEP]
    out_keys = [keys.ACTION]

    def __init__(self, action_dim: int, *, seed: int | None = None):
        super().__init__()
        self.action_dim = int(action_dim)
        self.gen = torch.Generator()
        self.gen.manual_seed(int(seed) if seed is not None else int(torch.seed()))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.get(keys.STEP).shape
        a = torch.rand(*batch, self.action_dim, generator=self.gen) * 2 - 1
        tensordict.set(keys.ACTION, a.to(tensordict.device or "cpu"))
        return tensordict


def _base(env) -> DMCEnv:
    seen = env
    while not isinstance(seen, DMCEnv):
        nxt = getattr(seen, "base_env", None)
        if nxt is None or nxt is seen:
            raise TypeError(f"expected a DMCEnv (or a TransformedEnv around one), got {type(env).__name__}")
        seen = nxt
    return seen


class DMCBenchmark(Benchmark):
    """DeepMind Control reacher tasks (module docstring) behind the benchmark interface.

    Examples:
        >>> bench = DMCBenchmark()
        >>> bench.list_tasks(), bench.spec.action_dim, bench.spec.frame_skip, bench.spec.control_hz
        (['reacher-easy', 'reacher-hard'], 2, 5, 25.0)
    """

    def __init__(self):
        # reacher's facts, fixed here rather than read off a loaded physics so that listing the
        # benchmark builds no simulator (tests/envs/test_dmc.py checks them against the env's)
        self.spec = BenchmarkSpec(
            name="dmc",
            cameras=(CAMERA,),
            action_dim=2,
            proprio_keys=(keys.JOINT_POS, keys.JOINT_VEL),
            control_hz=25.0,
            frame_skip=FRAME_SKIP,
            n_init_states=N_INIT_STATES,
            gripper_index=None,
            keep_failed_demos=True,
            terminate_on_success=False,
            privileged=True,
        )

    def list_tasks(self) -> list[str]:
        return list(TASKS)

    def episode_length(self, task: str) -> int:
        self.task_id(task)
        return EPISODE_LENGTH

    def make_env(self, task: str, *, image_size: int = 64, seed: int | None = None, **kwargs) -> DMCEnv:
        return DMCEnv(task, task_id=self.task_id(task), image_size=image_size, seed=seed, **kwargs)

    def make_expert(self, env, *, seed: int | None = None) -> RandomDataPolicy:
        return RandomDataPolicy(_base(env).action_dim, seed=seed)

    def reseed_expert(self, expert, seed: int) -> None:
        """Re-seed the data policy's torch generator (before one evaluation rollout)."""
        getattr(expert, "module", expert).gen.manual_seed(int(seed))
