"""Secondary summaries of a setting as rliable reads a benchmark (Agarwal et al., arXiv:2108.13264):
the interquartile mean with a stratified bootstrap, the probability of improvement, and
performance profiles, each over the units of the comparison.

A *score matrix* holds one success rate per run and task: the runs are the units (training seeds,
or (task, seed) pipelines) and the tasks are the record's tasks where it counts successes per task,
else its strata. An arm's scores are a list with one array of run scores per task (the runs may
differ in number between tasks and arms).

- :func:`iqm`: the mean of the middle 50 % of all run scores (``scipy.stats.trim_mean`` at 0.25,
  rliable's ``aggregate_iqm``); robust to one outlying run, less noisy than the median.
- :func:`probability_of_improvement`: the average over tasks of P(X > Y) + ½ P(X = Y) for a run X
  of arm a and Y of arm b on the same task (the Mann–Whitney U over m · n, rliable's
  ``probability_of_improvement``).
- :func:`performance_profile`: per threshold τ the share of runs scoring above τ, averaged over
  tasks (rliable's run-score distribution).
- :func:`stratified_bootstrap`: percentile intervals of any of these, the runs of every (arm, task)
  resampled with replacement on their own (rliable's ``StratifiedBootstrap``).

``rliable`` itself is not a dependency: it requires ``arch`` (and with it ``statsmodels``),
``seaborn`` and ``absl-py`` for these few array operations, and beside our pins its ``library``
module (the stratified bootstrap, the profiles) does not import: arch 7.2.0 fails at import under
pandas 3 (``deprecate_kwarg() missing ... 'new_arg_name'``; rliable 1.2.0 installed in a separate
environment, 2026-12-25). So they are written here on numpy and scipy, following its definitions;
in that environment ``rliable.metrics`` gave the same IQM and probability of improvement as these
on the single-task and planning records (0.064 and 0.6125; 0.1044 and 0.3667), and the tests check
them against hand computations and scipy.

Examples:
    >>> tc = [np.array([0.10, 0.04]), np.array([0.06, 0.08])]  # 2 tasks x 2 runs
    >>> raw = [np.array([0.12, 0.08]), np.array([0.02, 0.06])]
    >>> round(iqm(tc), 3), round(probability_of_improvement(tc, raw), 3)
    (0.07, 0.562)
    >>> float(performance_profile(tc, [0.05])[0])
    0.75
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from tclewm_rl.analysis.stats import CONFIDENCE, Arm

__all__ = [
    "N_BOOT",
    "TAUS",
    "aggregate_summary",
    "iqm",
    "performance_profile",
    "probability_of_improvement",
    "score_lists",
    "stratified_bootstrap",
]

N_BOOT = 2000
TAUS = np.linspace(0.0, 1.0, 101)


def _flat(scores: Sequence[np.ndarray]) -> np.ndarray:
    return np.concatenate([np.asarray(s, dtype=np.float64).ravel() for s in scores])


def iqm(scores: Sequence[np.ndarray]) -> float:
    """Interquartile mean of every run score of every task (25 % trimmed from each end)."""
    from scipy.stats import trim_mean

    return float(trim_mean(_flat(scores), 0.25))


def probability_of_improvement(a: Sequence[np.ndarray], b: Sequence[np.ndarray]) -> float:
    """mean over tasks of P(X_a > X_b) + ½ P(X_a = X_b), runs of each arm on that task."""
    if len(a) != len(b) or not len(a):
        raise ValueError(f"both arms need the same tasks (>= 1); got {len(a)} and {len(b)}")
    out = []
    for x, y in zip(a, b):
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        gt = (x[:, None] > y[None, :]).mean()
        eq = (x[:, None] == y[None, :]).mean()
        out.append(gt + 0.5 * eq)
    return float(np.mean(out))


def performance_profile(scores: Sequence[np.ndarray], taus: Sequence[float] = TAUS) -> np.ndarray:
    """[len(taus)] per τ the share of runs with a score above τ, averaged over tasks."""
    t = np.asarray(taus, dtype=np.float64)
    return np.mean([(np.asarray(s, dtype=np.float64)[:, None] > t[None, :]).mean(0) for s in scores], axis=0)


def stratified_bootstrap(
    stat: Callable[..., Any],
    *arms: Sequence[np.ndarray],
    n_boot: int = N_BOOT,
    seed: int = 0,
    confidence: float = CONFIDENCE,
) -> dict:
    """``stat(*arms)`` and its percentile interval over ``n_boot`` stratified resamples.

    Every (arm, task) has its runs resampled with replacement, independently of the others; ``stat``
    may return a number or an array (e.g. a profile), and the interval is taken element-wise.
    Returns ``{"value", "ci": [lo, hi]}`` (arrays where ``stat`` returns one).
    """
    if n_boot < 100:
        raise ValueError(f"{n_boot=} is too few for a percentile interval; use >= 100")
    rng = np.random.default_rng(seed)
    arrs = [[np.asarray(s, dtype=np.float64) for s in arm] for arm in arms]
    reps = []
    for _ in range(n_boot):
        res = [[s[rng.integers(0, s.size, s.size)] for s in arm] for arm in arrs]
        reps.append(np.asarray(stat(*res), dtype=np.float64))
    reps = np.stack(reps)
    lo, hi = np.quantile(reps, [(1 - confidence) / 2, (1 + confidence) / 2], axis=0)
    value = np.asarray(stat(*arrs), dtype=np.float64)
    as_out = (lambda x: float(x)) if value.ndim == 0 else (lambda x: x)
    return {"value": as_out(value), "ci": [as_out(lo), as_out(hi)]}


def score_lists(arm: Arm) -> tuple[list[np.ndarray], str]:
    """The arm's run scores per task: per task column where every stratum has several, else per
    stratum (a suite's pooled success per seed, or the single-task setting's one task); and which."""
    if all(c.shape[1] > 1 for c in arm.successes):
        return [
            c[:, k] / n[:, k] for c, n in zip(arm.successes, arm.rollouts) for k in range(c.shape[1])
        ], "task"
    return [arm.seed_success(h) for h in range(arm.num_suites)], "stratum"


def aggregate_summary(
    arms: Mapping[str, Arm], a: str, b: str, *, n_boot: int = N_BOOT, seed: int = 0
) -> dict:
    """Per arm the IQM and mean of its run scores with stratified-bootstrap intervals and its
    performance profile (with a pointwise band); and P(``a`` > ``b``) with its interval."""
    scores, tasks = {}, None
    for lab, arm in arms.items():
        scores[lab], tasks = score_lists(arm)
    out_arms = {}
    for j, (lab, sc) in enumerate(scores.items()):
        prof = stratified_bootstrap(performance_profile, sc, n_boot=n_boot, seed=seed + 3 * j)
        out_arms[lab] = {
            "iqm": stratified_bootstrap(iqm, sc, n_boot=n_boot, seed=seed + 3 * j + 1),
            "mean": stratified_bootstrap(
                lambda s: float(np.mean(_flat(s))), sc, n_boot=n_boot, seed=seed + 3 * j + 2
            ),  # fmt: skip
            "profile": {
                "taus": TAUS.tolist(),
                "value": prof["value"].tolist(),
                "lo": prof["ci"][0].tolist(),
                "hi": prof["ci"][1].tolist(),
            },  # fmt: skip
            "runs": int(sum(np.asarray(s).size for s in sc)),
        }
    poi = stratified_bootstrap(
        probability_of_improvement, scores[a], scores[b], n_boot=n_boot, seed=seed + 99
    )
    return {"arms": out_arms, "poi": {"a": a, "b": b, **poi}, "tasks": tasks, "n_boot": n_boot,
            "n_tasks": len(scores[a])}  # fmt: skip
