"""Success rates with their uncertainty: per-arm mean ± std over training seeds, a stratified
bootstrap confidence interval of a difference between arms, and Fisher's exact test.

An *arm* (a method, or a baseline such as the random encoder) is evaluated per suite as
``successes[S, K]`` out of ``rollouts[S, K]``: S training seeds x K tasks. The success of one
training seed is its pooled success over its tasks' rollouts (with equal rollouts per task: the mean
over tasks); the arm's success in a suite is the mean over its training seeds, and the average over
suites is the mean of the per-suite values.

The bootstrap is stratified and hierarchical, as rliable's (Agarwal et al., 2021, arXiv:2108.13264)
stratified bootstrap: per bootstrap sample and per suite, the training seeds of each arm are
resampled with replacement within the arm, then the rollouts of every (task, resampled seed)
stratum are resampled with replacement within that stratum. Resampling ``n`` binary outcomes with
``c`` successes gives ``Binomial(n, c / n)`` successes, which is how it is drawn (same
distribution, no per-rollout loop). The CI is the percentile interval of the resampled difference.
It includes both sources of variance (which encoder a training seed gives, and which rollouts
succeed); with few seeds (3) the seed part of a percentile bootstrap is known to be somewhat
narrow, so the interval is reported beside the per-seed values and beside Welch's t interval over
training seeds (``welch``), which treats the seeds as the units and is the conservative one.

The p-value is Fisher's exact test (two-sided) on the pooled 2 x 2 table of successes and failures
(scipy.stats.fisher_exact). It treats rollouts as independent draws and so tests "the two arms'
policies differ on these rollouts"; the bootstrap CI is the statement that includes seed variance.

Examples:
    >>> import numpy as np
    >>> raw = Arm.from_counts([[[2, 1], [0, 3]]], [[[10, 10], [10, 10]]])  # 1 suite, 2 seeds, 2 tasks
    >>> tc = Arm.from_counts([[[5, 4], [6, 3]]], [[[10, 10], [10, 10]]])
    >>> s = arm_summary(raw)
    >>> round(s["suites"][0]["mean"], 3), s["suites"][0]["rollouts"]
    (0.15, 40)
    >>> d = compare_arms(tc, raw, n_boot=2000, seed=0)
    >>> round(d["avg"]["delta"], 3), d["avg"]["ci"][0] > 0, d["avg"]["p"] < 0.01
    (0.3, True, True)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Arm",
    "arm_summary",
    "bootstrap_success",
    "compare_arms",
    "fisher_exact_p",
    "welch_interval",
    "CONFIDENCE",
]

CONFIDENCE = 0.95
N_BOOT = 10_000


@dataclass(frozen=True)
class Arm:
    """Evaluation counts of one arm: per suite ``successes[S, K]`` and ``rollouts[S, K]`` (ints)."""

    successes: tuple[np.ndarray, ...]
    rollouts: tuple[np.ndarray, ...]

    @classmethod
    def from_counts(cls, successes: Sequence, rollouts: Sequence) -> Arm:
        """One ``[S, K]`` array of successes and of rollouts per suite (S and K may differ by suite)."""
        succ, roll = [], []
        if len(successes) != len(rollouts) or not len(successes):
            raise ValueError(
                f"got {len(successes)} suites of successes and {len(rollouts)} of rollouts; "
                "give one [seeds, tasks] array of each per suite (at least one suite)"
            )
        for i, (c, n) in enumerate(zip(successes, rollouts)):
            c, n = np.asarray(c), np.asarray(n)
            if c.ndim != 2 or c.shape != n.shape or 0 in c.shape:
                raise ValueError(
                    f"suite {i}: successes {c.shape} and rollouts {n.shape} must both be [seeds, tasks] "
                    "arrays of the same non-empty shape"
                )
            if (n < 1).any() or (c < 0).any() or (c > n).any() or (c != np.round(c)).any():
                raise ValueError(
                    f"suite {i}: need integer 0 <= successes <= rollouts and rollouts >= 1 per (seed, task); "
                    f"got successes {c.tolist()} of rollouts {n.tolist()}"
                )
            succ.append(c.astype(np.int64))
            roll.append(n.astype(np.int64))
        return cls(tuple(succ), tuple(roll))

    @property
    def num_suites(self) -> int:
        return len(self.successes)

    def seed_success(self, suite: int) -> np.ndarray:
        """[S] pooled success of each training seed in ``suite``."""
        return self.successes[suite].sum(1) / self.rollouts[suite].sum(1)


def _mean_std(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=np.float64)
    return {
        "mean": float(x.mean()),
        # sample standard deviation over training seeds (n - 1); 0 for a single seed
        "std": float(x.std(ddof=1)) if x.size > 1 else 0.0,
        "n_seeds": int(x.size),
        "per_seed": x.tolist(),
    }


def _per_seed_over_suites(arm: Arm) -> np.ndarray | None:
    """[S] per training-seed index, the mean success over suites (None if suites differ in S)."""
    if len({x.shape[0] for x in arm.successes}) != 1:
        return None
    return np.mean([arm.seed_success(i) for i in range(arm.num_suites)], axis=0)


def arm_summary(
    arm: Arm, *, n_boot: int | None = None, seed: int = 0, confidence: float = CONFIDENCE
) -> dict:
    """Per suite and averaged over suites: success mean ± std over seeds, rollouts and successes.

    ``avg`` takes, per training-seed index, the mean over suites, then mean ± std over seeds (the
    suites must have the same number of seeds); its ``rollouts`` are the total. With ``n_boot``,
    every entry also has ``ci``: the percentile interval of the arm's success under the stratified
    bootstrap of :func:`compare_arms` (``seed`` seeds its generator), the average's of the mean
    over suites.
    """
    suites = []
    for i in range(arm.num_suites):
        suites.append(
            {
                **_mean_std(arm.seed_success(i)),
                "rollouts": int(arm.rollouts[i].sum()),
                "successes": int(arm.successes[i].sum()),
            }
        )
    per_seed = _per_seed_over_suites(arm)
    avg = None
    if per_seed is not None:
        avg = {
            **_mean_std(per_seed),
            "rollouts": sum(s["rollouts"] for s in suites),
            "successes": sum(s["successes"] for s in suites),
        }
    if n_boot is not None:
        _check_bootstrap(n_boot, confidence)
        rng = np.random.default_rng(seed)
        q = [(1 - confidence) / 2, (1 + confidence) / 2]
        reps = [bootstrap_success(arm, i, n_boot, rng) for i in range(arm.num_suites)]
        for entry, r in zip(suites, reps):
            entry["ci"] = _percentile_interval(r, q)
        if avg is not None:
            avg["ci"] = _percentile_interval(np.mean(reps, axis=0), q)
    return {"suites": suites, "avg": avg}


def _check_bootstrap(n_boot: int, confidence: float) -> None:
    if n_boot < 100:
        raise ValueError(f"{n_boot=} is too few for a percentile interval; use >= 100 (default {N_BOOT})")
    if not 0 < confidence < 1:
        raise ValueError(f"{confidence=} must be in (0, 1)")


def _percentile_interval(reps: np.ndarray, q) -> list[float]:
    lo, hi = np.quantile(reps, q)
    return [float(lo), float(hi)]


def bootstrap_success(arm: Arm, suite: int, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """[n_boot] bootstrap replicates of the arm's success in ``suite`` (seeds, then rollouts)."""
    c, n = arm.successes[suite], arm.rollouts[suite]
    S = c.shape[0]
    idx = rng.integers(0, S, size=(n_boot, S))  # resample training seeds within the arm
    nn = n[idx]  # [B, S, K]
    draws = rng.binomial(nn, c[idx] / nn)  # resample rollouts within each (task, seed) stratum
    return (draws.sum(-1) / nn.sum(-1)).mean(-1)


def fisher_exact_p(successes_a: int, rollouts_a: int, successes_b: int, rollouts_b: int) -> float:
    """Two-sided Fisher exact test of equal success probability on the pooled 2 x 2 table.

    Examples:
        >>> round(fisher_exact_p(10, 300, 5, 300), 2)  # the README's cpu-preset spatial result
        0.3
    """
    from scipy.stats import fisher_exact

    for s, n in ((successes_a, rollouts_a), (successes_b, rollouts_b)):
        if not 0 <= s <= n or n < 1:
            raise ValueError(f"need 0 <= successes <= rollouts and rollouts >= 1; got {s} of {n}")
    table = [[successes_a, rollouts_a - successes_a], [successes_b, rollouts_b - successes_b]]
    return float(fisher_exact(table, alternative="two-sided").pvalue)


def compare_arms(
    a: Arm, b: Arm, *, n_boot: int = N_BOOT, seed: int = 0, confidence: float = CONFIDENCE
) -> dict:
    """Δ = success(a) − success(b) per suite and averaged over suites, with a CI and a p-value.

    Args:
        a, b: the two arms, evaluated on the same suites (in the same order).
        n_boot: bootstrap resamples (10,000 by default).
        seed: seed of the bootstrap's generator (the result is a pure function of the inputs).
        confidence: coverage of the percentile interval.

    Returns:
        ``{"suites": [per suite], "avg": {...}, "n_boot", "confidence", "method"}``, each entry
        ``{"delta", "ci": [lo, hi], "p", "successes": [a, b], "rollouts": [a, b]}``. ``p`` is the
        two-sided Fisher exact test on the pooled counts of that entry.
    """
    if a.num_suites != b.num_suites:
        raise ValueError(
            f"arms cover {a.num_suites} and {b.num_suites} suites; compare them on the same suites"
        )
    _check_bootstrap(n_boot, confidence)
    rng = np.random.default_rng(seed)
    q = [(1 - confidence) / 2, (1 + confidence) / 2]
    out, reps = [], []
    for i in range(a.num_suites):
        ra, rb = bootstrap_success(a, i, n_boot, rng), bootstrap_success(b, i, n_boot, rng)
        reps.append(ra - rb)
        out.append(_entry(a.seed_success(i).mean() - b.seed_success(i).mean(), ra - rb, q,
                          [int(a.successes[i].sum()), int(b.successes[i].sum())],
                          [int(a.rollouts[i].sum()), int(b.rollouts[i].sum())]))  # fmt: skip
        out[-1]["welch"] = welch_interval(a.seed_success(i), b.seed_success(i), confidence)
    avg = _entry(
        float(np.mean([e["delta"] for e in out])),
        np.mean(reps, axis=0),
        q,
        [sum(e["successes"][0] for e in out), sum(e["successes"][1] for e in out)],
        [sum(e["rollouts"][0] for e in out), sum(e["rollouts"][1] for e in out)],
    )
    pa, pb = _per_seed_over_suites(a), _per_seed_over_suites(b)
    avg["welch"] = None if pa is None or pb is None else welch_interval(pa, pb, confidence)
    return {
        "suites": out,
        "avg": avg,
        "n_boot": n_boot,
        "confidence": confidence,
        "seed": seed,
        "method": "stratified bootstrap (seeds within arm, rollouts within (task, seed)); "
        "Fisher exact two-sided on pooled counts",
    }


def welch_interval(a: Sequence[float], b: Sequence[float], confidence: float = CONFIDENCE) -> dict | None:
    """Welch's t interval of mean(a) − mean(b) from per-training-seed successes (None below 2 seeds).

    The seeds are the units, so the interval carries the seed-to-seed variance (and, inside each
    seed's success, the rollout noise) with the t distribution's small-sample width; with 3 seeds
    per arm it is much wider than the stratified bootstrap, whose seed part is narrow at S = 3.

    Examples:
        >>> w = welch_interval([0.30, 0.34, 0.38], [0.20, 0.22, 0.24])
        >>> round(w["delta"], 3), round(w["df"], 2), w["ci"][0] > 0
        (0.12, 2.94, True)
    """
    from scipy.stats import t

    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.size < 2 or b.size < 2:
        return None
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    se = float(np.sqrt(va + vb))
    delta = float(a.mean() - b.mean())
    if se == 0.0:
        return {"delta": delta, "ci": [delta, delta], "df": None, "se": 0.0}
    df = float((va + vb) ** 2 / (va**2 / (a.size - 1) + vb**2 / (b.size - 1)))
    h = float(t.ppf((1 + confidence) / 2, df)) * se
    return {"delta": delta, "ci": [delta - h, delta + h], "df": df, "se": se}


def _entry(delta, reps: np.ndarray, q, successes, rollouts) -> dict:
    return {
        "delta": float(delta),
        "ci": _percentile_interval(reps, q),
        "p": fisher_exact_p(successes[0], rollouts[0], successes[1], rollouts[1]),
        "successes": successes,
        "rollouts": rollouts,
    }
