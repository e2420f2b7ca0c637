"""Size and coverage of the success statistics on simulated clustered evaluations.

The simulation is the issue's design, vectorised over replicates: H strata (suites) x K tasks,
S training seeds per arm, ``rollouts_per_task`` rollouts per (task, seed). Task k of stratum h has
a base success rate ``base[h] + task_spread · (2k / (K − 1) − 1)``; each training seed adds one
offset u ~ N(0, seed_sd) to all of its tasks (a seed's encoder is better or worse everywhere),
arm a adds ``effect``; the rate is clipped to [0, 1] and every rollout is a Bernoulli draw. The
true success of an arm is the expectation over seeds, mean_k E[clip(rate_k + u)], in closed form,
so the true difference is exact even where clipping bites.

Methods compared (:func:`evaluate_methods`): the seed-level t test of
:mod:`tclewm_rl.analysis.stats` (``seed_t``: each arm's seed variance floored at the rollouts'
binomial variance, the chosen one) and the same without the floor (``seed_t_plain``: plain
Welch–Satterthwaite); a quasi-binomial model (``quasi_binomial``: group proportions, Pearson
dispersion over seeds, t with n_seeds − 2 df per stratum; with equal rollouts per seed it is the
moment form of a beta-binomial); a seed-level percentile bootstrap with its p from the same
resamples (``seed_boot``, test inversion); a permutation of training seeds stratified by stratum
(``permutation``, the average only: within one stratum 3 against 3 seeds give 20 splits, so
p >= 0.10); and the methods of results format 5: Fisher's exact test on pooled rollouts
(``fisher``), the two-stage stratified bootstrap (``boot2``, its CI; its "test" is the CI excluding
0) and Welch's interval with seed i of every stratum paired for the average (``welch_paired``).

The study (4,000 replicates per point; the table is in the README) chose ``seed_t``: of the
methods with a per-suite test, it alone kept its size at or below 5 % and its coverage at or above
95 % at every point, unequal seed spreads between the arms included; see
:mod:`tclewm_rl.analysis.stats` for the figures and the reasons against the others. That study was
of the suite-wise design; :data:`DESIGNS` holds all three that the results use (suite-wise,
single-task, planning), and :func:`design_table` runs any of them
(``benchmarks/stats_calibration.py --design all``).

Examples:
    >>> rng = np.random.default_rng(0)
    >>> sim = simulate(rng, 4, base=(0.3, 0.6), effect=0.0, seed_sd=0.05)
    >>> sim["a"][0].shape, sim["truth"]["avg"]
    ((4, 3, 10), 0.0)
    >>> res = evaluate_methods(sim, rng, methods=("seed_t", "fisher"))
    >>> sorted(res["seed_t"]), res["seed_t"]["avg"]["reject"].shape
    (['avg', 'strata'], (4,))
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np

from tclewm_rl.analysis.stats import (
    CONFIDENCE,
    binomial_floor,
    fisher_exact_p_batch,
    seed_level_difference,
    t_inference,
)

__all__ = [
    "CHOSEN",
    "DESIGNS",
    "METHODS",
    "calibration_table",
    "design_table",
    "evaluate_methods",
    "simulate",
    "true_success",
]

CHOSEN = "seed_t"
METHODS = {
    "seed_t": "seed-level t, binomial floor (chosen)",
    "seed_t_plain": "seed-level t, no floor",
    "quasi_binomial": "quasi-binomial (Pearson dispersion over seeds)",
    "seed_boot": "seed bootstrap, p by inversion",
    "permutation": "permutation of seeds within strata",
    "fisher": "today: Fisher exact, pooled rollouts",
    "boot2": "today: two-stage stratified bootstrap",
    "welch_paired": "today: Welch, average pairs seed i",
}


# The three designs this project's results use, each as it ran (the strata, units and rollouts of
# its committed record, base rates near what its arms scored): the method must hold its size and
# coverage in every one of them, not only in the suite-wise design it was chosen on.
DESIGNS = {
    "suite": {
        "what": "suite-wise BC (the decisive comparison): 2 suites x 10 tasks, 3 seeds per arm, 20 "
        "rollouts per (task, seed)",
        "base": (0.3, 0.6), "seeds": 3, "tasks": 10, "rollouts_per_task": 20, "task_spread": 0.2,
        "seed_sds": (0.0, 0.05, 0.10), "effects": (0.0, 0.10),
    },
    "single-task": {
        "what": "single-task BC (the long run): 10 tasks, each its own stratum with 2 (task, seed) "
        "units per arm, 50 rollouts each, rates near the run's (2-29 %)",
        "base": (0.10, 0.04, 0.02, 0.09, 0.04, 0.02, 0.10, 0.29, 0.12, 0.04), "seeds": 2, "tasks": 1,
        "rollouts_per_task": 50, "task_spread": 0.0, "seed_sds": (0.0, 0.02, 0.05), "effects": (0.0, 0.05),
    },
    "planning": {
        "what": "planning (the spatial run, one k): 1 group x 10 tasks, 3 seeds per arm, 20 pairs "
        "per (task, seed), rates near the run's (5-20 %)",
        "base": (0.15,), "seeds": 3, "tasks": 10, "rollouts_per_task": 20, "task_spread": 0.1,
        "seed_sds": (0.0, 0.02, 0.05), "effects": (0.0, 0.10),
    },
}  # fmt: skip


def _clip_mean(m: np.ndarray, sd: float) -> np.ndarray:
    """E[clip(m + u, 0, 1)] for u ~ N(0, sd)."""
    m = np.asarray(m, dtype=np.float64)
    if sd == 0:
        return np.clip(m, 0.0, 1.0)
    from scipy.stats import norm

    def excess(c):  # E[max(m + u − c, 0)]
        z = (m - c) / sd
        return (m - c) * norm.cdf(z) + sd * norm.pdf(z)

    return excess(0.0) - excess(1.0)


def _task_rates(base: float, tasks: int, spread: float) -> np.ndarray:
    return base + spread * (np.linspace(-1.0, 1.0, tasks) if tasks > 1 else np.zeros(1))


def true_success(
    base: float, effect: float, seed_sd: float, tasks: int = 10, task_spread: float = 0.2
) -> float:
    """The expected success of an arm of the simulation (over training seeds and rollouts)."""
    return float(_clip_mean(_task_rates(base, tasks, task_spread) + effect, seed_sd).mean())


def simulate(
    rng: np.random.Generator,
    replicates: int,
    *,
    base: Sequence[float] = (0.3, 0.6),
    effect: float = 0.0,
    seed_sd: float = 0.05,
    seeds: int = 3,
    tasks: int = 10,
    rollouts_per_task: int = 20,
    task_spread: float = 0.2,
    seed_sd_b: float | None = None,
) -> dict:
    """``replicates`` simulated evaluations of two arms (a = b + ``effect``) on ``len(base)`` strata.

    ``seed_sd_b``: arm b's seed SD where it differs from arm a's ``seed_sd`` (unequal spread, e.g.
    one method's seeds disagree more than the other's); the true Δ then includes the clipping's
    effect on each arm's mean.

    Returns ``{"a": [per stratum [R, S, K] successes], "b": ..., "n": rollouts_per_task,
    "truth": {"strata": [true Δ per stratum], "avg": true Δ}}``.
    """
    if replicates < 1 or seeds < 1 or tasks < 1 or rollouts_per_task < 1 or not len(base):
        raise ValueError(
            f"need replicates, seeds, tasks, rollouts_per_task >= 1 and >= 1 stratum; got {replicates=} "
            f"{seeds=} {tasks=} {rollouts_per_task=} base={list(base)}"
        )
    sd_b = seed_sd if seed_sd_b is None else seed_sd_b
    if seed_sd < 0 or sd_b < 0:
        raise ValueError(f"seed SDs must be >= 0; got {seed_sd=}, {seed_sd_b=}")
    out: dict = {"a": [], "b": [], "n": rollouts_per_task, "truth": {"strata": []}}
    for b0 in base:
        rates = _task_rates(b0, tasks, task_spread)  # [K]
        for arm, eff, sd in (("a", effect, seed_sd), ("b", 0.0, sd_b)):
            u = rng.normal(0.0, sd, size=(replicates, seeds, 1)) if sd > 0 else 0.0
            p = np.clip(rates + eff + u, 0.0, 1.0) * np.ones((replicates, seeds, tasks))
            out[arm].append(rng.binomial(rollouts_per_task, p))
        out["truth"]["strata"].append(
            true_success(b0, effect, seed_sd, tasks, task_spread)
            - true_success(b0, 0.0, seed_sd, tasks, task_spread)
        )
    out["truth"]["avg"] = float(np.mean(out["truth"]["strata"]))
    return out


# ----------------------------------------------------------------------------------------------
# The candidate methods, each returning per stratum and for the average (lo, hi, p) over replicates
# ----------------------------------------------------------------------------------------------
def _seed_means(c: np.ndarray, n: int) -> np.ndarray:
    return c.sum(-1) / (n * c.shape[-1])  # [R, S]: each seed's pooled success


def _from_t(r: dict) -> tuple:
    return r["lo"], r["hi"], r["p"]


def _floors(sim) -> tuple[list, list]:
    """Per stratum the binomial variance floor of each arm's seeds (:func:`binomial_floor`)."""
    n = sim["n"]
    fa, fb = [], []
    for ca, cb in zip(sim["a"], sim["b"]):
        succ = ca.sum((1, 2)) + cb.sum((1, 2))
        roll = n * (ca[0].size + cb[0].size)
        fa.append(binomial_floor(succ, roll, n * ca.shape[-1]))
        fb.append(binomial_floor(succ, roll, n * cb.shape[-1]))
    return fa, fb


def _seed_t(sim, confidence, floor: bool = False):
    n = sim["n"]
    ya = [_seed_means(c, n) for c in sim["a"]]
    yb = [_seed_means(c, n) for c in sim["b"]]
    fa, fb = _floors(sim) if floor else (None, None)
    r = seed_level_difference(ya, yb, confidence, floor_a=fa, floor_b=fb)
    return [_from_t(s) for s in r["strata"]], _from_t(r["avg"])


def _quasi_binomial(sim, confidence):
    n = sim["n"]
    H = len(sim["a"])
    strata, comps, dofs, deltas = [], [], [], []
    for ca, cb in zip(sim["a"], sim["b"]):
        npr = n * ca.shape[-1]
        ya, yb = ca.sum(-1), cb.sum(-1)  # [R, S] successes per seed
        Sa, Sb = ya.shape[-1], yb.shape[-1]
        pa, pb = ya.sum(-1) / (Sa * npr), yb.sum(-1) / (Sb * npr)
        x2 = 0.0
        for y, p in ((ya, pa), (yb, pb)):
            w = npr * p * (1 - p)
            with np.errstate(divide="ignore", invalid="ignore"):
                x2 = x2 + np.where(
                    w > 0, ((y - npr * p[:, None]) ** 2).sum(-1) / np.where(w > 0, w, 1.0), 0.0
                )
        dof = Sa + Sb - 2
        phi = x2 / dof
        v = phi * (pa * (1 - pa) / (Sa * npr) + pb * (1 - pb) / (Sb * npr))
        d = pa - pb
        strata.append(_from_t(t_inference(d, v[:, None], [dof], confidence)))
        comps.append(v / H**2)
        dofs.append(dof)
        deltas.append(d)
    d = np.mean(deltas, axis=0)
    return strata, _from_t(t_inference(d, np.stack(comps, -1), dofs, confidence))


def _boot_p(reps: np.ndarray) -> np.ndarray:
    """p of the percentile interval's test inversion: 2 min(P*(Δ* <= 0), P*(Δ* >= 0)), at most 1."""
    return np.minimum(1.0, 2 * np.minimum((reps <= 0).mean(-1), (reps >= 0).mean(-1)))


def _percentile(reps: np.ndarray, confidence: float) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.quantile(reps, [(1 - confidence) / 2, (1 + confidence) / 2], axis=-1)
    return lo, hi


def _seed_boot(sim, confidence, rng, n_boot):
    n = sim["n"]
    per = []
    for ca, cb in zip(sim["a"], sim["b"]):
        d = 0.0
        for c, sign in ((ca, 1), (cb, -1)):
            y = _seed_means(c, n)  # [R, S]
            R, S = y.shape
            idx = rng.integers(0, S, size=(R, n_boot, S))
            d = d + sign * np.take_along_axis(y[:, None, :], idx, -1).mean(-1)  # [R, B]
        per.append(d)
    out = [(*_percentile(r, confidence), _boot_p(r)) for r in per]
    avg = np.mean(per, axis=0)
    return out, (*_percentile(avg, confidence), _boot_p(avg))


def _seed_total_cdf(c: np.ndarray, n: int) -> np.ndarray:
    """[R, S, K·n + 1] CDF of Σ_k Binomial(n, c_k / n): one seed's successes with its rollouts
    resampled within every task (the exact convolution of the tasks' binomials)."""
    from scipy.stats import binom

    R, S, K = c.shape
    kernel = binom.pmf(np.arange(n + 1)[None, :], n, np.arange(n + 1)[:, None] / n)  # [c, x]
    pmf = np.zeros((R, S, K * n + 1))
    pmf[..., 0] = 1.0
    for k in range(K):
        ker = kernel[c[..., k]]  # [R, S, n + 1]
        new = np.zeros_like(pmf)
        for x in range(n + 1):
            new[..., x : x + k * n + 1] += pmf[..., : k * n + 1] * ker[..., x : x + 1]
        pmf = new
    return np.cumsum(pmf, -1)


def _boot2(sim, confidence, rng, n_boot):
    """The stratified two-stage bootstrap of results format 5 (training seeds resampled within the
    arm, then rollouts within every (task, resampled seed)), drawn exactly but without a binomial per
    task: each picked seed's resampled total comes from the CDF of its tasks' summed binomials."""
    n = sim["n"]
    per = []
    for ca, cb in zip(sim["a"], sim["b"]):
        d = 0.0
        for c, sign in ((ca, 1), (cb, -1)):
            R, S, K = c.shape
            cdf = _seed_total_cdf(c, n)  # [R, S, T]
            T = cdf.shape[-1]
            # one sorted array of every (replicate, seed) CDF, offset by 2 per row: a search per draw
            flat = (cdf + 2.0 * np.arange(R * S).reshape(R, S, 1)).ravel()
            idx = rng.integers(0, S, size=(R, n_boot, S))  # resample training seeds within the arm
            row = np.arange(R)[:, None, None] * S + idx
            u = rng.random((R, n_boot, S)) * (1 - 1e-12)
            pos = np.searchsorted(flat, u + 2.0 * row, side="right")  # first x with CDF > u
            total = pos - row * T  # [R, B, S] resampled successes of each picked seed
            d = d + sign * total.mean(-1) / (K * n)
        per.append(d)
    out = [(*_percentile(r, confidence), _boot_p(r)) for r in per]
    avg = np.mean(per, axis=0)
    return out, (*_percentile(avg, confidence), _boot_p(avg))


def _fisher(sim):
    n = sim["n"]
    strata, tot_a, tot_b, na = [], 0, 0, 0
    for ca, cb in zip(sim["a"], sim["b"]):
        N = n * ca.shape[1] * ca.shape[2]
        if cb.shape[1] * cb.shape[2] * n != N:
            raise ValueError("the pooled Fisher test here needs equal rollouts per arm")
        sa, sb = ca.sum((1, 2)), cb.sum((1, 2))
        strata.append((None, None, fisher_exact_p_batch(sa, N, sb, N)))
        tot_a, tot_b, na = tot_a + sa, tot_b + sb, na + N
    return strata, (None, None, fisher_exact_p_batch(tot_a, na, tot_b, na))


def _welch_paired(sim, confidence):
    """Today's Welch: per stratum over seeds; the average over per-seed-index means across strata."""
    n = sim["n"]
    ya = [_seed_means(c, n) for c in sim["a"]]
    yb = [_seed_means(c, n) for c in sim["b"]]
    r = seed_level_difference(ya, yb, confidence)
    strata = [(s["lo"], s["hi"], None) for s in r["strata"]]
    pa, pb = np.mean(ya, axis=0), np.mean(yb, axis=0)  # [R, S]: seed i of every stratum paired
    avg = seed_level_difference([pa], [pb], confidence)["avg"]
    return strata, (avg["lo"], avg["hi"], None)


def _permutation(sim, truth, max_splits: int = 10_000):
    """Exact stratified permutation test of the average (every split of each stratum's seeds).

    Returns the p at Δ = 0 and the p at Δ = truth (arm a shifted by each stratum's true Δ): the
    inverted interval covers the truth exactly when the latter is >= alpha.
    """
    n = sim["n"]
    ya = [_seed_means(c, n) for c in sim["a"]]
    yb = [_seed_means(c, n) for c in sim["b"]]
    weights = []
    for a, b in zip(ya, yb):
        Sa, Sb = a.shape[-1], b.shape[-1]
        splits = list(itertools.combinations(range(Sa + Sb), Sa))
        w = np.full((len(splits), Sa + Sb), -1.0 / Sb)
        for j, s in enumerate(splits):
            w[j, list(s)] = 1.0 / Sa
        weights.append(w)  # [P_h, Sa + Sb]; row 0 is the observed labelling
    if math.prod(len(w) for w in weights) > max_splits:
        return None
    H = len(ya)

    def p_at(shift):
        total = np.zeros((ya[0].shape[0], 1))  # [R, splits so far]
        for h, (a, b, w) in enumerate(zip(ya, yb, weights)):
            y = np.concatenate([a - shift[h], b], -1)  # [R, Sa + Sb]
            dh = y @ w.T / H  # [R, P_h]: this stratum's share of the average under every split
            total = (total[:, :, None] + dh[:, None, :]).reshape(total.shape[0], -1)
        obs = np.abs(total[:, :1])  # the identity split is first in every stratum, so first overall
        return (np.abs(total) >= obs - 1e-12).mean(-1)

    return p_at([0.0] * H), p_at(truth["strata"])


def evaluate_methods(
    sim: dict,
    rng: np.random.Generator,
    *,
    methods: Sequence[str] = tuple(METHODS),
    confidence: float = CONFIDENCE,
    n_boot: int = 1000,
) -> dict[str, dict]:
    """For every method: per stratum and for the average, per replicate ``reject`` (p < alpha, or
    for CI-only methods the CI excludes 0), ``cover`` (the CI holds the true Δ) and ``half`` (half
    the CI's width; NaN without a CI). The permutation test reports the average only."""
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; choose from {list(METHODS)}")
    alpha = 1 - confidence
    truth = sim["truth"]
    res: dict[str, dict] = {}
    for m in methods:
        if m == "permutation":
            got = _permutation(sim, truth)
            if got is not None:
                p0, pt = got
                res[m] = {"strata": [], "avg": {"reject": p0 < alpha, "cover": pt >= alpha,
                                                "half": np.full(p0.shape, np.nan)}}  # fmt: skip
            continue
        if m == "seed_t":
            strata, avg = _seed_t(sim, confidence, floor=True)
        elif m == "seed_t_plain":
            strata, avg = _seed_t(sim, confidence, floor=False)
        elif m == "quasi_binomial":
            strata, avg = _quasi_binomial(sim, confidence)
        elif m == "seed_boot":
            strata, avg = _seed_boot(sim, confidence, rng, n_boot)
        elif m == "boot2":
            strata, avg = _boot2(sim, confidence, rng, n_boot)
        elif m == "fisher":
            strata, avg = _fisher(sim)
        else:
            strata, avg = _welch_paired(sim, confidence)

        def score(lo, hi, p, t):
            if lo is None:
                return {
                    "reject": p < alpha,
                    "cover": np.full(p.shape, np.nan),
                    "half": np.full(p.shape, np.nan),
                }
            rej = (lo > 0) | (hi < 0) if p is None else p < alpha
            return {"reject": rej, "cover": (lo <= t) & (t <= hi), "half": (hi - lo) / 2}

        res[m] = {
            "strata": [score(*s, t) for s, t in zip(strata, truth["strata"])],
            "avg": score(*avg, truth["avg"]),
        }
    return res


def calibration_table(
    *,
    replicates: int = 2000,
    seed_sds: Sequence[float] = (0.0, 0.05, 0.10),
    effects: Sequence[float] = (0.0, 0.10),
    base: Sequence[float] = (0.3, 0.6),
    seeds: int = 3,
    tasks: int = 10,
    rollouts_per_task: int = 20,
    methods: Sequence[str] = tuple(METHODS),
    n_boot: int = 1000,
    confidence: float = CONFIDENCE,
    seed: int = 0,
    seed_sd_b: float | None = None,
    task_spread: float = 0.2,
) -> list[dict]:
    """One row per (method, seed SD, effect): rejection rate, coverage and mean CI half-width per
    stratum and for the average, over ``replicates`` simulated evaluations (seeded: reproducible)."""
    rows = []
    for sd in seed_sds:
        for eff in effects:
            rng = np.random.default_rng([seed, round(1000 * sd), round(1000 * eff)])
            sim = simulate(rng, replicates, base=base, effect=eff, seed_sd=sd, seeds=seeds, tasks=tasks,
                           rollouts_per_task=rollouts_per_task, seed_sd_b=seed_sd_b,
                           task_spread=task_spread)  # fmt: skip
            res = evaluate_methods(sim, rng, methods=methods, confidence=confidence, n_boot=n_boot)
            for m, r in res.items():
                cols = [*(f"stratum{h}" for h in range(len(r["strata"]))), "avg"]
                entries = [*r["strata"], r["avg"]]
                rows.append(
                    {
                        "method": m,
                        "seed_sd": sd,
                        "seed_sd_b": sd if seed_sd_b is None else seed_sd_b,
                        "effect": eff,
                        "truth": {"avg": sim["truth"]["avg"], "strata": sim["truth"]["strata"]},
                        "replicates": replicates,
                        **{
                            c: {
                                k: float(np.nanmean(e[k])) if np.isfinite(e[k]).any() else None
                                for k in ("reject", "cover", "half")
                            }
                            for c, e in zip(cols, entries)
                        },  # fmt: skip
                    }
                )
    return rows


def design_table(
    design: str, *, replicates: int = 2000, methods: Sequence[str] = tuple(METHODS), **kw
) -> list[dict]:
    """:func:`calibration_table` of one of :data:`DESIGNS` (its strata, units, rollouts, rates,
    seed SDs and effects); ``kw`` overrides any of them. Each row names its ``design``."""
    if design not in DESIGNS:
        raise ValueError(f"unknown design {design!r}; choose from {list(DESIGNS)}")
    d = {k: v for k, v in DESIGNS[design].items() if k != "what"}
    d.update(kw)
    rows = calibration_table(replicates=replicates, methods=methods, **d)
    return [{**r, "design": design} for r in rows]
