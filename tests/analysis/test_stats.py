"""Success statistics: the seed-level t test against scipy and by hand, the interval it inverts, its
size and coverage on clustered simulations (against pooled Fisher), and the rollouts-only path."""

import importlib.util
import itertools
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tclewm_rl.analysis.stats import (
    Arm,
    arm_summary,
    binomial_floor,
    bootstrap_success,
    compare_arms,
    fisher_exact_p,
    fisher_exact_p_batch,
    seed_level_difference,
    t_inference,
    welch_interval,
)
from tclewm_rl.analysis.stats_calibration import evaluate_methods, simulate, true_success

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "stats_calibration.py"


def _arm(successes, rollouts):
    return Arm.from_counts([np.asarray(successes)], [np.asarray(rollouts)])


def _seeds(*per_suite, n=200):
    """An arm from per-suite lists of per-seed successes out of ``n`` rollouts (1 task)."""
    return Arm.from_counts([[[c] for c in s] for s in per_suite], [[[n]] * len(s) for s in per_suite])


# ----------------------------------------------------------------------------------------------
# the seed-level t test
# ----------------------------------------------------------------------------------------------
def test_one_stratum_is_welchs_t_test_as_scipy_computes_it():
    from scipy.stats import ttest_ind

    a, b = [0.31, 0.42, 0.36], [0.25, 0.22, 0.30]
    ref = ttest_ind(a, b, equal_var=False)
    for conf in (0.9, 0.95):
        w = welch_interval(a, b, conf)
        assert w["ci"] == pytest.approx(list(ref.confidence_interval(conf)))
        assert w["df"] == pytest.approx(ref.df) and w["p"] == pytest.approx(ref.pvalue)
    assert welch_interval([0.3], [0.2]) is None  # one seed: no seed-level interval
    # unequal seed counts (2 vs 4): still scipy's Welch
    a, b = [0.5, 0.6], [0.2, 0.35, 0.3, 0.25]
    w, ref = welch_interval(a, b), ttest_ind(a, b, equal_var=False)
    assert w["p"] == pytest.approx(ref.pvalue) and w["df"] == pytest.approx(ref.df)


def test_the_average_sums_independent_strata_variances_with_satterthwaite_df():
    rng = np.random.default_rng(1)
    ya = [rng.uniform(0.2, 0.5, 3), rng.uniform(0.5, 0.8, 4)]
    yb = [rng.uniform(0.2, 0.5, 3), rng.uniform(0.5, 0.8, 2)]
    r = seed_level_difference(ya, yb)["avg"]
    v = [np.var(y, ddof=1) / len(y) / 4 for y in (*ya, *yb)]  # H = 2 strata: weight 1/H² = 1/4
    dof = [len(y) - 1 for y in (*ya, *yb)]
    se = math.sqrt(sum(v))
    df = sum(v) ** 2 / sum(x**2 / d for x, d in zip(v, dof))
    from scipy.stats import t

    delta = np.mean([ya[0].mean() - yb[0].mean(), ya[1].mean() - yb[1].mean()])
    assert float(r["delta"]) == pytest.approx(delta) and float(r["se"]) == pytest.approx(se)
    assert float(r["df"]) == pytest.approx(df)
    assert float(r["p"]) == pytest.approx(2 * t.sf(abs(delta) / se, df))
    assert float(r["hi"] - r["lo"]) / 2 == pytest.approx(t.ppf(0.975, df) * se)


def test_the_average_does_not_pair_seeds_across_suites():
    # suites are independent runs: which seed of goal is called "seed 0" must not matter. The old
    # average (per seed index the mean over suites, then Welch) changed with the order.
    tc = _seeds([83, 58, 63], [121, 114, 105])
    raw = _seeds([51, 61, 62], [116, 108, 122])
    raw_shuffled = _seeds([51, 61, 62], [122, 116, 108])
    d, d2 = compare_arms(tc, raw)["avg"], compare_arms(tc, raw_shuffled)["avg"]
    assert d["ci"] == pytest.approx(d2["ci"]) and d["p"] == pytest.approx(d2["p"])
    paired = [welch_interval(np.mean([a.seed_success(i) for i in range(2)], 0),
                             np.mean([r.seed_success(i) for i in range(2)], 0))["ci"]
              for a, r in ((tc, raw), (tc, raw_shuffled))]  # fmt: skip
    assert paired[0] != pytest.approx(paired[1])  # the pairing the new average does without


def test_p_below_alpha_exactly_when_the_interval_excludes_zero():
    rng = np.random.default_rng(0)
    agree = 0
    for _ in range(400):
        S = rng.integers(2, 5, size=2)
        n = int(rng.integers(5, 60))
        a = Arm.from_counts([rng.binomial(n, rng.uniform(0, 1), (S[0], 2))], [np.full((S[0], 2), n)])
        b = Arm.from_counts([rng.binomial(n, rng.uniform(0, 1), (S[1], 2))], [np.full((S[1], 2), n)])
        d = compare_arms(a, b)
        for e in (*d["suites"], d["avg"]):
            assert e["method"] == "seed level"
            excludes = e["ci"][0] > 0 or e["ci"][1] < 0
            assert (e["p"] < 0.05) == excludes, e
            agree += excludes
        for conf in (0.9, 0.99):
            e = compare_arms(a, b, confidence=conf)["avg"]
            assert (e["p"] < 1 - conf) == (e["ci"][0] > 0 or e["ci"][1] < 0)
    assert 50 < agree < 750  # both outcomes occurred


def test_agreeing_seeds_keep_a_binomial_width():
    # two seeds that both scored 3/20 against two that both scored 9/20: the sample variance over
    # seeds is 0, but each seed's success has the rollouts' binomial variance, which the interval keeps
    tc, raw = _seeds([9, 9], n=20), _seeds([3, 3], n=20)
    e = compare_arms(tc, raw)["suites"][0]
    floor = float(binomial_floor(24, 80, 20))  # pooled rate (24 + ½) / 81
    assert e["se"] == pytest.approx(math.sqrt(2 * floor / 2))
    assert e["ci"][0] < e["delta"] < e["ci"][1] and e["ci"][1] - e["ci"][0] > 0.3
    # above the floor the sample variance over seeds is used as it is: Welch's t test
    a, b = [60, 90, 75], [40, 55, 70]
    w = welch_interval(np.array(a) / 200, np.array(b) / 200)
    e = compare_arms(_seeds(a), _seeds(b))["suites"][0]
    assert e["ci"] == pytest.approx(w["ci"]) and e["p"] == pytest.approx(w["p"])
    # all-failure arms: Δ = 0 with a small but non-zero interval
    e = compare_arms(_seeds([0, 0, 0]), _seeds([0, 0, 0]))["avg"]
    assert e["delta"] == 0 and e["p"] == 1.0 and 0 < e["ci"][1] < 0.01


def test_t_inference_degenerate_and_bad_input():
    r = t_inference([0.0, 0.2], [[0.0, 0.0], [0.0, 0.0]], [2, 2])
    assert r["p"].tolist() == [1.0, 0.0] and r["lo"].tolist() == [0.0, 0.2] and np.isnan(r["df"]).all()
    with pytest.raises(ValueError, match=">= 0"):
        t_inference(0.1, [[-1.0]], [2])
    with pytest.raises(ValueError, match=">= 2 training seeds"):
        seed_level_difference([[0.1]], [[0.2, 0.3]])
    with pytest.raises(ValueError, match="same"):
        seed_level_difference([[0.1, 0.2]], [])


def test_arm_interval_is_the_t_interval_of_the_seed_mean():
    from scipy.stats import t

    arm = _seeds([83, 58, 63], [121, 114, 105])  # TC-LeWM of the decisive comparison
    s = arm_summary(arm)
    y = np.array([83, 58, 63]) / 200  # seed SD 6.6 points, above the binomial 3.3
    half = t.ppf(0.975, 2) * y.std(ddof=1) / math.sqrt(3)
    e = s["suites"][0]
    assert e["method"] == "seed level" and e["ci"] == pytest.approx([y.mean() - half, y.mean() + half])
    assert (e["rollouts"], e["successes"], e["mean"]) == (600, 204, pytest.approx(0.34))
    assert s["avg"]["ci"][0] < s["avg"]["mean"] < s["avg"]["ci"][1] and s["avg"]["rollouts"] == 1200
    # the average's interval: the two suites' variances over 4, Satterthwaite df between 2 and 4
    assert 2 < s["avg"]["df"] < 4
    # an arm whose seeds agree more closely than their rollouts allow keeps the binomial width
    tight = arm_summary(_seeds([60, 60, 61]))["suites"][0]
    floor = float(binomial_floor(181, 600, 200))
    assert tight["se"] == pytest.approx(math.sqrt(floor / 3))


def test_summary_mean_std_over_seeds_and_rollouts():
    arm = Arm.from_counts([[[2, 3], [5, 5]], [[1, 0], [0, 0]]], [[[10, 10], [10, 10]]] * 2)
    s = arm_summary(arm)
    assert s["suites"][0]["per_seed"] == [0.25, 0.5] and s["suites"][0]["rollouts"] == 40
    assert s["suites"][0]["std"] == pytest.approx(statistics.stdev([0.25, 0.5]))
    # the average's spread is over the 4 (suite, seed) units it averages, not over seed indices
    assert s["avg"]["per_seed"] == pytest.approx([0.25, 0.5, 0.05, 0.0]) and s["avg"]["rollouts"] == 80
    assert s["avg"]["n_units"] == 4 and s["avg"]["std"] == pytest.approx(
        statistics.stdev([0.25, 0.5, 0.05, 0])
    )
    assert s["avg"]["ci"][0] >= 0 and s["suites"][1]["ci"][0] == 0.0 and s["suites"][1]["truncated"]
    d = compare_arms(arm, arm)
    assert d["avg"]["delta"] == 0 and d["avg"]["p"] == 1.0 and d["method"] == "seed level"
    assert d == compare_arms(arm, arm)  # a pure function of the counts


# ----------------------------------------------------------------------------------------------
# Must show: size and coverage on clustered simulations
# ----------------------------------------------------------------------------------------------
# 2,000 replicates per point: the binomial SE of a 5 % rejection rate is 0.49 points, so a method
# whose true size is 5 % exceeds the 6 % bound with probability ~2 % per point, and one whose true
# size is 8 % passes it with probability < 0.1 %. For coverage, 95 % has SE 0.49 points and 93 % is
# 4 SE below it. Seeded: the outcome is reproducible, and the full study
# (benchmarks/stats_calibration.py --replicates 4000) measured the true rates this relies on.
REPLICATES = 2000


@pytest.mark.parametrize("seed_sd", [0.0, 0.025, 0.05, 0.075, 0.10])
def test_seed_level_test_holds_its_size_and_coverage_where_pooled_fisher_does_not(seed_sd):
    t0 = time.perf_counter()
    for effect in (0.0, 0.10):
        rng = np.random.default_rng([7, round(1000 * seed_sd), round(100 * effect)])
        sim = simulate(rng, REPLICATES, base=(0.3, 0.6), effect=effect, seed_sd=seed_sd)  # 2 x 10 tasks
        fisher_too = effect == 0 and seed_sd >= 0.05
        res = evaluate_methods(sim, rng, methods=("seed_t", "fisher") if fisher_too else ("seed_t",))
        new = res["seed_t"]
        for e in (*new["strata"], new["avg"]):  # each suite (base 0.3, 0.6) and their average
            assert e["cover"].mean() >= 0.93, (seed_sd, effect, e["cover"].mean())
            if effect == 0:
                assert e["reject"].mean() <= 0.06, (seed_sd, e["reject"].mean())
        if fisher_too:  # pooled rollouts: far above 5 % (the full study: 24-26 % at 5, 51-52 % at 10)
            for e in (*res["fisher"]["strata"], res["fisher"]["avg"]):
                assert e["reject"].mean() >= 0.15, (seed_sd, e["reject"].mean())
        if effect > 0 and seed_sd == 0:  # and it is not conservative into uselessness
            assert new["avg"]["reject"].mean() > 0.9
    assert time.perf_counter() - t0 < 20


def test_seed_level_test_holds_when_one_arms_seeds_spread_more():
    # a pooled-dispersion model (quasi-binomial) undercovers here (about 92 %); Welch's df does not
    rng = np.random.default_rng(11)
    sim = simulate(rng, REPLICATES, seed_sd=0.10, seed_sd_b=0.02)
    res = evaluate_methods(sim, rng, methods=("seed_t",))["seed_t"]
    for e in (*res["strata"], res["avg"]):
        assert e["reject"].mean() <= 0.06 and e["cover"].mean() >= 0.93, (
            e["reject"].mean(),
            e["cover"].mean(),
        )


def test_the_simulation_has_the_intended_clustering_and_truth():
    rng = np.random.default_rng(3)
    sim = simulate(rng, 4000, base=(0.3,), effect=0.1, seed_sd=0.1)
    a = sim["a"][0].sum(-1) / 200  # [R, S] seed successes
    # seed variance ≈ 10² + binomial 3.4² points² (a bit less where the rate is clipped at 0)
    assert a.var(-1, ddof=1).mean() == pytest.approx(0.1**2 + 0.4 * 0.6 / 200, rel=0.06)
    assert a.mean() == pytest.approx(true_success(0.3, 0.1, 0.1), abs=0.003)
    assert sim["truth"]["avg"] == pytest.approx(true_success(0.3, 0.1, 0.1) - true_success(0.3, 0.0, 0.1))
    assert true_success(0.3, 0.0, 0.0) == pytest.approx(0.3)  # no clipping at 0.1..0.5


def test_a_permutation_of_three_against_three_seeds_cannot_reach_p_below_010():
    rng = np.random.default_rng(0)
    sim = simulate(rng, 300, base=(0.3,), effect=0.3, seed_sd=0.0)  # a huge effect, one stratum
    res = evaluate_methods(sim, rng, methods=("permutation", "seed_t"))
    assert not res["permutation"]["avg"]["reject"].any()  # 2 of the 20 splits are as extreme
    assert res["seed_t"]["avg"]["reject"].all()


# ----------------------------------------------------------------------------------------------
# rollouts only (one training seed, as in the pilot): bootstrap CI and Fisher's exact test
# ----------------------------------------------------------------------------------------------
def test_rollouts_only_ci_of_two_binomials_matches_the_normal_approximation_at_large_n():
    n, pa, pb = 4000, 0.40, 0.30
    a, b = _arm([[int(pa * n)]], [[n]]), _arm([[int(pb * n)]], [[n]])  # 1 seed, 1 task
    d = compare_arms(a, b, n_boot=10_000, seed=1)
    e = d["suites"][0]
    half = 1.959964 * math.sqrt(pa * (1 - pa) / n + pb * (1 - pb) / n)
    assert d["method"] == e["method"] == "rollouts only" and e["welch"] is None
    assert e["delta"] == pytest.approx(0.10)
    assert e["ci"][0] == pytest.approx(0.10 - half, abs=0.0015)
    assert e["ci"][1] == pytest.approx(0.10 + half, abs=0.0015)
    assert e["p"] == pytest.approx(fisher_exact_p(1600, 4000, 1200, 4000))
    assert d == compare_arms(a, b, n_boot=10_000, seed=1)  # seeded: reproducible
    s = arm_summary(a, n_boot=2000, seed=0)
    assert s["avg"]["method"] == "rollouts only" and s["avg"]["ci"][0] < 0.4 < s["avg"]["ci"][1]


def test_a_stratum_with_one_seed_makes_the_comparison_rollouts_only():
    a = Arm.from_counts([[[60], [70]], [[50]]], [[[200], [200]], [[200]]])  # 2 seeds, then 1
    b = Arm.from_counts([[[40], [45]], [[30]]], [[[200], [200]], [[200]]])
    d = compare_arms(a, b, n_boot=500)
    assert d["method"] == "rollouts only" and all(
        e["method"] == "rollouts only" for e in (*d["suites"], d["avg"])
    )
    assert d["avg"]["p"] == pytest.approx(fisher_exact_p(180, 600, 115, 600))


def test_seed_level_resampling_matches_the_exact_bootstrap_distribution():
    # With (practically) infinite rollouts the only randomness is which seeds are drawn: the
    # bootstrap distribution of the mean over 3 seeds is that of 27 equally likely resamples.
    rates, n = [0.1, 0.5, 0.9], 10**9
    arm = _arm([[int(r * n)] for r in rates], [[n]] * 3)
    reps = bootstrap_success(arm, 0, 20_000, np.random.default_rng(0))
    exact = np.sort([np.mean(c) for c in itertools.product(rates, repeat=3)])
    for q in (0.025, 0.5, 0.975):
        assert np.quantile(reps, q) == pytest.approx(np.quantile(exact, q, method="inverted_cdf"), abs=1e-3)


def _fisher_by_hand(a, na, b, nb):
    # two-sided: sum of hypergeometric probabilities <= that of the observed table
    k, n = a + b, na + nb

    def prob(x):
        return math.comb(na, x) * math.comb(nb, k - x) / math.comb(n, k)

    obs = prob(a)
    return sum(prob(x) for x in range(max(0, k - nb), min(k, na) + 1) if prob(x) <= obs * (1 + 1e-7))


@pytest.mark.parametrize("case", [(10, 300, 5, 300), (30, 200, 12, 200), (0, 20, 4, 20), (7, 9, 7, 9)])
def test_fisher_exact_matches_the_hypergeometric_sum(case):
    assert fisher_exact_p(*case) == pytest.approx(_fisher_by_hand(*case), rel=1e-9)
    a, na, b, nb = case
    assert float(fisher_exact_p_batch([a], na, [b], nb)[0]) == pytest.approx(_fisher_by_hand(*case), rel=1e-9)


def test_fisher_batch_matches_scipy_on_random_tables():
    rng = np.random.default_rng(0)
    ca, cb = rng.binomial(600, 0.3, 200), rng.binomial(400, 0.35, 200)
    got = fisher_exact_p_batch(ca, 600, cb, 400)
    ref = [fisher_exact_p(int(x), 600, int(y), 400) for x, y in zip(ca, cb)]
    assert got == pytest.approx(ref, rel=1e-7, abs=1e-12)


def test_bad_counts_are_refused_with_what_arrived():
    with pytest.raises(ValueError, match="successes <= rollouts"):
        Arm.from_counts([[[11]]], [[[10]]])
    with pytest.raises(ValueError, match=r"\[seeds, tasks\]"):
        Arm.from_counts([[1, 2]], [[3, 4]])
    with pytest.raises(ValueError, match="same suites"):
        compare_arms(_arm([[1]], [[2]]), Arm.from_counts([[[1]], [[1]]], [[[2]], [[2]]]))
    with pytest.raises(ValueError, match="too few"):
        arm_summary(_arm([[1]], [[2]]), n_boot=10)


# ----------------------------------------------------------------------------------------------
# the calibration script
# ----------------------------------------------------------------------------------------------
def test_calibration_script_prints_every_method_and_writes_rows(tmp_path):
    out = tmp_path / "cal.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, str(SCRIPT), "--replicates", "40", "--seed-sd", "5", "--effect", "0",
           "--n-boot", "200", "--json", str(out)]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert "seed-level t, binomial floor (chosen)" in proc.stdout and "today: Fisher exact" in proc.stdout
    rows = json.loads(out.read_text())["rows"]
    assert {r["method"] for r in rows} >= {"seed_t", "fisher", "boot2", "permutation", "quasi_binomial"}
    assert all(r["replicates"] == 40 and r["seed_sd"] == 0.05 for r in rows)
    spec = importlib.util.spec_from_file_location("stats_calibration_script", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    with pytest.raises(ValueError, match="--replicates 3 is too few"):
        mod.main(["--replicates", "3"])
    with pytest.raises(ValueError, match="one --base or 3"):
        mod.main(["--suites", "3", "--base", "0.2", "0.4"])


def test_two_stage_bootstrap_of_the_study_is_the_one_of_results_format_5():
    # the study draws today's bootstrap without a binomial per task; it must be the same distribution
    from tclewm_rl.analysis.stats_calibration import _boot2

    rng = np.random.default_rng(4)
    sim = simulate(rng, 1, base=(0.3,), seed_sd=0.05)
    lo, hi, _ = _boot2(sim, 0.95, np.random.default_rng(1), 40_000)[0][0]
    a = Arm.from_counts([sim["a"][0][0]], [np.full((3, 10), 20)])
    b = Arm.from_counts([sim["b"][0][0]], [np.full((3, 10), 20)])
    g = np.random.default_rng(2)
    ref = np.quantile(bootstrap_success(a, 0, 40_000, g) - bootstrap_success(b, 0, 40_000, g), [0.025, 0.975])
    assert [float(lo[0]), float(hi[0])] == pytest.approx(ref.tolist(), abs=0.006)
