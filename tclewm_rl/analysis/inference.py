"""What goes beside a setting's one primary result: a distribution-free check, its dependence on
single tasks, what the design could have detected, and the corrections for the other comparisons.

The primary result of a setting is Δ = success(TC-LeWM) − success(Raw LeWM) with the seed-level t
interval and test of :mod:`tclewm_rl.analysis.stats`, named before the result. Beside it:

- :func:`stratified_permutation_p`: the arm labels of the units (training seeds, or (task, seed)
  pipelines) permuted within each stratum, the statistic the same Δ (mean over strata of the arms'
  mean difference). Exact (every split) where there are few, else seeded Monte Carlo. It assumes
  only exchangeable units, not the t model: with 3 against 3 seeds in one stratum there are 20
  splits, so no result can reach p < 0.10 (two-sided).
- :func:`leave_one_out`: Δ and its seed-level p with one task left out at a time (one stratum
  where each stratum is one task, or where the record has no per-task counts): how much of the
  result rests on one task.
- :func:`minimum_detectable_effect`: the smallest true TC gain that the primary test detects in 80 %
  of simulated runs of the same design (the same strata, units and rollouts per unit and task; each
  task's success at the observed pooled rate of the two arms; a training seed's offset with the SD
  the data show beyond binomial noise), found by bisection with common random numbers.
- :func:`holm`: Holm's step-down adjustment of the setting's comparisons, for the exploratory ones.
- :func:`newcombe_interval`: the score (hybrid Wilson) interval of a difference of two proportions
  (Newcombe 1998, method 10), for differences with rollouts only: unlike the rollout bootstrap it
  does not collapse to a point at 0/100 against 0/100.

Examples:
    >>> holm([0.81, 0.023, 0.076])  # the single-task long run's three comparisons
    [0.81, 0.069, 0.152]
    >>> lo, hi = newcombe_interval(0, 100, 0, 100)
    >>> round(100 * lo, 1), round(100 * hi, 1)
    (-3.7, 3.7)
    >>> ya, yb = [np.array([0.41, 0.29, 0.31])], [np.array([0.25, 0.30, 0.31])]
    >>> r = stratified_permutation_p(ya, yb)
    >>> r["exact"], r["splits"], round(r["p"], 2)
    (True, 20, 0.5)
"""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Sequence

import numpy as np

from tclewm_rl.analysis.stats import CONFIDENCE, Arm, binomial_floor, compare_arms, seed_level_difference

__all__ = [
    "MDE_POWER",
    "MDE_REPLICATES",
    "holm",
    "leave_one_out",
    "minimum_detectable_effect",
    "newcombe_interval",
    "primary_result",
    "stratified_permutation_p",
    "unit_successes",
]

MDE_POWER = 0.8
MDE_REPLICATES = 2000
N_PERM = 20_000
EXACT_MAX = 200_000  # enumerate every split up to this many, else Monte Carlo


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values, in the order given (each at most 1).

    The k-th smallest of m p-values is multiplied by (m − k + 1), and the adjusted values are made
    non-decreasing in that order (Holm 1979): rejecting where the adjusted p < α keeps the
    family-wise error at α for any dependence between the tests.
    """
    p = np.asarray(pvalues, dtype=np.float64)
    if p.ndim != 1 or ((p < 0) | (p > 1)).any():
        raise ValueError(f"give a list of p-values in [0, 1]; got {list(pvalues)}")
    m = len(p)
    order = np.argsort(p, kind="stable")
    adj = np.minimum(1.0, np.maximum.accumulate(p[order] * (m - np.arange(m))))
    out = np.empty(m)
    out[order] = adj
    return [round(float(x), 12) for x in out]


def _wilson(c: int, n: int, z: float) -> tuple[float, float]:
    from tclewm_rl.analysis.stats import wilson_interval

    return wilson_interval(c, n, z)


def newcombe_interval(
    successes_a: int, n_a: int, successes_b: int, n_b: int, confidence: float = CONFIDENCE
) -> tuple[float, float]:
    """Newcombe's score interval of p_a − p_b from two binomial counts (method 10, 1998).

    With Wilson intervals [l_a, u_a] and [l_b, u_b] of each proportion and d = p̂_a − p̂_b, the
    interval is [d − √((p̂_a − l_a)² + (u_b − p̂_b)²), d + √((u_a − p̂_a)² + (p̂_b − l_b)²)]: it
    stays inside [−1, 1], and at 0/n against 0/n it is ±(the Wilson upper bound), not a point.
    It speaks about these rollouts only (no training-seed variance).
    """
    from scipy.stats import norm

    for c, n in ((successes_a, n_a), (successes_b, n_b)):
        if not (0 <= c <= n and n >= 1):
            raise ValueError(f"need 0 <= successes <= rollouts and rollouts >= 1; got {c} of {n}")
    z = float(norm.ppf((1 + confidence) / 2))
    pa, pb = successes_a / n_a, successes_b / n_b
    la, ua = _wilson(successes_a, n_a, z)
    lb, ub = _wilson(successes_b, n_b, z)
    d = pa - pb
    return d - math.sqrt((pa - la) ** 2 + (ub - pb) ** 2), d + math.sqrt((ua - pa) ** 2 + (pb - lb) ** 2)


def unit_successes(arm: Arm) -> list[np.ndarray]:
    """Per stratum the [S] pooled success of each unit (training seed) of ``arm``."""
    return [arm.seed_success(i) for i in range(arm.num_suites)]


def _check_units(ya: Sequence, yb: Sequence) -> tuple[list[np.ndarray], list[np.ndarray]]:
    ya = [np.asarray(y, dtype=np.float64) for y in ya]
    yb = [np.asarray(y, dtype=np.float64) for y in yb]
    if len(ya) != len(yb) or not ya:
        raise ValueError(f"give the same number of strata for both arms (>= 1); got {len(ya)} and {len(yb)}")
    if any(y.ndim != 1 or y.size < 1 for y in [*ya, *yb]):
        raise ValueError("each stratum needs a 1-D array of >= 1 unit successes per arm")
    return ya, yb


def stratified_permutation_p(
    ya: Sequence, yb: Sequence, *, n_perm: int = N_PERM, seed: int = 0, exact_max: int = EXACT_MAX
) -> dict:
    """Two-sided permutation p of Δ = mean_h (mean(ya_h) − mean(yb_h)) = 0, labels permuted within strata.

    Args:
        ya, yb: per stratum the unit successes of each arm (``[S_a,h]``, ``[S_b,h]``).
        n_perm: Monte Carlo permutations where the splits are more than ``exact_max``.
        seed: seeds the Monte Carlo draw (the result is a pure function of the inputs).

    Returns:
        ``{"p", "exact", "splits" (every split's count, the observed one included), "n_perm"
        (permutations drawn; None when exact), "min_p" (the smallest p this design can give)}``.
        Exact: the share of splits whose |Δ| is at least the observed one. Monte Carlo:
        (1 + #{|Δ*| >= |Δ|}) / (1 + n_perm), which never gives 0.
    """
    ya, yb = _check_units(ya, yb)
    H = len(ya)
    obs = abs(float(np.mean([a.mean() - b.mean() for a, b in zip(ya, yb)])))
    tol = 1e-12 * max(1.0, obs)
    sizes = [math.comb(a.size + b.size, a.size) for a, b in zip(ya, yb)]
    total = math.prod(sizes)
    if total <= exact_max:
        total_d = np.zeros(1)
        for a, b in zip(ya, yb):
            y = np.concatenate([a, b])
            Sa, Sb = a.size, b.size
            w = np.full((math.comb(Sa + Sb, Sa), Sa + Sb), -1.0 / Sb)
            for j, s in enumerate(itertools.combinations(range(Sa + Sb), Sa)):
                w[j, list(s)] = 1.0 / Sa
            dh = w @ y / H  # this stratum's share of Δ under every split
            total_d = (total_d[:, None] + dh[None, :]).ravel()
        hits = np.abs(total_d) >= obs - tol
        # the smallest attainable p: the share of splits tied with the most extreme one
        extreme = np.abs(total_d).max()
        min_p = float((np.abs(total_d) >= extreme - 1e-12 * max(1.0, extreme)).mean())
        return {"p": float(hits.mean()), "exact": True, "splits": total, "n_perm": None, "min_p": min_p}
    if n_perm < 100:
        raise ValueError(f"{n_perm=} is too few for a Monte Carlo permutation p; use >= 100")
    rng = np.random.default_rng(seed)
    d = np.zeros(n_perm)
    for a, b in zip(ya, yb):
        y = np.concatenate([a, b])
        perm = rng.permuted(np.broadcast_to(y, (n_perm, y.size)), axis=1)
        d += (perm[:, : a.size].mean(1) - perm[:, a.size :].mean(1)) / H
    hits = int((np.abs(d) >= obs - tol).sum())
    return {"p": (1 + hits) / (1 + n_perm), "exact": False, "splits": total, "n_perm": n_perm,
            "min_p": 1 / (1 + n_perm)}  # fmt: skip


def _drop(arm: Arm, stratum: int, task: int | None) -> Arm:
    """``arm`` without one stratum (``task`` None) or without one task column of one stratum."""
    succ, roll = list(arm.successes), list(arm.rollouts)
    if task is None:
        del succ[stratum], roll[stratum]
    else:
        succ[stratum] = np.delete(succ[stratum], task, axis=1)
        roll[stratum] = np.delete(roll[stratum], task, axis=1)
    return Arm(tuple(succ), tuple(roll))


def leave_one_out(a: Arm, b: Arm, names: Sequence[str] | None = None) -> dict | None:
    """Δ(a − b) on average and its seed-level p with one task left out at a time.

    A task is a task column of a stratum where strata hold several (per-task counts), else a whole
    stratum (the single-task setting, where each stratum is one task; or a record with pooled
    counts only, where the unit left out is a suite). None where there is only one of either.

    Returns ``{"unit": "task" | "stratum", "left_out": [names], "delta": [...], "p": [...],
    "range": [min Δ, max Δ], "max_p": ...}``.
    """
    if a.num_suites != b.num_suites:
        raise ValueError(f"arms cover {a.num_suites} and {b.num_suites} strata; use the same strata")
    H = a.num_suites
    K = [a.successes[h].shape[1] for h in range(H)]
    names = list(names) if names is not None else [f"stratum {h}" for h in range(H)]
    if all(k > 1 for k in K):
        unit = "task"
        cases = [(h, k, f"{names[h]} task {k}") for h in range(H) for k in range(K[h])]
    elif H > 1:
        unit = "stratum"
        cases = [(h, None, names[h]) for h in range(H)]
    else:
        return None
    deltas, ps = [], []
    for h, k, _ in cases:
        d = compare_arms(_drop(a, h, k), _drop(b, h, k))["avg"]
        deltas.append(d["delta"])
        ps.append(d["p"])
    return {"unit": unit, "left_out": [c[2] for c in cases], "delta": deltas, "p": ps,
            "range": [min(deltas), max(deltas)], "max_p": max(ps)}  # fmt: skip


# ----------------------------------------------------------------------------------------------
# The minimum detectable effect of a design, by simulation
# ----------------------------------------------------------------------------------------------
def _excess_seed_sd(a: Arm, b: Arm) -> float:
    """The seed-to-seed SD beyond binomial noise that the data show, pooled over arms and strata:
    √max(0, mean over (arm, stratum) of s² − p(1 − p)/n), s² the sample variance of the unit
    successes and n a unit's rollouts; 0 where the units agree within their rollouts' noise."""
    ex = []
    for arm in (a, b):
        for h in range(arm.num_suites):
            y = arm.seed_success(h)
            if y.size < 2:
                continue
            n = arm.rollouts[h].sum(1).mean()
            p = arm.successes[h].sum() / arm.rollouts[h].sum()
            ex.append(y.var(ddof=1) - p * (1 - p) / n)
    return float(math.sqrt(max(0.0, float(np.mean(ex))))) if ex else 0.0


def minimum_detectable_effect(
    a: Arm,
    b: Arm,
    *,
    power: float = MDE_POWER,
    replicates: int = MDE_REPLICATES,
    confidence: float = CONFIDENCE,
    seed: int = 0,
    seed_sd: float | None = None,
    tol: float = 0.0025,
) -> dict:
    """The smallest true gain of ``a`` over ``b`` that the primary test finds with ``power``.

    The design is the observed one: per stratum the same units per arm and rollouts per (unit,
    task). Under the null each task's rate is the pooled rate of both arms on it; a unit adds one
    offset u ~ N(0, ``seed_sd``) to all of its tasks (default: :func:`_excess_seed_sd` of the data),
    arm a adds the effect δ, the rate is clipped to [0, 1] and every rollout is a draw. The test is
    the seed-level t test of :func:`tclewm_rl.analysis.stats.compare_arms` on the average (each
    arm's unit variance floored at its rollouts' binomial variance); a replicate detects δ when it
    rejects at 1 − ``confidence`` with Δ̂ > 0. The same random numbers serve every δ, so the power
    is monotone in δ and a bisection finds the smallest δ with power >= ``power`` (to ``tol``).

    Returns ``{"mde", "power", "replicates", "seed_sd", "power_at_mde", "reachable"}`` (δ as a
    fraction; ``reachable`` False, and ``mde`` None, where even δ up to 1 − the largest rate
    does not reach the power).
    """
    if not 0 < power < 1:
        raise ValueError(f"{power=} must be in (0, 1)")
    if replicates < 50:
        raise ValueError(f"{replicates=} is too few for a power estimate; use >= 50")
    if a.num_suites != b.num_suites:
        raise ValueError(f"arms cover {a.num_suites} and {b.num_suites} strata; use the same strata")
    if any(arm.num_seeds(h) < 2 for arm in (a, b) for h in range(arm.num_suites)):
        raise ValueError("the minimum detectable effect is that of the seed-level test: >= 2 units per arm")
    sd = _excess_seed_sd(a, b) if seed_sd is None else float(seed_sd)
    rng = np.random.default_rng(seed)
    H = a.num_suites
    strata = []  # per stratum: rates [K], per arm (uniforms [R, S, K, nmax], mask, offsets [R, S, 1])
    for h in range(H):
        pooled = (a.successes[h].sum(0) + b.successes[h].sum(0)) / (
            a.rollouts[h].sum(0) + b.rollouts[h].sum(0)
        )
        arms = []
        for arm in (a, b):
            n = arm.rollouts[h]  # [S, K]
            nmax = int(n.max())
            u = rng.random((replicates, *n.shape, nmax), dtype=np.float32)
            mask = np.arange(nmax) < n[..., None]  # [S, K, nmax]
            off = rng.normal(0.0, sd, size=(replicates, n.shape[0], 1)) if sd > 0 else np.zeros((1, 1, 1))
            arms.append((u, mask, off, n))
        strata.append((pooled, arms))

    def detect(delta: float) -> float:
        ya, yb, fa, fb = [], [], [], []
        for pooled, arms in strata:
            counts = []
            for j, (u, mask, off, _n) in enumerate(arms):
                p = np.clip(pooled + off + (delta if j == 0 else 0.0), 0.0, 1.0)  # [R, S, K]
                c = ((u < p[..., None].astype(np.float32)) & mask).sum(-1)  # [R, S, K]
                counts.append(c)
            (ca, (_, _, _, na)), (cb, (_, _, _, nb)) = zip(counts, arms)
            ya.append(ca.sum(-1) / na.sum(-1))
            yb.append(cb.sum(-1) / nb.sum(-1))
            succ = ca.sum((1, 2)) + cb.sum((1, 2))
            roll = na.sum() + nb.sum()
            fa.append(binomial_floor(succ, roll, na.sum() / na.shape[0]))
            fb.append(binomial_floor(succ, roll, nb.sum() / nb.shape[0]))
        r = seed_level_difference(ya, yb, confidence, floor_a=fa, floor_b=fb)["avg"]
        return float(((r["p"] < 1 - confidence) & (r["delta"] > 0)).mean())

    top = 1.0 - max(float(p.max()) for p, _ in strata)
    if top <= 0 or detect(top) < power:
        return {"mde": None, "power": power, "replicates": replicates, "seed_sd": sd,
                "power_at_mde": None, "reachable": False}  # fmt: skip
    lo, hi = 0.0, top
    while hi - lo > tol:
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if detect(mid) >= power else (mid, hi)
    return {"mde": hi, "power": power, "replicates": replicates, "seed_sd": sd,
            "power_at_mde": detect(hi), "reachable": True}  # fmt: skip


def primary_result(
    a: Arm,
    b: Arm,
    names: Sequence[str] | None = None,
    *,
    replicates: int = MDE_REPLICATES,
    n_perm: int = N_PERM,
    seed: int = 0,
) -> dict:
    """Everything reported beside a setting's primary Δ(a − b): the seed-level result on average
    (:func:`~tclewm_rl.analysis.stats.compare_arms`), the stratified permutation p, the
    leave-one-out range (None where nothing can be left out) and the minimum detectable effect.

    A pure function of the counts and options, so it is remembered per input in this process: the
    README and docs/results.md render the same record more than once."""
    key = (
        tuple(
            (c.tobytes(), c.shape, n.tobytes()) for arm in (a, b) for c, n in zip(arm.successes, arm.rollouts)
        ),
        tuple(names) if names is not None else None,
        replicates,
        n_perm,
        seed,
    )
    if key not in _PRIMARY_CACHE:
        _PRIMARY_CACHE[key] = _primary_result(a, b, names, replicates=replicates, n_perm=n_perm, seed=seed)
    return copy.deepcopy(_PRIMARY_CACHE[key])


_PRIMARY_CACHE: dict = {}


def _primary_result(a: Arm, b: Arm, names, *, replicates: int, n_perm: int, seed: int) -> dict:
    d = compare_arms(a, b)["avg"]
    return {
        **d,
        "permutation": stratified_permutation_p(
            unit_successes(a), unit_successes(b), n_perm=n_perm, seed=seed
        ),
        "leave_one_out": leave_one_out(a, b, names),
        "mde": minimum_detectable_effect(a, b, replicates=replicates, seed=seed),
    }
