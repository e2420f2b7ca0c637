"""A benchmark the tests define themselves: a point mass pushed to a target in a 2-D box.

It shares nothing with our suites on purpose: 2-D force actions (no gripper), one camera named
``top``, one proprio key (``("proprio", "position")``, 2 values), 10 Hz control, frame skip 2, four
fixed evaluation init states per task drawn from seeds, and failed demonstrations kept. The physics
is real (damped double integrator, walls), the frames are rendered from the state (a red disc for
the mass, a green one for the target), and the expert is a PD controller on the privileged target.

Reached from every example as ``--suite tests.envs.pointmass_bench:PointMassBenchmark``.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from tclewm_rl.envs.benchmark import Benchmark, BenchmarkSpec

CAMERA = "top"
POSITION = ("proprio", "position")
TARGET = ("privileged", "target")
VELOCITY = ("privileged", "velocity")
DT, FORCE, DAMPING, REACH = 0.1, 1.0, 0.5, 0.12
TASKS = {"reach_near": 0.6, "reach_far": 1.2}  # task -> start-to-target distance


def _flag() -> Categorical:
    return Categorical(2, shape=(1,), dtype=torch.bool)


class PointMassEnv(EnvBase):
    """One task: the mass starts ``distance`` away from the target, both inside [-0.9, 0.9]²."""

    def __init__(self, task: str, task_id: int, *, image_size=64, seed=None, cameras=(CAMERA,), max_steps=40,
                 terminate_on_success=True, eval_init_states=False, n_init_states=4):  # fmt: skip
        super().__init__(device="cpu", batch_size=torch.Size([]))
        self.task, self.task_id, self.distance = task, task_id, TASKS[task]
        self.image_size, self.cameras = int(image_size), tuple(cameras)
        self.max_steps, self.terminate_on_success = int(max_steps), terminate_on_success
        self.eval_init_states, self.n_init_states, self._next = eval_init_states, n_init_states, 0
        self.rng = np.random.default_rng(seed)
        self.pos, self.vel, self.target, self.t = np.zeros(2), np.zeros(2), np.zeros(2), 0
        f32, side = torch.float32, self.image_size
        obs = {
            "proprio": Composite(position=Unbounded(shape=(2,), dtype=f32)),
            "privileged": Composite(
                target=Unbounded(shape=(2,), dtype=f32), velocity=Unbounded(shape=(2,), dtype=f32)
            ),  # fmt: skip
            "task_id": Unbounded(shape=(), dtype=torch.int64),
            "step": Unbounded(shape=(), dtype=torch.int64),
            "success": _flag(),
        }
        if self.cameras:
            obs["pixels"] = Composite(top=Bounded(0, 255, shape=(3, side, side), dtype=torch.uint8))
        self.observation_spec = Composite(obs)
        self.action_spec = Bounded(-1.0, 1.0, shape=(2,), dtype=f32)
        self.reward_spec = Unbounded(shape=(1,), dtype=f32)
        self.done_spec = Composite(done=_flag(), terminated=_flag(), truncated=_flag())

    def _layout(self, rng) -> None:
        while True:  # a start `distance` away from the target, both inside the box
            self.target = rng.uniform(-0.9, 0.9, 2)
            angle = rng.uniform(0, 2 * np.pi)
            self.pos = self.target + self.distance * np.array([np.cos(angle), np.sin(angle)])
            if np.all(np.abs(self.pos) <= 0.9):
                break
        self.vel, self.t = np.zeros(2), 0

    def render(self) -> torch.Tensor:
        """The top view: grey floor, green target disc, red mass disc."""
        n = self.image_size
        grid = (np.arange(n) + 0.5) / n * 2 - 1  # pixel centres in [-1, 1]
        xx, yy = np.meshgrid(grid, grid[::-1])
        img = np.full((n, n, 3), 90, dtype=np.uint8)
        for centre, colour in ((self.target, (40, 200, 60)), (self.pos, (220, 40, 40))):
            img[(xx - centre[0]) ** 2 + (yy - centre[1]) ** 2 < 0.12**2] = colour
        return torch.from_numpy(img).permute(2, 0, 1).contiguous()

    def _obs(self) -> TensorDict:
        f32 = torch.float32
        out = {
            "proprio": {"position": torch.tensor(self.pos, dtype=f32)},
            "privileged": {
                "target": torch.tensor(self.target, dtype=f32),
                "velocity": torch.tensor(self.vel, dtype=f32),
            },  # fmt: skip
            "task_id": torch.tensor(self.task_id),
            "step": torch.tensor(self.t),
            "success": torch.tensor([bool(np.linalg.norm(self.pos - self.target) < REACH)]),
        }
        if self.cameras:
            out["pixels"] = {CAMERA: self.render()}
        return TensorDict(out, batch_size=[])

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        index = kwargs.pop("init_state_index", None)
        if index is None and tensordict is not None and "init_state_index" in tensordict.keys():
            index = int(tensordict.get("init_state_index").reshape(-1)[0])
        if index is None and self.eval_init_states:
            index, self._next = self._next, (self._next + 1) % self.n_init_states
        if index is not None and int(index) >= 0:
            if int(index) >= self.n_init_states:
                raise IndexError(f"init_state_index={index}: {self.task} has {self.n_init_states}")
            self._layout(np.random.default_rng(10_000 + int(index)))  # the fixed evaluation starts
        else:
            self._layout(self.rng)
        td = self._obs()
        for k in ("done", "terminated", "truncated"):
            td.set(k, torch.zeros(1, dtype=torch.bool))
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        a = tensordict.get("action").detach().double().numpy().clip(-1, 1)
        self.vel = self.vel + DT * (FORCE * a - DAMPING * self.vel)
        self.pos = self.pos + DT * self.vel
        wall = np.abs(self.pos) > 1.0  # inelastic walls
        self.pos, self.vel[wall] = self.pos.clip(-1, 1), 0.0
        self.t += 1
        td = self._obs()
        success = bool(td.get("success"))
        terminated = success and self.terminate_on_success
        truncated = self.t >= self.max_steps and not terminated
        td.set("reward", torch.tensor([float(success)]))
        td.set("terminated", torch.tensor([terminated]))
        td.set("truncated", torch.tensor([truncated]))
        td.set("done", torch.tensor([terminated or truncated]))
        return td

    def _set_seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)


class PDExpert(torch.nn.Module):
    """Pushes towards the target, braking on the velocity; its gain is drawn (seeded) every step."""

    def __init__(self, seed=None):
        super().__init__()
        self.rng = np.random.default_rng(seed)

    def forward(self, position, target, velocity):
        gain = float(self.rng.uniform(2.5, 3.5))
        return (gain * (target - position) - 1.5 * velocity).clamp(-1, 1)


class PointMassBenchmark(Benchmark):
    """The point-mass benchmark (two tasks)."""

    spec = BenchmarkSpec(
        name="pointmass", cameras=(CAMERA,), action_dim=2, proprio_keys=(POSITION,), control_hz=10.0,
        frame_skip=2, n_init_states=4, gripper_index=None, keep_failed_demos=True,
    )  # fmt: skip

    def list_tasks(self) -> list[str]:
        return list(TASKS)

    def episode_length(self, task: str) -> int:
        return 40

    def make_env(self, task: str, *, image_size: int = 64, seed: int | None = None, **kwargs):
        kwargs.setdefault("max_steps", self.episode_length(task))
        return PointMassEnv(task, self.task_id(task), image_size=image_size, seed=seed,
                            n_init_states=self.spec.n_init_states, **kwargs)  # fmt: skip

    def make_expert(self, env, *, seed: int | None = None):
        return TensorDictModule(PDExpert(seed), in_keys=[POSITION, TARGET, VELOCITY], out_keys=["action"])
