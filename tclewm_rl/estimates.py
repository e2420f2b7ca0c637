"""Reference times of the package's steps, for the estimates the scripts print before measuring.

Measured on the project's 2-core AMD EPYC (AVX2, fp32, cpu presets); another machine scales them by
its speed. They feed each "next:" line's time (:func:`tclewm_rl.cli.about`) and the comparison's
``--plan`` for the stage kinds none of whose stages has finished yet (a finished stage's own
recorded seconds are preferred: :mod:`tclewm_rl.experiments.scheduler`).

Kept free of torch and every other heavy import (the scripts' ``--help`` imports it).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["REFERENCE", "REFERENCE_S", "TASKS_PER_SUITE", "plan_seconds", "stage_seconds"]

REFERENCE = "on a 2-core CPU"
# A cpu-preset world-model step at batch 32 (README, speed table: 1,500 steps in 984.5 s), a
# cpu-preset BC step at batch 64 (20,000 steps in about 22 min at 2 threads: tclewm_rl.trainers.bc),
# one closed-loop rollout of a cpu-preset policy (1,500 rollouts in about 3 h: issue 39), the
# representation report per frame (about 200 s per 3,000 frames: docs/experiments.md), one
# scripted-expert demonstration collected (README, speed table: 60 in 112.7 s), and one start/goal
# pair at k = 20: two planning calls of 3.13 CPU-s with LeWM's CEM and ~170 env steps of ~11 ms per
# method (docs/planning.md); planning calls scale with iterations x candidates, both with k.
REFERENCE_S: dict[str, float] = {
    "wm_step": 984.5 / 1500,
    "bc_step": 22 * 60 / 20_000,
    "rollout": 3 * 3600 / 1500,
    "analysis_frame": 200 / 3000,
    "demo": 112.7 / 60,
    "planning_calls_k20": 2 * 3.13,
    "pair_env_steps_k20": 170 * 0.011,
}
TASKS_PER_SUITE = 10  # the benchmark suites' (a config that names no tasks runs them all)
FRAMES_PER_DEMO = 150  # about, for an analysis over a whole collected dataset


def plan_seconds(pairs: int, ks: Sequence[int] = (20,), methods: int = 4, iterations: int = 30,
                 candidates: int = 300, mpc: bool = True) -> float:  # fmt: skip
    """Reference seconds of the goal protocol on ``pairs`` start/goal pairs per k (all tasks).

    Examples:
        >>> round(plan_seconds(100) / 60)  # plan.py's defaults: 10 x 10 pairs, k = 20, MPC + 3 baselines
        23
    """
    cem = iterations * candidates / (30 * 300)
    calls = REFERENCE_S["planning_calls_k20"] * cem if mpc else 0.0
    steps = methods * REFERENCE_S["pair_env_steps_k20"]
    return pairs * sum((k / 20) * (calls + steps) for k in ks)


def _tasks(config: Mapping[str, Any]) -> int:
    tasks = config.get("tasks")
    return len(tasks) if tasks else TASKS_PER_SUITE


def stage_seconds(stage: str, config: Mapping[str, Any]) -> float | None:
    """Reference seconds of one comparison stage from its config (None: no reference for it, e.g.
    the paper-size models).

    Examples:
        >>> stage_seconds("bc", {"preset": "cpu", "steps": 3000, "batch_size": 64})
        198.0
        >>> stage_seconds("wm", {"preset": "paper", "steps": 10000, "batch_size": 128}) is None
        True
    """
    c = config
    if stage == "collect":
        return c.get("demos_per_task", 0) * _tasks(c) * REFERENCE_S["demo"]
    if stage in ("wm", "bc"):
        if c.get("preset", "cpu") != "cpu" or not c.get("steps"):
            return None
        batch = {"wm": 32, "bc": 64}[stage]
        return c["steps"] * REFERENCE_S[f"{stage}_step"] * (c.get("batch_size") or batch) / batch
    if stage == "eval":
        return c.get("rollouts_per_task", 0) * c.get("eval_seeds", 1) * _tasks(c) * REFERENCE_S["rollout"]
    if stage == "analyze":
        frames = c.get("max_frames") or 5 * TASKS_PER_SUITE * FRAMES_PER_DEMO
        return frames * REFERENCE_S["analysis_frame"]
    if stage == "latentplan":
        mpc = "iterations" in c  # the MPC arm's stage; the baselines' has no CEM
        methods = 1 if mpc else len(c.get("methods") or ())
        return plan_seconds(c.get("pairs_per_task", 0) * _tasks(c), c.get("ks") or (20,), methods,
                            c.get("iterations", 30), c.get("candidates", 300), mpc=mpc)  # fmt: skip
    if stage in ("report", "union"):
        return 30.0
    return None
