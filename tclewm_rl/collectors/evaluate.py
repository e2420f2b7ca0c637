"""Closed-loop evaluation of a policy on a suite through TorchRL collectors.

For every task, one collector (``Collector`` for one env in this process, ``MultiSyncCollector``
for ``workers`` env processes, TorchRL's ``RayCollector`` for ``backend="ray"``) runs the policy
from the task's fixed evaluation init states: ``rollouts_per_task`` init states × ``eval_seeds``
repetitions, ``terminate_on_success`` as in LIBERO. Every rollout draws its policy noise from its own
stream, derived from (seed, task, eval seed, init state) (:class:`RolloutSeeder`), so results are
reproducible and do not depend on the number of workers.
Each env is a ``TransformedEnv`` with TorchRL's ``InitTracker`` (the chunk executor re-plans on
resets) and :class:`EvalInitStates` (which fixed init state each episode starts from).

Outputs (``out/``): ``results.json`` (config, per-rollout records, per-task and overall success
as mean ± std over the eval seeds, stage-wise grasp / placement-given-grasp rates over the tasks
that have a lift stage, throughput),
``results.md`` (the same as a table) and a few ``videos/*.mp4`` (both cameras side by side, the
success flag drawn on every frame).

Policies: a BC checkpoint (:func:`tclewm_rl.checkpoints.load_bc_policy`, wrapped in
:class:`~tclewm_rl.modules.policy.ActionChunkExecutor`) or ``"expert"``, the task's scripted
expert (so that success counting can be checked against a policy whose behaviour is known).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import shutil
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Unbounded
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.envs.transforms import Transform

from tclewm_rl import keys
from tclewm_rl.collectors.video import episode_frames, write_video
from tclewm_rl.config import config_field as _f
from tclewm_rl.errors import UnreadableFileError
from tclewm_rl.safe_io import read_json

log = logging.getLogger(__name__)

__all__ = [
    "EVAL_SLOT",
    "EvalConfig",
    "EvalInitStates",
    "RolloutSeeder",
    "check_policy_fits",
    "derive_seed",
    "evaluate",
    "make_bc_actor",
    "make_eval_env",
    "make_eval_expert",
    "results_markdown",
    "summarize_rollouts",
    "write_video",
]

EVAL_SLOT = "eval_slot"  # int64 []: position of the episode in the evaluation schedule
INIT_STATE_INDEX = "init_state_index"  # the reset entry TableTopEnv reads (tclewm_rl.envs.torchrl_env)
RESULTS_JSON = "results.json"
RESULTS_MD = "results.md"


@dataclass
class EvalConfig:
    """Closed-loop evaluation configuration (every field is a ``--flag`` of ``examples/evaluate.py``).

    Examples:
        >>> cfg = EvalConfig(policy="expert", suite="smoke", rollouts_per_task=2, eval_seeds=3)
        >>> cfg.num_episodes_per_task
        6
    """

    policy: str = _f("", "BC checkpoint (file or run dir), or 'expert' for the scripted experts")
    suite: str = _f("", "suite to evaluate on: the policy's training suite (default: the one it records)")
    tasks: list[str] | None = _f(None, "task names (default: every task the policy was trained on)")
    rollouts_per_task: int = _f(50, "fixed evaluation init states per task (at most 50)")
    eval_seeds: int = _f(3, "repetitions with their own policy-noise streams; mean ± std over them")
    workers: int = _f(1, "env workers per task")
    backend: Literal["auto", "direct", "process", "ray"] = _f(
        "auto", "direct (Collector, 1 env), process (MultiSyncCollector), ray (RayCollector); auto picks"
    )
    execution_horizon: int = _f(0, "actions executed per predicted chunk (0: the whole chunk, H)")
    videos: int = _f(2, "rollout videos per task (of the first eval seed)")
    video_scale: int = _f(3, "upscaling of the video frames")
    image_size: int = _f(0, "camera size (0: the policy's training size; 64 for the expert)")
    max_steps: int = _f(0, "episode horizon (0: the task's own)")
    seed: int = _f(0, "base seed: each rollout's policy noise and each env worker derive their own from it")
    encoder_checkpoint: str = _f("", "world-model checkpoint to use instead of the path stored in the policy")
    device: str = _f("cpu", "device of the policy")
    reuse: str = _f(
        "",
        "an earlier evaluation (its results.json or folder) of the same policy and settings with fewer "
        "eval seeds: its rollouts are taken as they are and only the missing eval seeds run",
    )
    out: str = _f("runs/eval", "output directory: results.json, results.md, videos/")
    overwrite: bool = _f(False, "replace existing results in --out")
    progress: bool = _f(True, "show a progress bar")
    threads: int = _f(
        1,
        "torch intra-op threads of the policy (0: torch's default); 1 by default: a batch-1 policy gains "
        "little from more, and more oversubscribe the cores the envs and the renderer need",
    )

    def __post_init__(self):
        if not self.policy:
            raise ValueError("policy is required: a BC checkpoint (examples/train_bc.py) or 'expert'")
        if not self.suite:
            raise ValueError("suite is required (e.g. --suite spatial)")
        if self.tasks is not None:
            self.tasks = list(self.tasks)
            if not self.tasks:
                raise ValueError("tasks=[] selects nothing; omit --tasks to evaluate every task")
        for name in ("rollouts_per_task", "eval_seeds", "workers", "video_scale"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        for name in ("execution_horizon", "videos", "image_size", "max_steps", "threads"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 0")
        if self.backend not in ("auto", "direct", "process", "ray"):
            raise ValueError(f"backend={self.backend!r} must be one of auto, direct, process, ray")
        if self.backend == "direct" and self.workers != 1:
            raise ValueError(
                f"backend='direct' runs one env; got workers={self.workers} (use --backend process)"
            )

    @property
    def resolved_backend(self) -> str:
        if self.backend == "auto":
            return "direct" if self.workers == 1 else "process"
        return self.backend

    @property
    def num_episodes_per_task(self) -> int:
        return self.rollouts_per_task * self.eval_seeds

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# ----------------------------------------------------------------------------------------------
# Envs and actors (module-level so that process / Ray workers can build them)
# ----------------------------------------------------------------------------------------------
class EvalInitStates(Transform):
    """Starts every episode of the env from the next entry of a fixed schedule of evaluation init
    states, and writes the episode's schedule position ``EVAL_SLOT`` on every step.

    ``slots[i]`` is the i-th episode's slot id; it starts from init state ``slot % num_states``
    (``num_states`` = rollouts per task), so slot ``s·R + j`` is init state j of eval seed s.
    After the schedule ends it starts over (the caller ignores repeated slots).

    Examples:
        >>> from tclewm_rl.envs import make_env
        >>> env = TransformedEnv(make_env("smoke", "pick_place_bowl", cameras=()), EvalInitStates([3, 5], 4))
        >>> int(env.reset()[EVAL_SLOT]), int(env.base_env.init_state_index)
        (3, 3)
        >>> int(env.reset()[EVAL_SLOT]), int(env.base_env.init_state_index)
        (5, 1)
    """

    def __init__(self, slots: Sequence[int], num_states: int):
        super().__init__(in_keys=[], out_keys=[EVAL_SLOT])
        if not slots:
            raise ValueError("slots must be a non-empty list of schedule positions")
        if num_states < 1:
            raise ValueError(f"{num_states=} must be >= 1")
        self.slots = [int(s) for s in slots]
        self.num_states = int(num_states)
        self._next = 0
        self._current = self.slots[0]

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        from tensordict import TensorDict

        self._current = self.slots[self._next % len(self.slots)]
        self._next += 1
        if tensordict is None:
            tensordict = TensorDict({}, batch_size=self.parent.batch_size if self.parent is not None else [])
        tensordict.set(INIT_STATE_INDEX, torch.tensor(self._current % self.num_states, dtype=torch.int64))
        return tensordict

    def _slot(self, td: TensorDictBase) -> TensorDictBase:
        td.set(EVAL_SLOT, torch.full(td.batch_size, self._current, dtype=torch.int64, device=td.device))
        return td

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._slot(tensordict_reset)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._slot(next_tensordict)

    def transform_observation_spec(self, observation_spec):
        observation_spec[EVAL_SLOT] = Unbounded(
            shape=observation_spec.shape, dtype=torch.int64, device=observation_spec.device
        )
        return observation_spec


def make_eval_env(
    suite: str,
    task: str,
    *,
    slots: Sequence[int],
    num_states: int,
    image_size: int = 64,
    cameras: Sequence[str] | None = None,
    max_steps: int | None = None,
    seed: int = 0,
) -> TransformedEnv:
    """The env of ``suite/task`` for evaluation: success terminates the episode (where the benchmark's
    episodes do), ``InitTracker`` marks resets, :class:`EvalInitStates` picks the fixed init states of
    ``slots``; ``cameras`` default to the benchmark's."""
    from tclewm_rl.envs import make_env, suite_spec

    spec = suite_spec(suite)
    kw = {"max_steps": max_steps} if max_steps else {}
    cameras = spec.cameras if cameras is None else cameras
    env = make_env(suite, task, image_size=image_size, seed=seed, cameras=tuple(cameras),
                   terminate_on_success=spec.terminate_on_success, **kw)  # fmt: skip
    return TransformedEnv(env, Compose(InitTracker(), EvalInitStates(slots, num_states)))


# Stream ids of derive_seed: the env workers' layout samplers and the rollouts' policy noise never share
# a seed, whatever the other parts.
ENV_STREAM, NOISE_STREAM = 0, 1


def derive_seed(base: int, stream: int, *parts: int) -> int:
    """A 31-bit seed from ``(base, stream, *parts)`` through ``numpy.random.SeedSequence``:
    deterministic across processes and machines, and distinct (up to hash collisions) for
    distinct inputs, so nearby bases or indices never give overlapping streams.

    Evaluation uses ``derive_seed(seed, ENV_STREAM, task_index, worker)`` for the env of each worker
    and ``derive_seed(seed, NOISE_STREAM, task_index, eval_seed, init_state)`` for each rollout's
    policy noise (:class:`RolloutSeeder`).

    Examples:
        >>> derive_seed(0, NOISE_STREAM, 3, 0, 1) == derive_seed(0, NOISE_STREAM, 3, 0, 1)
        True
        >>> len({derive_seed(0, NOISE_STREAM, 3, s, 1) for s in range(3)})
        3
    """
    if any(int(p) < 0 for p in (base, stream, *parts)):
        raise ValueError(f"seed parts must be >= 0, got base={base}, stream={stream}, parts={parts}")
    state = np.random.SeedSequence([int(base), int(stream), *map(int, parts)]).generate_state(1)
    return int(state[0] >> 1)


class RolloutSeeder(TensorDictModuleBase):
    """Gives every evaluation rollout its own policy-noise stream: on the first step of an episode
    (TorchRL ``InitTracker``'s ``is_init``) it calls ``reseed(seed)`` with
    ``derive_seed(base_seed, NOISE_STREAM, task_index, eval_seed, init_state)`` of the episode's
    :data:`EVAL_SLOT`, then runs ``actor``.

    A rollout's noise therefore depends only on (base seed, task, eval seed, init state): not on the
    worker that runs it, the number of workers or the order of the episodes, so a rerun with the same
    seeds repeats every rollout, and two eval seeds (or two workers) never repeat each other's noise.

    Args:
        actor: the per-step policy (reads the env's observation, writes ``keys.ACTION``).
        reseed: ``reseed(seed: int)`` resets the actor's noise generator(s).
        base_seed, task_index: the evaluation's seed and the task's index in its suite.
        rollouts_per_task: R (slot ``s·R + j`` is init state j of eval seed s).
    """

    def __init__(self, actor, reseed: Callable[[int], None], *, base_seed: int, task_index: int,
                 rollouts_per_task: int):  # fmt: skip
        super().__init__()
        self.actor = actor
        self.reseed = reseed
        self.base_seed, self.task_index, self.rollouts = (
            int(base_seed),
            int(task_index),
            int(rollouts_per_task),
        )
        self.in_keys = [*getattr(actor, "in_keys", []), EVAL_SLOT, keys.IS_INIT]
        self.out_keys = list(getattr(actor, "out_keys", [keys.ACTION]))
        self.seeds: list[int] = []  # the seeds used so far (diagnostics)

    def rollout_seed(self, slot: int) -> int:
        return derive_seed(self.base_seed, NOISE_STREAM, self.task_index, slot // self.rollouts,
                           slot % self.rollouts)  # fmt: skip

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        init = tensordict.get(keys.IS_INIT, None)
        if init is None or EVAL_SLOT not in tensordict.keys():
            raise KeyError(
                f"RolloutSeeder needs {keys.IS_INIT!r} and {EVAL_SLOT!r} in the input; build the env with "
                "make_eval_env (InitTracker + EvalInitStates)"
            )
        if bool(init.any()):
            if tensordict.batch_size.numel() != 1:
                raise ValueError(
                    "RolloutSeeder drives one env (one noise stream), got batch "
                    f"{tuple(tensordict.batch_size)}; give every env its own actor (one per collector worker)"
                )
            seed = self.rollout_seed(int(tensordict.get(EVAL_SLOT).reshape(-1)[0]))
            self.reseed(seed)
            self.seeds.append(seed)
        return self.actor(tensordict)


def _reseed_flow_policies(module: torch.nn.Module, device: str) -> Callable[[int], None]:
    """Give every :class:`~tclewm_rl.modules.policy.FlowMatchingPolicy` in ``module`` one own noise
    generator (instead of torch's global stream); returns ``reseed(seed)``."""
    from tclewm_rl.modules.policy import FlowMatchingPolicy

    gen = torch.Generator(device=device)
    flows = [m for m in module.modules() if isinstance(m, FlowMatchingPolicy)]
    if not flows:
        if getattr(module, "deterministic", False):  # the MLP head (modules/mlp_policy.py): no noise
            return lambda seed: None
        raise TypeError(f"{type(module).__name__} holds no FlowMatchingPolicy whose noise could be seeded")
    for m in flows:
        m.generator = gen
    return lambda seed: gen.manual_seed(seed)


def make_bc_actor(
    checkpoint: str,
    *,
    execution_horizon: int = 0,
    seed: int = 0,
    task_index: int = 0,
    rollouts_per_task: int = 1,
    encoder_checkpoint: str = "",
    device: str = "cpu",
):
    """A BC checkpoint as a per-step actor: :func:`~tclewm_rl.checkpoints.load_bc_policy` inside
    :class:`~tclewm_rl.modules.policy.ActionChunkExecutor` (executes ``execution_horizon`` actions
    of each chunk; 0 = all H), inside :class:`RolloutSeeder` (per-rollout noise from ``seed``)."""
    from tclewm_rl.checkpoints import load_bc_policy
    from tclewm_rl.modules.policy import ActionChunkExecutor

    policy, _ = load_bc_policy(checkpoint, device=device, encoder_checkpoint=encoder_checkpoint or None)
    reseed = _reseed_flow_policies(policy, device)
    actor = ActionChunkExecutor(
        policy, execution_horizon=execution_horizon or None, horizon=int(policy.horizon)
    )
    return RolloutSeeder(
        actor, reseed, base_seed=seed, task_index=task_index, rollouts_per_task=rollouts_per_task
    )


def make_eval_expert(
    suite: str, task: str, *, seed: int = 0, task_index: int = 0, rollouts_per_task: int = 1
):
    """The task's scripted expert inside :class:`RolloutSeeder`: each rollout draws its plan
    (demonstrator style, offsets, noise) from its own generator."""
    from tclewm_rl.collectors.demos import make_expert_policy
    from tclewm_rl.envs import benchmark

    expert = make_expert_policy(suite, task, seed)
    bench = benchmark(suite)

    def reseed(s: int) -> None:
        bench.reseed_expert(expert, s)

    return RolloutSeeder(
        expert, reseed, base_seed=seed, task_index=task_index, rollouts_per_task=rollouts_per_task
    )


# ----------------------------------------------------------------------------------------------
# Input checks
# ----------------------------------------------------------------------------------------------
def policy_suite(policy: str) -> str | None:
    """The suite a BC checkpoint (file or run dir) was trained on, as it records it (None: not recorded)."""
    from tclewm_rl.checkpoints import load_checkpoint, resolve_checkpoint

    path = resolve_checkpoint(policy, hint="train one with examples/train_bc.py or pass the right --policy")
    rec = load_checkpoint(path).get("policy")
    suite = ((rec or {}).get("env") or {}).get("suite") if isinstance(rec, dict) else None
    return str(suite) if suite else None


def check_policy_suite(meta: dict, suite: str) -> None:
    """Refuse a policy trained on another suite, naming the suite it was trained on."""
    trained = (meta.get("env") or {}).get("suite")
    if trained and trained != suite:
        raise ValueError(
            f"the policy was trained on suite {trained!r}, not {suite!r}; evaluate it with --suite "
            f"{trained} (or leave --suite out: the policy records it) or train a policy on {suite} "
            "demonstrations"
        )


def check_policy_fits(meta: dict, suite: str, tasks: Sequence[str], image_size: int) -> None:
    """Refuse a policy trained for another suite, task set, action space or image size.

    Args:
        meta: the ``meta`` of :func:`~tclewm_rl.checkpoints.load_bc_policy`.
        suite, tasks: what is to be evaluated.
        image_size: the env's camera size.

    Examples:
        >>> meta = {"kind": "wm", "env": {"suite": "goal", "tasks": ["a"], "num_tasks": 1, "action_dim": 7},
        ...         "encoder": {"encoder_config": {"image_size": 64}}}
        >>> check_policy_fits(meta, "spatial", ["a"], 64)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: the policy was trained on suite 'goal', not 'spatial'; evaluate it with --suite goal ...
    """
    env = meta["env"]
    check_policy_suite(meta, suite)
    known = env.get("tasks") or []
    unknown = [t for t in tasks if known and t not in known]
    if unknown:
        raise ValueError(
            f"the policy was not trained on tasks {unknown} (it knows {known}); pass --tasks among those"
        )
    from tclewm_rl.envs import suite_spec

    action_dim = suite_spec(suite).action_dim
    # a policy from before checkpoints recorded it emits our suites' 7-D actions
    if env.get("action_dim", keys.ACTION_DIM) != action_dim:
        raise ValueError(
            f"the policy emits {env.get('action_dim', keys.ACTION_DIM)}-D actions but the {suite} envs take "
            f"{action_dim}-D actions; evaluate it on the benchmark it was trained on"
        )
    if meta["kind"] != "oracle":
        want = meta["encoder"]["encoder_config"]["image_size"]
        if image_size != want:
            raise ValueError(
                f"the policy's encoder reads {want}x{want} px images but the env would render "
                f"{image_size} px; use --image-size {want}"
            )


def _check_env_fits(env, suite: str, task: str, num_tasks: int | None) -> None:
    from tclewm_rl.envs import suite_spec, task_id

    shape, want = tuple(env.action_spec.shape), suite_spec(suite).action_dim
    if shape[-1:] != (want,):
        raise ValueError(
            f"{suite}/{task} has action shape {shape}, not the ({want},) of its benchmark's spec; "
            "its make_env and BenchmarkSpec.action_dim disagree"
        )
    tid = task_id(suite, task)
    if num_tasks is not None and tid >= num_tasks:
        raise ValueError(
            f"{suite}/{task} has task_id {tid} but the policy's task embedding has {num_tasks} entries; "
            "is this policy from another suite?"
        )


# ----------------------------------------------------------------------------------------------
# Statistics, tables, videos
# ----------------------------------------------------------------------------------------------
def _mean_std(xs: Sequence[float]) -> tuple[float, float]:
    xs = list(xs)
    if not xs:
        return math.nan, math.nan
    return float(statistics.fmean(xs)), float(statistics.pstdev(xs)) if len(xs) > 1 else 0.0


def _stage_rates(rs: Sequence[dict]) -> dict[str, Any]:
    """Grasp rate and placement given grasp over the rollouts ``rs`` of tasks with a lift stage
    (``grasped`` not ``None``): ``None`` when there are none, ``nan`` placement when none grasped."""
    staged = [r for r in rs if r["grasped"] is not None]
    grasped = [r for r in staged if r["grasped"]]
    return {
        "grasp_rate": len(grasped) / len(staged) if staged else None,
        "place_given_grasp": (sum(bool(r["success"]) for r in grasped) / len(grasped))
        if grasped
        else (math.nan if staged else None),
        "grasp_rollouts": len(staged),  # what grasp_rate is over
        "grasped_rollouts": len(grasped),  # what place_given_grasp is over
    }


def summarize_rollouts(records: Sequence[dict], tasks: Sequence[str], eval_seeds: int) -> dict[str, Any]:
    """Per-task and overall statistics from per-rollout records
    (``{"task", "seed", "success", "grasped", "steps"}``).

    Success is the mean over each eval seed's rollouts, then mean ± std (population) over the
    seeds. The stage-wise rates (paper) are over the tasks that have a lift stage only: a record of
    a task without one (pressing, pushing, drawers) has ``grasped=None`` and is left out of them.
    ``grasp_rate`` is the fraction of those rollouts that lifted a grasp target (over
    ``grasp_rollouts`` rollouts; overall also ``grasp_tasks`` tasks), ``place_given_grasp`` the
    success rate among the ``grasped_rollouts`` that did (``nan`` when none grasped); both are
    ``None`` (n/a) for a task, or a whole selection, without a lift stage.

    Examples:
        >>> recs = [{"task": "a", "seed": s, "success": ok, "grasped": g, "steps": 10}
        ...         for s, ok, g in [(0, True, True), (0, False, True), (1, False, False), (1, False, False)]]
        >>> recs += [{"task": "press", "seed": s, "success": True, "grasped": None, "steps": 5}
        ...          for s in (0, 1)]  # a task without a lift stage
        >>> out = summarize_rollouts(recs, ["a", "press"], 2)
        >>> a = out["tasks"]["a"]
        >>> a["success_mean"], a["success_std"], a["place_given_grasp"]
        (0.25, 0.25, 0.5)
        >>> out["tasks"]["press"]["grasp_rate"] is None
        True
        >>> o = out["overall"]
        >>> o["grasp_rate"], o["grasp_tasks"], o["grasp_rollouts"], o["success_mean"]
        (0.5, 1, 4, 0.625)
    """
    per_task = {}
    for t in tasks:
        rs = [r for r in records if r["task"] == t]
        by_seed = [[r for r in rs if r["seed"] == s] for s in range(eval_seeds)]
        seed_rates = [statistics.fmean(r["success"] for r in b) for b in by_seed if b]
        m, s = _mean_std(seed_rates)
        per_task[t] = {
            "rollouts": len(rs),
            "successes": sum(bool(r["success"]) for r in rs),
            "success_mean": m,
            "success_std": s,
            "success_per_seed": seed_rates,
            **_stage_rates(rs),
            "mean_steps": statistics.fmean(r["steps"] for r in rs) if rs else math.nan,
        }
    # overall: per seed the mean over tasks, then mean ± std over seeds
    seed_means = []
    for s in range(eval_seeds):
        vals = [per_task[t]["success_per_seed"][s] for t in tasks if len(per_task[t]["success_per_seed"]) > s]
        if vals:
            seed_means.append(statistics.fmean(vals))
    m, s = _mean_std(seed_means)
    overall = {
        "rollouts": len(records),
        "successes": sum(bool(r["success"]) for r in records),
        "success_mean": m,
        "success_std": s,
        "success_per_seed": seed_means,
        **_stage_rates(records),
        "grasp_tasks": sum(per_task[t]["grasp_rollouts"] > 0 for t in tasks),
    }
    return {"tasks": per_task, "overall": overall}


def _fmt(x: float | None, pct: bool = True) -> str:
    if x is None:
        return "n/a"  # not applicable: no lift stage
    if isinstance(x, float) and math.isnan(x):
        return "–"
    return f"{100 * x:.1f}" if pct else f"{x:.1f}"


def results_markdown(summary: dict, title: str) -> str:
    """``summary`` of :func:`summarize_rollouts` as a markdown table (percentages)."""
    lines = [
        f"# {title}",
        "",
        "| task | success % (mean ± std over seeds) | grasp % | place given grasp % | rollouts "
        "| mean steps |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for t, r in summary["tasks"].items():
        lines.append(
            f"| {t} | {_fmt(r['success_mean'])} ± {_fmt(r['success_std'])} | {_fmt(r['grasp_rate'])} | "
            f"{_fmt(r['place_given_grasp'])} | {r['rollouts']} | {_fmt(r['mean_steps'], pct=False)} |"
        )
    o = summary["overall"]
    lines.append(
        f"| **all** | **{_fmt(o['success_mean'])} ± {_fmt(o['success_std'])}** | {_fmt(o['grasp_rate'])} | "
        f"{_fmt(o['place_given_grasp'])} | {o['rollouts']} | |"
    )
    lines += [
        "",
        f"Stage-wise rates are over the tasks with a lift stage only: {o['grasp_tasks']} of "
        f"{len(summary['tasks'])} tasks, {o['grasp_rollouts']} rollouts (placement given grasp over the "
        f"{o['grasped_rollouts']} that grasped); n/a = no lift stage.",
    ]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------
# The evaluation
# ----------------------------------------------------------------------------------------------
def _episode_record(ep: TensorDictBase, task: str, rollouts: int, lift_stage: bool = True) -> dict:
    slot = int(ep.get(EVAL_SLOT).reshape(-1)[0])
    n = ep.shape[0]
    success = ep.get((keys.NEXT, keys.SUCCESS)).reshape(n, -1).any(-1)
    grasped = ep.get((keys.NEXT, keys.GRASPED), None)
    grasped = bool(grasped.reshape(n, -1).any()) if grasped is not None else bool(success.any())
    if not lift_stage:
        grasped = None  # the task lifts nothing: no grasp stage to count (summarize_rollouts)
    return {
        "task": task,
        "seed": slot // rollouts,
        "init_state": slot % rollouts,
        "slot": slot,
        "success": bool(success.any()),
        "grasped": grasped,
        "steps": n,
    }


# what must agree between an evaluation and the earlier one whose rollouts it reuses
_REUSE_MUST_MATCH = (
    "suite", "rollouts_per_task", "execution_horizon", "image_size", "max_steps", "seed",
    "encoder_checkpoint",
)  # fmt: skip


def _reusable_rollouts(
    cfg: EvalConfig, meta: dict, tasks: Sequence[str]
) -> tuple[list[dict], list[str], Path]:
    """The rollouts (and videos) of ``cfg.reuse``, checked to be those this evaluation would run.

    A rollout is a pure function of (policy, task, seed, eval seed, init state) and the settings in
    ``_REUSE_MUST_MATCH`` (:class:`RolloutSeeder`), so the earlier evaluation's rollouts of eval seeds
    ``0..S'-1`` are exactly those of this one's first ``S'`` eval seeds. Its rollouts of tasks this
    evaluation leaves out are dropped; tasks it did not evaluate run in full.
    """
    src = Path(cfg.reuse)
    path = src / RESULTS_JSON if src.is_dir() else src
    if not path.is_file():
        raise FileNotFoundError(f"reuse={cfg.reuse!r}: no evaluation results at {path}")
    try:
        prior = read_json(path, shape={"config": dict, "policy": None, "rollouts": [dict]}, what="evaluation")
        old_cfg, old_policy, old_rollouts = prior["config"], prior["policy"], prior["rollouts"]
    except UnreadableFileError as err:
        raise ValueError(f"reuse={cfg.reuse!r}: {path} is not an evaluation's results.json ({err})") from err
    now = cfg.to_dict()
    differ = [k for k in _REUSE_MUST_MATCH if old_cfg.get(k) != now[k]]
    new_policy = {k: v for k, v in meta.items() if k != "train_config"}
    if json.dumps(old_policy, sort_keys=True, default=str) != json.dumps(
        new_policy, sort_keys=True, default=str
    ):
        differ.append("policy (its checkpoint's metadata)")
    if int(old_cfg.get("eval_seeds", 0)) > cfg.eval_seeds:
        differ.append(f"eval_seeds ({old_cfg.get('eval_seeds')} > {cfg.eval_seeds})")
    if differ:
        raise ValueError(
            f"reuse={cfg.reuse!r}: that evaluation differs from this one in {differ}, so its rollouts "
            "are not this evaluation's; reuse only an evaluation of the same policy and settings with "
            "fewer eval seeds"
        )
    R, S = cfg.rollouts_per_task, cfg.eval_seeds
    records = [r for r in old_rollouts if r["task"] in tasks and 0 <= r["slot"] < R * S]
    videos = [v for v in prior.get("videos", []) if (path.parent / v).is_file()]
    return records, videos, path.parent


def evaluate(cfg: EvalConfig) -> dict[str, Any]:
    """Run the evaluation; writes ``results.json``, ``results.md`` and videos to ``cfg.out`` and
    returns the results dict (``{"config", "policy", "tasks", "overall", "rollouts", "videos",
    "throughput"}``)."""
    from tqdm.auto import tqdm

    from tclewm_rl.collectors.demos import make_collector, split_rollout
    from tclewm_rl.envs import benchmark, list_tasks

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    if (out / RESULTS_JSON).exists() and not cfg.overwrite:
        raise FileExistsError(
            f"{out} already holds results ({RESULTS_JSON}); pass --overwrite or another --out"
        )
    bench = benchmark(cfg.suite)  # raises KeyError for an unknown suite
    n_states = bench.spec.n_init_states
    if cfg.rollouts_per_task > n_states:
        raise ValueError(
            f"rollouts_per_task={cfg.rollouts_per_task}: each task has {n_states} fixed evaluation init "
            f"states; use at most {n_states} (and --eval-seeds for repetitions)"
        )
    suite_tasks = list_tasks(cfg.suite)
    if not suite_tasks:
        raise ValueError(f"suite {cfg.suite!r} has no tasks (its module is not written yet)")

    expert = cfg.policy == "expert"
    meta: dict[str, Any] = {"kind": "expert"}
    if not expert:
        from tclewm_rl.checkpoints import load_bc_policy

        # Load once here: bad checkpoints, a missing encoder checkpoint or a mismatch fail before
        # any worker starts.
        _, meta = load_bc_policy(cfg.policy, encoder_checkpoint=cfg.encoder_checkpoint or None)
        check_policy_suite(meta, cfg.suite)  # before the task names: another suite's tasks all look unknown
    tasks = list(cfg.tasks) if cfg.tasks else list(meta.get("env", {}).get("tasks") or suite_tasks)
    unknown = [t for t in tasks if t not in suite_tasks]
    if unknown:
        raise ValueError(f"unknown tasks {unknown} for suite {cfg.suite!r}; available: {suite_tasks}")
    if expert:
        image_size = cfg.image_size or 64
    elif meta["kind"] == "oracle":
        image_size = cfg.image_size or int(meta["env"].get("image_size") or 64)
    else:
        image_size = cfg.image_size or int(meta["encoder"]["encoder_config"]["image_size"])
    if not expert:
        check_policy_fits(meta, cfg.suite, tasks, image_size)
    needs_pixels = not expert and meta["kind"] != "oracle"
    cameras = tuple(bench.spec.cameras) if (needs_pixels or cfg.videos) else ()
    out.mkdir(parents=True, exist_ok=True)

    R, S = cfg.rollouts_per_task, cfg.eval_seeds
    W = min(cfg.workers, R * S)
    backend = cfg.resolved_backend if W > 1 or cfg.backend != "auto" else "direct"
    if backend == "direct" and W != 1:
        raise ValueError(f"backend='direct' runs one env; got workers={W}")
    ray_link = None
    if backend == "ray":
        from tclewm_rl.collectors.demos import CollectConfig, _ray_init

        _, ray_link = _ray_init(CollectConfig(suite=cfg.suite, out=str(out), workers=W))

    records: list[dict] = []
    videos: list[str] = []
    reused: list[dict] = []
    if cfg.reuse:
        reused, old_videos, old_dir = _reusable_rollouts(cfg, meta, tasks)
        for v in old_videos if cfg.videos and cameras else ():  # its videos are of the reused first seed
            if Path(v).parent != Path("videos"):
                continue
            (out / "videos").mkdir(exist_ok=True)
            if (old_dir / v).resolve() != (out / v).resolve():
                shutil.copyfile(old_dir / v, out / v)
            videos.append(v)
    env_steps_total = 0
    t_start = time.perf_counter()
    bar = tqdm(
        total=len(tasks) * R * S - len(reused), desc=f"eval {cfg.suite}", unit="ep", disable=not cfg.progress
    )
    try:
        for task in tasks:
            # probe: action space and task id of this env fit the policy
            probe = make_eval_env(cfg.suite, task, slots=[0], num_states=R, image_size=image_size, cameras=())
            try:
                _check_env_fits(probe, cfg.suite, task, None if expert else meta["env"].get("num_tasks"))
            finally:
                probe.close()
            lift_stage = bench.has_lift_stage(task)
            taken = [r for r in reused if r["task"] == task]
            records += taken
            done_slots = {r["slot"] for r in taken}
            slots = [s for s in range(R * S) if s not in done_slots]
            if not slots:
                continue  # every rollout of this task was reused
            tid = suite_tasks.index(task)
            nw = min(W, len(slots))  # fewer slots than workers when most were reused
            # Each worker's env and each rollout's policy noise get their own stream (derive_seed); the
            # noise is re-seeded per rollout from (seed, task, eval seed, init state), so results do not
            # depend on the number of workers. The env's own generator only samples random layouts,
            # which the fixed init states replace.
            env_fns = [
                functools.partial(
                    make_eval_env, cfg.suite, task, slots=slots[w::nw], num_states=R, image_size=image_size,
                    cameras=cameras, max_steps=cfg.max_steps or None,
                    seed=derive_seed(cfg.seed, ENV_STREAM, tid, w),
                )
                for w in range(nw)
            ]  # fmt: skip
            seeding = dict(seed=cfg.seed, task_index=tid, rollouts_per_task=R)
            if expert:
                factory = functools.partial(make_eval_expert, cfg.suite, task, **seeding)
            else:
                factory = functools.partial(
                    make_bc_actor, cfg.policy, execution_horizon=cfg.execution_horizon, **seeding,
                    encoder_checkpoint=cfg.encoder_checkpoint, device=cfg.device,
                )  # fmt: skip
            collector = make_collector(
                env_fns, factory, backend=backend, frames_per_batch=64, trajs_per_batch=nw
            )
            pending = set(slots)
            bar.set_description(f"eval {cfg.suite}/{task}")
            try:
                for batch in collector:
                    for ep in split_rollout(batch):
                        env_steps_total += ep.shape[0]
                        rec = _episode_record(ep, task, R, lift_stage)
                        rec["noise_seed"] = derive_seed(
                            cfg.seed, NOISE_STREAM, tid, rec["seed"], rec["init_state"]
                        )
                        if rec["slot"] not in pending:
                            continue  # a worker started its schedule over: already counted
                        pending.discard(rec["slot"])
                        records.append(rec)
                        if rec["slot"] < cfg.videos and cameras:
                            views, flags = episode_frames(ep, cameras)
                            outcome = "success" if rec["success"] else "fail"
                            name = f"{task}_init{rec['init_state']:02d}_{outcome}.mp4"
                            write_video(
                                out / "videos" / name,
                                views,
                                flags,
                                scale=cfg.video_scale,
                                label=f"{cfg.suite}/{task}",
                                view_names=list(cameras),
                                fps=max(1, round(bench.spec.control_hz)),  # real time at the control rate
                            )
                            videos.append(str(Path("videos") / name))
                        bar.update(1)
                        done = records
                        bar.set_postfix(success=f"{sum(r['success'] for r in done) / len(done):.2f}")
                    if not pending:
                        break
                if pending:
                    raise RuntimeError(
                        f"the {backend} collector for {cfg.suite}/{task} stopped before finishing slots "
                        f"{sorted(pending)[:5]}... (a worker died?)"
                    )
            finally:
                collector.shutdown()
    finally:
        bar.close()
        if backend == "ray":
            import ray

            if ray.is_initialized():
                ray.shutdown()
            if ray_link is not None:
                shutil.rmtree(ray_link, ignore_errors=True)
    wall = time.perf_counter() - t_start
    records.sort(key=lambda r: (tasks.index(r["task"]), r["slot"]))
    summary = summarize_rollouts(records, tasks, S)
    results = {
        "config": cfg.to_dict(),
        "policy": {k: v for k, v in meta.items() if k != "train_config"},
        **summary,
        "rollouts": records,
        "videos": videos,
        "throughput": {
            "env_steps": env_steps_total,
            "wall_s": round(wall, 2),
            "env_steps_per_s": env_steps_total / wall if wall > 0 else math.nan,
            "workers": W,
            "backend": backend,
            "reused_rollouts": len(reused),
        },
    }
    (out / RESULTS_JSON).write_text(json.dumps(results, indent=2, default=str))
    title = f"{cfg.suite}: {cfg.policy} ({R} init states × {S} seeds per task)"
    (out / RESULTS_MD).write_text(results_markdown(summary, title))
    o = summary["overall"]
    log.info(
        "eval %s: success %.3f ± %.3f over %d rollouts (grasp %s, place|grasp %s over the %d rollouts of the "
        "%d tasks with a lift stage); %.0f env steps/s",
        cfg.suite, o["success_mean"], o["success_std"], o["rollouts"], _fmt(o["grasp_rate"]),
        _fmt(o["place_given_grasp"]), o["grasp_rollouts"], o["grasp_tasks"],
        results["throughput"]["env_steps_per_s"],
    )  # fmt: skip
    return results
