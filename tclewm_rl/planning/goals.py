"""The goal protocol: start/goal pairs from deterministic expert replays, a scene-level success
test, and the runs of a policy (MPC or a baseline) on the pairs.

Pairs (fixed before any result; see ``docs/planning.md``):

- for each task and each fixed evaluation init state i (never a training demonstration), the
  task's scripted expert is replayed from init state i with its own seed
  ``derive_seed(seed, GOAL_STREAM, task_index, i)``; the replay is deterministic (same physics, same
  expert draws), so replaying its recorded actions from the same init state reproduces it;
- the start is the state at step t0, drawn uniformly from ``[0, L - k]`` along the replay of length
  L with a generator of the same seed, and the goal is the observation k control steps later
  (replays shorter than k give no pair, and are counted);
- success, checked after every step on the privileged scene: the end effector within 3 cm of its
  goal position, every movable object within 3 cm of its goal position, every fixture joint within
  10 % of its range of its goal value, and the gripper commanded open or closed as at the goal;
- pairs that already succeed at the start are counted and left out of every success rate;
- pairs whose start differs from the goal only in the gripper command (one gripper step solves them,
  whatever the planner) are counted and reported apart, left out of the main success rates.

Baselines on the same pairs: ``noop`` (no motion, the gripper held as at the start), ``random``
(uniform actions in the box, seeded per pair) and ``replay`` (the expert's own k actions from the
start, open loop, then no motion: it checks the success test and the state restoration, and must
succeed on >= 95 % of the pairs). The budget is 2k steps.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import step_mdp

from tclewm_rl import keys

__all__ = [
    "BASELINES",
    "GOAL_STREAM",
    "GoalPair",
    "SceneTolerance",
    "build_goal_pairs",
    "goal_distance",
    "gripper_only",
    "make_baseline",
    "run_pair",
    "scene_matches",
    "scene_of",
]

GOAL_STREAM = 2  # derive_seed stream of the goal replays (evaluation uses 0 and 1)
BASELINES = ("noop", "random", "replay")


@dataclasses.dataclass(frozen=True)
class SceneTolerance:
    """The success test's tolerances (issue #23, item 4)."""

    ee: float = 0.03  # metres
    objects: float = 0.03  # metres
    joint_fraction: float = 0.10  # of the joint's range


@dataclasses.dataclass
class GoalPair:
    """One start/goal pair: the expert replay's actions up to the goal, and the goal itself."""

    suite: str
    task: str
    init_state: int
    t0: int
    k: int
    actions: torch.Tensor  # [t0 + k, A] the expert's actions from the init state
    goal_pixels: dict[str, torch.Tensor]  # view -> uint8 [3, H, W], the observation at t0 + k
    goal_scene: dict[str, Any]  # scene_of() at t0 + k
    replay_length: int  # L, the expert replay's length

    def record(self) -> dict[str, Any]:
        return {"task": self.task, "init_state": self.init_state, "t0": self.t0, "k": self.k,
                "replay_length": self.replay_length}  # fmt: skip


def scene_of(env) -> dict[str, Any]:
    """The privileged scene the success test compares: EE position, movable objects' positions,
    fixture joints as fractions of their range, and whether the gripper is commanded closed — as the
    benchmark that built ``env`` reads it (:meth:`~tclewm_rl.envs.benchmark.Benchmark.scene`: this
    layer never reaches into a simulator)."""
    from tclewm_rl.envs import env_benchmark

    bench, _ = env_benchmark(env)
    return bench.scene(env)


def scene_matches(scene: dict, goal: dict, tol: SceneTolerance = SceneTolerance()) -> bool:
    """The goal protocol's success test (see the module docstring).

    Examples:
        >>> g = {"ee_pos": np.zeros(3), "objects": {"a": np.zeros(3)}, "joints": {"j": 0.5},
        ...      "gripper_closed": False}
        >>> scene_matches(g, g)
        True
        >>> scene_matches({**g, "objects": {"a": np.array([0.0, 0.04, 0.0])}}, g)
        False
        >>> scene_matches({**g, "joints": {"j": 0.58}}, g), scene_matches({**g, "gripper_closed": True}, g)
        (True, False)
    """
    if np.linalg.norm(scene["ee_pos"] - goal["ee_pos"]) > tol.ee:
        return False
    if any(np.linalg.norm(scene["objects"][n] - p) > tol.objects for n, p in goal["objects"].items()):
        return False
    if any(abs(scene["joints"][j] - f) > tol.joint_fraction for j, f in goal["joints"].items()):
        return False
    return scene["gripper_closed"] == goal["gripper_closed"]


def gripper_only(scene: dict, goal: dict, tol: SceneTolerance = SceneTolerance()) -> bool:
    """Whether ``scene`` differs from ``goal`` only in the gripper command: such a pair is solved by one
    gripper step whatever the planner (issue #37), so it is counted and reported apart.

    Examples:
        >>> g = {"ee_pos": np.zeros(3), "objects": {}, "joints": {}, "gripper_closed": False}
        >>> gripper_only({**g, "gripper_closed": True}, g), gripper_only(g, g)
        (True, False)
        >>> gripper_only({**g, "gripper_closed": True, "ee_pos": np.array([0.1, 0, 0])}, g)
        False
    """
    if scene["gripper_closed"] == goal["gripper_closed"]:
        return False
    return scene_matches({**scene, "gripper_closed": goal["gripper_closed"]}, goal, tol)


def goal_distance(scene: dict, goal: dict) -> dict[str, float]:
    """How far ``scene`` is from ``goal``: EE distance and the largest object distance (metres),
    the largest joint difference (fraction of range)."""
    objects = [float(np.linalg.norm(scene["objects"][n] - p)) for n, p in goal["objects"].items()]
    joints = [abs(scene["joints"][j] - f) for j, f in goal["joints"].items()]
    return {
        "start_ee_dist": float(np.linalg.norm(scene["ee_pos"] - goal["ee_pos"])),
        "start_object_dist": max(objects, default=0.0),
        "start_joint_dist": max(joints, default=0.0),
    }


def make_goal_env(suite: str, task: str, *, image_size: int = 64, cameras=None, max_steps: int = 10_000):
    """The env the protocol runs in: the task's own success neither terminates nor truncates early
    (``cameras``: the benchmark's by default)."""
    from tclewm_rl.envs import make_env, suite_spec

    cameras = suite_spec(suite).cameras if cameras is None else cameras
    return make_env(suite, task, image_size=image_size, cameras=tuple(cameras), terminate_on_success=False,
                    max_steps=max_steps, seed=0)  # fmt: skip


def build_goal_pairs(
    suite: str,
    task: str,
    *,
    k: int,
    init_states: Sequence[int],
    seed: int = 0,
    image_size: int = 64,
    cameras=None,
    env=None,
) -> tuple[list[GoalPair], dict[str, int]]:
    """Start/goal pairs of ``suite/task`` at offset ``k`` from the given evaluation init states.

    Returns ``(pairs, counts)`` with ``counts = {"replays", "too_short"}``.
    """
    from tclewm_rl.collectors.evaluate import derive_seed
    from tclewm_rl.envs import episode_length, list_tasks, make_expert, suite_spec

    if k < 1:
        raise ValueError(f"{k=} must be >= 1 control steps")
    cameras = tuple(suite_spec(suite).cameras if cameras is None else cameras)
    tid = list_tasks(suite).index(task)
    own = env is None
    env = make_goal_env(suite, task, image_size=image_size, cameras=cameras) if own else env
    max_steps = episode_length(suite, task)
    pairs, too_short = [], 0
    try:
        for i in init_states:
            s = derive_seed(seed, GOAL_STREAM, tid, int(i))
            expert = make_expert(env, seed=s)
            td = env.reset(init_state_index=int(i))
            actions, frames, scenes = [], [_pixels(td, cameras)], [scene_of(env)]
            for _ in range(max_steps):
                td = expert(td)
                actions.append(td.get(keys.ACTION).clone())
                td = env.step(td)
                nxt = td.get("next")
                frames.append(_pixels(nxt, cameras))
                scenes.append(scene_of(env))
                td = step_mdp(td)
                if bool(nxt.get(keys.SUCCESS).any()):
                    break
            L = len(actions)
            if L < k:
                too_short += 1
                continue
            t0 = int(np.random.default_rng(s).integers(0, L - k + 1))
            pairs.append(GoalPair(suite, task, int(i), t0, k, torch.stack(actions[: t0 + k]), frames[t0 + k],
                                  scenes[t0 + k], L))  # fmt: skip
    finally:
        if own:
            env.close()
    return pairs, {"replays": len(init_states), "too_short": too_short}


def _pixels(td: TensorDictBase, cameras) -> dict[str, torch.Tensor]:
    return {c: td.get((keys.PIXELS, c)).clone() for c in cameras}


class _Baseline:
    """A baseline policy on one pair: writes ``"action"`` from the step index. The action size is the
    pair's own (its recorded actions'); the benchmark's gripper, if any, is held as at the start."""

    def __init__(self, kind: str, pair: GoalPair, seed: int) -> None:
        if kind not in BASELINES:
            raise ValueError(f"unknown baseline {kind!r}; choose one of {list(BASELINES)}")
        self.kind, self.pair, self.t = kind, pair, 0
        self.gen = torch.Generator().manual_seed(seed)
        from tclewm_rl.envs import suite_spec

        spec = suite_spec(pair.suite)
        self.action_dim = int(pair.actions.shape[-1])
        self.hold = torch.zeros(self.action_dim)  # no motion ...
        g = spec.gripper_index
        if g is not None:  # ... and the gripper as commanded at the start (open before any action)
            self.hold[g] = float(pair.actions[pair.t0 - 1, g]) if pair.t0 > 0 else -1.0

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        if self.kind == "random":
            a = torch.rand(self.action_dim, generator=self.gen) * 2 - 1
        elif self.kind == "replay" and self.t < self.pair.k:
            a = self.pair.actions[self.pair.t0 + self.t]
        else:
            a = self.hold
        self.t += 1
        td.set(keys.ACTION, a.clone())
        return td


def make_baseline(kind: str, pair: GoalPair, *, seed: int = 0) -> Callable[[TensorDictBase], TensorDictBase]:
    """The ``noop``, ``random`` or ``replay`` policy of one pair (a callable writing ``"action"``); the
    gripper, where the pair's benchmark has one (``BenchmarkSpec.gripper_index``), held as at the start."""
    return _Baseline(kind, pair, seed)


def run_pair(
    env,
    pair: GoalPair,
    policy: Callable[[TensorDictBase], TensorDictBase],
    *,
    budget: int | None = None,
    tol: SceneTolerance = SceneTolerance(),
    goal_latent: torch.Tensor | None = None,
    keep_frames: bool = False,
) -> dict[str, Any]:
    """Restore the pair's start (replay the expert's first t0 actions from its init state), then
    run ``policy`` for ``budget`` steps (default 2k), checking the scene against the goal after
    every step. ``goal_latent`` is written under ``"goal_latent"`` for an MPC actor.

    Returns ``{"solved_at_start", "start_ee_dist", "start_object_dist", "start_joint_dist",
    "success", "steps", "frames"?}`` (the start's distances to the goal: how far the pair is).
    """
    from tclewm_rl.planning.latent_env import GOAL_LATENT

    budget = 2 * pair.k if budget is None else int(budget)
    td = env.reset(init_state_index=pair.init_state)
    for a in pair.actions[: pair.t0]:
        td.set(keys.ACTION, a.clone())
        td = step_mdp(env.step(td))
    start = scene_of(env)
    out: dict[str, Any] = {
        "solved_at_start": scene_matches(start, pair.goal_scene, tol),
        "gripper_only": gripper_only(start, pair.goal_scene, tol),
        **goal_distance(start, pair.goal_scene),
    }
    cameras = list(pair.goal_pixels)
    frames = {c: [td.get((keys.PIXELS, c)).clone()] for c in cameras} if keep_frames else None
    success, steps = False, budget
    for t in range(budget):
        td.set(keys.IS_INIT, torch.tensor([t == 0]))
        if goal_latent is not None:
            td.set(GOAL_LATENT, goal_latent)
        td = policy(td)
        td = env.step(td)
        if frames is not None:
            for c in cameras:
                frames[c].append(td.get(("next", keys.PIXELS, c)).clone())
        td = step_mdp(td, keep_other=True)
        if scene_matches(scene_of(env), pair.goal_scene, tol):
            success, steps = True, t + 1
            break
    out.update(success=success, steps=steps)
    if frames is not None:
        out["frames"] = {c: torch.stack(v) for c, v in frames.items()}
    return out
