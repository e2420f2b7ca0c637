"""Success rates with their uncertainty, with the training seed as the unit of replication.

An *arm* (a method, or a baseline such as the random encoder) is evaluated per *stratum* as
``successes[S, K]`` out of ``rollouts[S, K]``: S training seeds x K tasks. A stratum is a suite
(suite-wise and all-suite training), or one task in the single-task setting, where every
(task, training seed) pair is a pipeline of its own. The success of one training seed is its pooled
success over its tasks' rollouts; the arm's success in a stratum is the mean over its training
seeds, and the average is the mean of the per-stratum values.

**Seed level** (every stratum has >= 2 training seeds in each arm): the training seeds are the
units. Rollouts of one policy are not independent draws of the method (Agarwal et al., 2021,
arXiv:2108.13264), so a test that pools them overstates significance. Per stratum h and arm,
ȳ_h is the mean of the S_h seed successes and v_h = s_h² / S_h its variance estimate (s_h² the
sample variance over seeds: it holds the seed-to-seed spread and each seed's rollout noise, so
nothing is added on top). The difference Δ_h = ȳ_a,h − ȳ_b,h has variance v_a,h + v_b,h, and the
average Δ = (1/H) Σ_h Δ_h has (1/H²) Σ_h (v_a,h + v_b,h): strata are independent runs, so no seed
of one suite is paired with a seed of another. Its degrees of freedom are Welch–Satterthwaite's,
(Σ v)² / Σ v² / (S − 1) over the (arm, stratum) components. The p-value is the two-sided t test of
Δ = 0 with the same standard error and degrees of freedom as the interval Δ ± t_df · se, so p < α
exactly when the (1 − α) interval excludes 0. An arm's own interval is the same t interval of its
mean (S − 1 degrees of freedom per stratum, Satterthwaite's over strata for the average).

Each arm's per-seed variance is floored at the rollouts' binomial variance at the stratum's pooled
rate (:func:`binomial_floor`): seeds cannot truly agree more closely than their rollouts allow, and
without the floor two seeds that both scored 3/20 would claim a zero-width interval.

The method was chosen by simulation (``benchmarks/stats_calibration.py --replicates 4000``, the
issue's design: 2 suites x 10 tasks, 3 seeds per arm, 200 rollouts per seed, base rates 0.3 and 0.6,
seed SDs of 0, 5 and 10 points). With no true effect it rejected in 0.2–3.9 % of replicates per
suite and on average, and its interval covered the true difference in 96.0–99.9 %, also with a
+10-point effect; with unequal seed spreads (10 or 8 against 2 points) it rejected in 3.2–4.5 %
(without the floor: up to 5.2 %, coverage down to 94.8 %). Pooled Fisher rejected in 24–26 % at a
seed SD of 5 points and 51–52 % at 10; the two-stage stratified bootstrap of results format 5 in
8–10 % and 12–15 %; a seed-level percentile bootstrap in 15–20 % at every SD. A quasi-binomial model
is 13–21 % narrower but rejects in 6.2–7.3 % when one arm's seeds spread more than the other's (it
pools their dispersion). The floor costs nothing from a seed SD of 5 points on and makes the
interval 10 % wider (more conservative) at 0.

**Rollouts only** (a stratum with a single training seed, as in the budget pilot): there is no
seed-level variance to estimate. An arm's interval is Wilson's score interval of its pooled
rollouts, a difference's Newcombe's score interval (:func:`tclewm_rl.analysis.inference.newcombe_interval`)
and its p-value Fisher's exact test on the pooled 2 x 2 table. All three speak about these
policies' rollouts, not about the method, and are labelled ``"rollouts only"``. (Until results
format 7 the intervals were the rollout bootstrap's, which collapses to a point at 0/100 against
0/100; it is kept for an average over suites of unequal rollouts.)

Examples:
    >>> n = [[[100, 100], [100, 100]]]  # 1 suite, 2 training seeds x 2 tasks, 100 rollouts each
    >>> raw = Arm.from_counts([[[20, 10], [10, 25]]], n)
    >>> tc = Arm.from_counts([[[50, 40], [60, 35]]], n)
    >>> s = arm_summary(raw)
    >>> round(s["suites"][0]["mean"], 4), s["suites"][0]["rollouts"], s["suites"][0]["method"]
    (0.1625, 400, 'seed level')
    >>> d = compare_arms(tc, raw)
    >>> round(d["avg"]["delta"], 3), round(d["avg"]["df"], 2), d["avg"]["ci"][0] > 0, d["avg"]["p"] < 0.05
    (0.3, 2.0, True, True)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Arm",
    "arm_summary",
    "binomial_floor",
    "bootstrap_success",
    "compare_arms",
    "fisher_exact_p",
    "fisher_exact_p_batch",
    "seed_level_difference",
    "seed_level_mean",
    "t_inference",
    "welch_interval",
    "wilson_interval",
    "CONFIDENCE",
    "N_BOOT",
    "ROLLOUTS_ONLY",
    "SEED_LEVEL",
]

CONFIDENCE = 0.95
N_BOOT = 10_000
SEED_LEVEL = "seed level"
ROLLOUTS_ONLY = "rollouts only"
_SEED_LEVEL_TEXT = (
    "seed level: t interval and test on the mean of training-seed successes per stratum (Welch–"
    "Satterthwaite df; the average's variance is the sum of the strata's over n_strata²); p < 0.05 "
    "exactly when the 95 % CI excludes 0"
)
_ROLLOUTS_ONLY_TEXT = (
    "rollouts only (a stratum with one training seed): Newcombe's score interval of the difference "
    "of pooled counts; Fisher exact two-sided on pooled counts"
)


@dataclass(frozen=True)
class Arm:
    """Evaluation counts of one arm: per stratum ``successes[S, K]`` and ``rollouts[S, K]`` (ints)."""

    successes: tuple[np.ndarray, ...]
    rollouts: tuple[np.ndarray, ...]

    @classmethod
    def from_counts(cls, successes: Sequence, rollouts: Sequence) -> Arm:
        """One ``[S, K]`` array of successes and of rollouts per stratum (S and K may differ by stratum)."""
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

    def num_seeds(self, suite: int) -> int:
        return int(self.successes[suite].shape[0])

    def seed_success(self, suite: int) -> np.ndarray:
        """[S] pooled success of each training seed in ``suite``."""
        return self.successes[suite].sum(1) / self.rollouts[suite].sum(1)


# ----------------------------------------------------------------------------------------------
# Seed level: a t interval and the test it inverts (vectorised over any leading batch dims)
# ----------------------------------------------------------------------------------------------
def t_inference(estimate, variances, dof, confidence: float = CONFIDENCE) -> dict[str, np.ndarray]:
    """Two-sided t test of ``estimate = 0`` and the interval it inverts, Welch–Satterthwaite df.

    Args:
        estimate: ``[*B]`` the estimates.
        variances: ``[*B, C]`` independent variance components whose sum is var(estimate) (each
            one already weighted, e.g. s² / S / H² for one arm in one of H strata).
        dof: ``[C]`` (or ``[*B, C]``) the degrees of freedom of each component (S − 1).
        confidence: coverage of the interval.

    Returns:
        ``{"se", "df", "lo", "hi", "p"}``, each ``[*B]``. ``df = (Σ v)² / Σ (v² / dof)``; the
        interval is ``estimate ± t_{(1+confidence)/2, df} · se`` and ``p = 2 P(T_df > |estimate| / se)``,
        so ``p < 1 − confidence`` exactly when the interval excludes 0. Where every component is 0
        (all seeds agree exactly, e.g. every rollout failed) ``se = 0``, the interval is the point
        and ``p`` is 1 if the estimate is 0, else 0.

    Examples:
        >>> r = t_inference(0.1, [[0.02**2, 0.03**2]], [2, 2])
        >>> round(float(r["se"][0]), 4), round(float(r["df"][0]), 2), bool(r["lo"][0] < 0 < r["hi"][0])
        (0.0361, 3.48, True)
    """
    from scipy.stats import t

    _check_confidence(confidence)
    v = np.asarray(variances, dtype=np.float64)
    est = np.broadcast_to(np.asarray(estimate, dtype=np.float64), v.shape[:-1])
    dof = np.broadcast_to(np.asarray(dof, dtype=np.float64), v.shape)
    if (v < 0).any() or (dof < 1).any():
        raise ValueError("variance components must be >= 0 and their degrees of freedom >= 1")
    var = v.sum(-1)
    se = np.sqrt(var)
    pos = var > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        df = np.where(pos, var**2 / (v**2 / dof).sum(-1), np.nan)
        half = np.where(pos, t.ppf((1 + confidence) / 2, df) * se, 0.0)
        p = np.where(pos, 2 * t.sf(np.abs(est) / np.where(pos, se, 1.0), df), (est == 0).astype(float))
    return {"se": se, "df": df, "lo": est - half, "hi": est + half, "p": np.minimum(p, 1.0)}


def _seed_moments(y, floor=None) -> tuple[np.ndarray, np.ndarray, int]:
    y = np.asarray(y, dtype=np.float64)
    S = y.shape[-1]
    if S < 2:
        raise ValueError(f"a seed-level interval needs >= 2 training seeds per arm and stratum; got {S}")
    s2 = y.var(-1, ddof=1)
    if floor is not None:
        s2 = np.maximum(s2, floor)
    return y.mean(-1), s2 / S, S


def binomial_floor(successes, rollouts, rollouts_per_seed) -> np.ndarray:
    """The variance one seed's success has from its rollouts alone, at the stratum's pooled rate.

    ``p̃ (1 − p̃) / n`` with ``p̃ = (successes + ½) / (rollouts + 1)`` (the pooled counts of both
    arms in the stratum; the half keeps it above 0 when every rollout failed or succeeded) and ``n``
    the arm's rollouts per seed. A seed's success varies at least this much between training seeds,
    whatever the seeds' sample variance says: it keeps a few agreeing seeds (2 seeds that both
    scored 3/20) from claiming a zero-width interval.

    Examples:
        >>> round(float(binomial_floor(120, 400, 200)), 6)  # p̃ = 120.5 / 401, 200 rollouts per seed
        0.001051
    """
    p = (np.asarray(successes, dtype=np.float64) + 0.5) / (np.asarray(rollouts, dtype=np.float64) + 1.0)
    return p * (1 - p) / np.asarray(rollouts_per_seed, dtype=np.float64)


def seed_level_difference(
    a: Sequence, b: Sequence, confidence: float = CONFIDENCE, *, floor_a=None, floor_b=None
) -> dict[str, list | dict]:
    """Δ = mean(a) − mean(b) per stratum and averaged over strata, from per-seed successes.

    Args:
        a, b: per stratum an array ``[*B, S]`` of the arm's per-training-seed successes (S >= 2;
            it may differ by arm and stratum; ``*B`` are batch dims, e.g. simulation replicates).
        confidence: coverage of the intervals.
        floor_a, floor_b: per stratum ``[*B]`` (or None) a lower bound on the arm's per-seed
            variance (:func:`binomial_floor`); the sample variance over seeds is used above it.

    Returns:
        ``{"strata": [per stratum], "avg": {...}}``, each ``{"delta", "se", "df", "lo", "hi", "p"}``
        of ``[*B]`` arrays (see :func:`t_inference`). The average's variance is the sum of the
        strata's over H²: independent runs, no pairing of seeds across strata.

    Examples:
        >>> r = seed_level_difference([[0.31, 0.42, 0.36]], [[0.25, 0.22, 0.30]])
        >>> round(float(r["avg"]["delta"]), 3), round(float(r["avg"]["df"]), 2)
        (0.107, 3.67)
    """
    if len(a) != len(b) or not len(a):
        raise ValueError(f"got {len(a)} and {len(b)} strata; compare the arms on the same (>= 1) strata")
    H = len(a)
    fa = [None] * H if floor_a is None else list(floor_a)
    fb = [None] * H if floor_b is None else list(floor_b)
    if len(fa) != H or len(fb) != H:
        raise ValueError(f"give one variance floor per stratum ({H}); got {len(fa)} and {len(fb)}")
    strata, means, comps, dofs = [], [], [], []
    for ya, yb, fla, flb in zip(a, b, fa, fb):
        (ma, va, Sa), (mb, vb, Sb) = _seed_moments(ya, fla), _seed_moments(yb, flb)
        d = ma - mb
        strata.append({"delta": d, **t_inference(d, np.stack([va, vb], -1), [Sa - 1, Sb - 1], confidence)})
        means.append(d)
        comps += [va / H**2, vb / H**2]
        dofs += [Sa - 1, Sb - 1]
    d = np.mean(means, axis=0)
    avg = {"delta": d, **t_inference(d, np.stack(comps, -1), dofs, confidence)}
    return {"strata": strata, "avg": avg}


def seed_level_mean(a: Sequence, confidence: float = CONFIDENCE, *, floor=None) -> dict[str, list | dict]:
    """An arm's success per stratum and averaged over strata with its t interval (``p`` tests 0).

    ``a``: per stratum ``[*B, S]`` per-seed successes (S >= 2); ``floor``: per stratum a lower
    bound on the per-seed variance, as in :func:`seed_level_difference`. Same return as
    :func:`seed_level_difference`, with ``"mean"`` for ``"delta"``.
    """
    if not len(a):
        raise ValueError("give at least one stratum")
    H = len(a)
    fl = [None] * H if floor is None else list(floor)
    strata, means, comps, dofs = [], [], [], []
    for y, f in zip(a, fl):
        m, v, S = _seed_moments(y, f)
        strata.append({"mean": m, **t_inference(m, v[..., None], [S - 1], confidence)})
        means.append(m)
        comps.append(v / H**2)
        dofs.append(S - 1)
    m = np.mean(means, axis=0)
    return {"strata": strata, "avg": {"mean": m, **t_inference(m, np.stack(comps, -1), dofs, confidence)}}


# ----------------------------------------------------------------------------------------------
# Rollouts only: bootstrap and Fisher's exact test
# ----------------------------------------------------------------------------------------------
def _z(confidence: float) -> float:
    from scipy.stats import norm

    return float(norm.ppf((1 + confidence) / 2))


def _check_confidence(confidence: float) -> None:
    if not 0 < confidence < 1:
        raise ValueError(f"{confidence=} must be in (0, 1)")


def _check_bootstrap(n_boot: int, confidence: float) -> None:
    if n_boot < 100:
        raise ValueError(f"{n_boot=} is too few for a percentile interval; use >= 100 (default {N_BOOT})")
    _check_confidence(confidence)


def _percentile_interval(reps: np.ndarray, q) -> list[float]:
    lo, hi = np.quantile(reps, q)
    return [float(lo), float(hi)]


def bootstrap_success(arm: Arm, suite: int, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """[n_boot] bootstrap replicates of the arm's success in ``suite`` (seeds, then rollouts).

    Per replicate the training seeds are resampled with replacement within the arm, then the
    rollouts of every (task, resampled seed) within that stratum: ``n`` binary outcomes with ``c``
    successes resample to ``Binomial(n, c / n)`` successes (same distribution, no per-rollout loop).
    With one seed it is the rollout bootstrap alone, the ``"rollouts only"`` interval.
    """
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


def fisher_exact_p_batch(successes_a, rollouts_a: int, successes_b, rollouts_b: int) -> np.ndarray:
    """:func:`fisher_exact_p` for arrays of successes (``[*B]`` each) at fixed rollout counts.

    The two-sided p sums the hypergeometric probabilities of the tables no more likely than the
    observed one, with scipy's relative tolerance of 1e-7 for ties.

    Examples:
        >>> [round(float(p), 2) for p in fisher_exact_p_batch([10, 5], 300, [5, 5], 300)]
        [0.3, 1.0]
    """
    from scipy.special import gammaln

    ca, cb = np.asarray(successes_a, dtype=np.int64), np.asarray(successes_b, dtype=np.int64)
    if (ca < 0).any() or (ca > rollouts_a).any() or (cb < 0).any() or (cb > rollouts_b).any():
        raise ValueError(f"need 0 <= successes <= rollouts ({rollouts_a}, {rollouts_b}) in both arms")
    ca, cb = np.broadcast_arrays(ca, cb)
    na, nb = rollouts_a, rollouts_b
    k = (ca + cb)[..., None]  # successes in both arms: the table's fixed margin
    lf = gammaln(np.arange(na + nb + 2, dtype=np.float64))  # log(n!) = lf[n + 1]

    def logpmf(x):  # log P(x of the k successes fall in arm a), hypergeometric; -inf off its support
        # C(k, x) C(na + nb − k, na − x) / C(na + nb, na), from log factorials (indices clipped off
        # the support, where the value is replaced by -inf)
        ok = (x >= np.maximum(0, k - nb)) & (x <= np.minimum(k, na))
        x = np.clip(x, np.maximum(0, k - nb), np.minimum(k, na))
        v = lf[k + 1] - lf[x + 1] - lf[k - x + 1]
        v = v + lf[na + nb - k + 1] - lf[na - x + 1] - lf[nb - k + x + 1]
        return np.where(ok, v - (lf[na + nb + 1] - lf[na + 1] - lf[nb + 1]), -np.inf)

    logp = logpmf(np.arange(na + 1))  # [*B, na + 1]
    obs = logpmf(ca[..., None])
    keep = logp <= obs + np.log1p(1e-7)
    return np.minimum(np.where(keep, np.exp(logp), 0.0).sum(-1), 1.0)


# ----------------------------------------------------------------------------------------------
# Per-arm summaries and differences between arms
# ----------------------------------------------------------------------------------------------
def _mean_std(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=np.float64)
    return {
        "mean": float(x.mean()),
        # sample standard deviation over training seeds (n - 1); 0 for a single seed
        "std": float(x.std(ddof=1)) if x.size > 1 else 0.0,
        "n_seeds": int(x.size),
        "per_seed": x.tolist(),
    }


def _units(arm: Arm) -> np.ndarray:
    """[sum of S over strata] every unit's success: each (stratum, training seed) pipeline once.

    The spread of an average is the SD over these, the units it averages; no seed of one stratum
    is paired with a seed of another (they are independent runs).
    """
    return np.concatenate([arm.seed_success(i) for i in range(arm.num_suites)])


def _seed_level(*arms: Arm) -> bool:
    return all(arm.num_seeds(i) >= 2 for arm in arms for i in range(arm.num_suites))


def _t_fields(r: dict, i=()) -> dict:
    df = float(r["df"][i])
    return {
        "ci": [float(r["lo"][i]), float(r["hi"][i])],
        "se": float(r["se"][i]),
        "df": None if np.isnan(df) else df,
    }


def _in_unit_range(fields: dict) -> dict:
    """A success rate's interval intersected with [0, 1], where its parameter lies: the t interval
    of a rate near 0 can reach below it, and the intersection covers the true rate whenever the
    interval does (``truncated`` says it happened)."""
    lo, hi = fields["ci"]
    clipped = [max(0.0, lo), min(1.0, hi)]
    return {**fields, "ci": clipped, "truncated": clipped != [lo, hi]}


def _floors(a: Arm, b: Arm) -> tuple[list, list]:
    """Per stratum each arm's :func:`binomial_floor` at the stratum's pooled rate of both arms."""
    fa, fb = [], []
    for i in range(a.num_suites):
        succ = a.successes[i].sum() + b.successes[i].sum()
        roll = a.rollouts[i].sum() + b.rollouts[i].sum()
        fa.append(binomial_floor(succ, roll, a.rollouts[i].sum() / a.num_seeds(i)))
        fb.append(binomial_floor(succ, roll, b.rollouts[i].sum() / b.num_seeds(i)))
    return fa, fb


def arm_summary(arm: Arm, *, n_boot: int = N_BOOT, seed: int = 0, confidence: float = CONFIDENCE) -> dict:
    """Per suite and averaged over suites: success mean ± std over seeds with a CI, rollouts, successes.

    ``ci`` is the seed-level t interval of the mean when every suite has >= 2 training seeds
    (``method: "seed level"``, with ``se`` and ``df``); otherwise the percentile interval of the
    stratified bootstrap (``n_boot`` resamples, ``seed`` seeds its generator; ``method: "rollouts
    only"``). ``avg`` is the mean over suites; its ``std`` is the SD over the units it averages
    (every (suite, training seed) once: ``n_units`` of them, their values in ``per_seed``), its
    interval that of the mean of the suites' means. Its ``rollouts`` are the total. Seed-level
    intervals are intersected with [0, 1] (``truncated``: a rate's interval never leaves it).
    Rollouts only, the interval is Wilson's score interval of the entry's pooled rollouts (where
    the suites differ in rollouts, the average's is the percentile bootstrap of the mean of the
    suites' rates): it does not collapse to a point at 0 or all successes as a bootstrap does.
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
    units = _units(arm)
    same_s = len({x.shape[0] for x in arm.successes}) == 1
    avg = {
        # the mean of the suites' means (computed per seed index where the suites have equal seeds:
        # the same number, and the same float rounding as results format 6 printed)
        "mean": float(
            np.mean(np.mean([arm.seed_success(i) for i in range(arm.num_suites)], axis=0))
            if same_s
            else np.mean([s["mean"] for s in suites])
        ),
        # the SD over the units the average is over (each (stratum, seed) once; 0 for one unit)
        "std": float(units.std(ddof=1)) if units.size > 1 else 0.0,
        "n_units": int(units.size),
        "n_seeds": int(units.size),
        "per_seed": units.tolist(),  # every unit's success (named as per stratum, for the figures)
        "rollouts": sum(s["rollouts"] for s in suites),
        "successes": sum(s["successes"] for s in suites),
    }
    if _seed_level(arm):
        floor = [
            binomial_floor(
                arm.successes[i].sum(), arm.rollouts[i].sum(), arm.rollouts[i].sum() / arm.num_seeds(i)
            )
            for i in range(arm.num_suites)
        ]
        r = seed_level_mean([arm.seed_success(i) for i in range(arm.num_suites)], confidence, floor=floor)
        for entry, ri in zip(suites, r["strata"]):
            entry.update(_in_unit_range(_t_fields(ri)), method=SEED_LEVEL)
        avg.update(_in_unit_range(_t_fields(r["avg"])), method=SEED_LEVEL)
    else:
        _check_bootstrap(n_boot, confidence)
        z = _z(confidence)
        for entry in suites:
            entry.update(
                ci=list(wilson_interval(entry["successes"], entry["rollouts"], z)), method=ROLLOUTS_ONLY
            )
        if len({s["rollouts"] for s in suites}) == 1:  # the pooled rate is the mean of the suites'
            avg.update(ci=list(wilson_interval(avg["successes"], avg["rollouts"], z)), method=ROLLOUTS_ONLY)
        else:
            rng = np.random.default_rng(seed)
            q = [(1 - confidence) / 2, (1 + confidence) / 2]
            reps = [bootstrap_success(arm, i, n_boot, rng) for i in range(arm.num_suites)]
            avg.update(ci=_percentile_interval(np.mean(reps, axis=0), q), method=ROLLOUTS_ONLY)
    return {"suites": suites, "avg": avg, "method": SEED_LEVEL if _seed_level(arm) else ROLLOUTS_ONLY}


def compare_arms(
    a: Arm, b: Arm, *, n_boot: int = N_BOOT, seed: int = 0, confidence: float = CONFIDENCE
) -> dict:
    """Δ = success(a) − success(b) per suite and averaged over suites, with a CI and a p-value.

    Args:
        a, b: the two arms, evaluated on the same suites (strata), in the same order.
        n_boot: bootstrap resamples of the rollouts-only interval (10,000 by default).
        seed: seed of that bootstrap's generator (the result is a pure function of the inputs).
        confidence: coverage of the interval.

    Returns:
        ``{"suites": [per suite], "avg": {...}, "method", "method_text", "confidence", "n_boot",
        "seed"}``, each entry ``{"delta", "ci": [lo, hi], "p", "method", "successes": [a, b],
        "rollouts": [a, b]}``. With >= 2 training seeds per arm in every suite (``method: "seed
        level"``) ``ci`` and ``p`` come from the seed-level t test (entries add ``se`` and ``df``):
        ``p < 1 − confidence`` exactly when ``ci`` excludes 0. Otherwise (``"rollouts only"``)
        ``ci`` is Newcombe's score interval and ``p`` Fisher's exact test on the entry's pooled
        counts, neither with seed-to-seed variance.
    """
    if a.num_suites != b.num_suites:
        raise ValueError(
            f"arms cover {a.num_suites} and {b.num_suites} suites; compare them on the same suites"
        )
    _check_confidence(confidence)
    counts = [
        (
            [int(a.successes[i].sum()), int(b.successes[i].sum())],
            [int(a.rollouts[i].sum()), int(b.rollouts[i].sum())],
        )
        for i in range(a.num_suites)
    ]
    total = ([sum(c[0][k] for c in counts) for k in (0, 1)], [sum(c[1][k] for c in counts) for k in (0, 1)])
    deltas = [float(a.seed_success(i).mean() - b.seed_success(i).mean()) for i in range(a.num_suites)]
    out = []
    if _seed_level(a, b):
        method, text = SEED_LEVEL, _SEED_LEVEL_TEXT
        fa, fb = _floors(a, b)
        r = seed_level_difference(
            [a.seed_success(i) for i in range(a.num_suites)],
            [b.seed_success(i) for i in range(b.num_suites)],
            confidence,
            floor_a=fa,
            floor_b=fb,
        )
        entries = [(d, ri) for d, ri in zip(deltas, r["strata"])] + [(float(np.mean(deltas)), r["avg"])]
        for (d, ri), (succ, roll) in zip(entries, [*counts, total]):
            out.append({"delta": d, **_t_fields(ri), "p": float(ri["p"]), "method": method,
                        "successes": succ, "rollouts": roll})  # fmt: skip
    else:
        method, text = ROLLOUTS_ONLY, _ROLLOUTS_ONLY_TEXT
        _check_bootstrap(n_boot, confidence)
        from tclewm_rl.analysis.inference import newcombe_interval

        cis = [list(newcombe_interval(c[0], r[0], c[1], r[1], confidence)) for c, r in counts]
        equal = all(len({c[1][k] for c in counts}) == 1 for k in (0, 1))
        if equal:  # equal rollouts per suite: the pooled difference is the mean of the suites'
            cis.append(
                list(newcombe_interval(total[0][0], total[1][0], total[0][1], total[1][1], confidence))
            )
        else:
            rng = np.random.default_rng(seed)
            q = [(1 - confidence) / 2, (1 + confidence) / 2]
            reps = [
                bootstrap_success(a, i, n_boot, rng) - bootstrap_success(b, i, n_boot, rng)
                for i in range(a.num_suites)
            ]
            cis.append(_percentile_interval(np.mean(reps, axis=0), q))
        for d, ci, (succ, roll) in zip([*deltas, float(np.mean(deltas))], cis, [*counts, total]):
            p = fisher_exact_p(succ[0], roll[0], succ[1], roll[1])
            # "welch": None tells readers of results format <= 5 that no interval over seeds exists
            out.append({"delta": d, "ci": ci, "p": p, "method": method,
                        "successes": succ, "rollouts": roll, "welch": None})  # fmt: skip
    return {
        "suites": out[:-1],
        "avg": out[-1],
        "method": method,
        "method_text": text,
        "confidence": confidence,
        "n_boot": n_boot,
        "seed": seed,
    }


def welch_interval(a: Sequence[float], b: Sequence[float], confidence: float = CONFIDENCE) -> dict | None:
    """Welch's t interval and test of mean(a) − mean(b) from per-training-seed successes of one
    stratum (None below 2 seeds in either arm): :func:`seed_level_difference` for one stratum.

    Examples:
        >>> w = welch_interval([0.30, 0.34, 0.38], [0.20, 0.22, 0.24])
        >>> round(w["delta"], 3), round(w["df"], 2), w["ci"][0] > 0, w["p"] < 0.05
        (0.12, 2.94, True, True)
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.size < 2 or b.size < 2:
        return None
    r = seed_level_difference([a], [b], confidence)["strata"][0]
    return {"delta": float(r["delta"]), **_t_fields(r), "p": float(r["p"])}


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (NaNs for n = 0).

    Examples:
        >>> lo, hi = wilson_interval(8, 10)
        >>> round(lo, 3), round(hi, 3)
        (0.49, 0.943)
    """
    if n == 0:
        return math.nan, math.nan
    p = successes / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, mid - half), min(1.0, mid + half)
