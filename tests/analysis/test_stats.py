"""Success statistics: bootstrap CIs against known answers, coverage, and Fisher's test by hand."""

import itertools
import math
import statistics

import numpy as np
import pytest

from tclewm_rl.analysis.stats import (
    Arm,
    arm_summary,
    bootstrap_success,
    compare_arms,
    fisher_exact_p,
    welch_interval,
)


def _arm(successes, rollouts):
    return Arm.from_counts([np.asarray(successes)], [np.asarray(rollouts)])


def test_ci_of_two_binomials_matches_the_normal_approximation_at_large_n():
    n, pa, pb = 4000, 0.40, 0.30
    a, b = _arm([[int(pa * n)]], [[n]]), _arm([[int(pb * n)]], [[n]])  # 1 seed, 1 task
    d = compare_arms(a, b, n_boot=10_000, seed=1)["suites"][0]
    half = 1.959964 * math.sqrt(pa * (1 - pa) / n + pb * (1 - pb) / n)
    assert d["delta"] == pytest.approx(0.10)
    assert d["ci"][0] == pytest.approx(0.10 - half, abs=0.0015)
    assert d["ci"][1] == pytest.approx(0.10 + half, abs=0.0015)


def test_seed_level_resampling_matches_the_exact_bootstrap_distribution():
    # With (practically) infinite rollouts the only randomness is which seeds are drawn: the
    # bootstrap distribution of the mean over 3 seeds is that of 27 equally likely resamples.
    rates, n = [0.1, 0.5, 0.9], 10**9
    arm = _arm([[int(r * n)] for r in rates], [[n]] * 3)
    reps = bootstrap_success(arm, 0, 20_000, np.random.default_rng(0))
    exact = np.sort([np.mean(c) for c in itertools.product(rates, repeat=3)])
    for q in (0.025, 0.5, 0.975):
        assert np.quantile(reps, q) == pytest.approx(np.quantile(exact, q, method="inverted_cdf"), abs=1e-3)
    assert reps.mean() == pytest.approx(0.5, abs=0.005)


def test_coverage_is_roughly_nominal_on_simulated_evaluations():
    rng = np.random.default_rng(0)
    pa, pb, n = np.array([0.2, 0.6]), np.array([0.3, 0.6]), 60  # 2 tasks, 60 rollouts each, 1 seed
    truth, hits, trials = float((pa - pb).mean()), 0, 200
    for t in range(trials):
        a = _arm(rng.binomial(n, pa)[None], np.full((1, 2), n))
        b = _arm(rng.binomial(n, pb)[None], np.full((1, 2), n))
        lo, hi = compare_arms(a, b, n_boot=1000, seed=t)["avg"]["ci"]
        hits += lo <= truth <= hi
    assert 0.90 <= hits / trials <= 0.99, hits / trials


def test_seed_variance_widens_the_interval():
    # same pooled counts, but spread over seeds that disagree: the CI must be wider than the
    # rollout-only interval of seeds that agree
    agree = _arm([[10], [10], [10]], [[40]] * 3)
    disagree = _arm([[1], [10], [19]], [[40]] * 3)
    ref = _arm([[10], [10], [10]], [[40]] * 3)
    w = [np.diff(compare_arms(x, ref, n_boot=4000, seed=0)["avg"]["ci"])[0] for x in (agree, disagree)]
    assert w[1] > 1.5 * w[0]


def test_welch_interval_matches_scipy_and_is_wider_than_the_bootstrap_at_three_seeds():
    from scipy.stats import ttest_ind

    a, b = [0.31, 0.42, 0.36], [0.25, 0.22, 0.30]
    w = welch_interval(a, b, 0.9)
    ref = ttest_ind(a, b, equal_var=False)
    assert w["ci"] == pytest.approx(list(ref.confidence_interval(0.9))) and w["df"] == pytest.approx(ref.df)
    assert welch_interval([0.3], [0.2]) is None  # one seed: no seed-level interval
    # in compare_arms: per suite from the per-seed successes, and for the average over two suites
    # from the per-seed means over suites
    tc = Arm.from_counts([[[31], [42], [36]], [[20], [26], [23]]], [[[100]] * 3] * 2)
    raw = Arm.from_counts([[[25], [22], [30]], [[15], [21], [12]]], [[[100]] * 3] * 2)
    d = compare_arms(tc, raw, n_boot=4000, seed=0)
    assert d["suites"][0]["welch"]["ci"] == pytest.approx(welch_interval(a, b)["ci"])
    per_seed = lambda arm: np.mean([arm.seed_success(i) for i in range(2)], axis=0)  # noqa: E731
    assert d["avg"]["welch"]["ci"] == pytest.approx(welch_interval(per_seed(tc), per_seed(raw))["ci"])
    for e in (*d["suites"], d["avg"]):
        assert e["welch"]["delta"] == pytest.approx(e["delta"])
        assert np.diff(e["welch"]["ci"])[0] > np.diff(e["ci"])[0]  # t with ~3 df vs a 3-seed bootstrap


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


def test_summary_mean_std_over_seeds_and_rollouts():
    arm = Arm.from_counts([[[2, 3], [5, 5]], [[1, 0], [0, 0]]], [[[10, 10], [10, 10]]] * 2)
    s = arm_summary(arm)
    assert s["suites"][0]["per_seed"] == [0.25, 0.5] and s["suites"][0]["rollouts"] == 40
    assert s["suites"][0]["std"] == pytest.approx(statistics.stdev([0.25, 0.5]))
    assert s["avg"]["per_seed"] == pytest.approx([(0.25 + 0.05) / 2, 0.25]) and s["avg"]["rollouts"] == 80
    d = compare_arms(arm, arm, n_boot=500, seed=0)
    assert d["avg"]["delta"] == 0 and d["avg"]["p"] == 1.0
    assert d == compare_arms(arm, arm, n_boot=500, seed=0)  # seeded: reproducible


def test_summary_ci_covers_the_mean_and_matches_the_binomial_width():
    # one seed, 10 tasks x 100 rollouts at 30 %: the bootstrap is the rollout binomial alone
    arm = Arm.from_counts([[[30] * 10], [[60] * 10]], [[[100] * 10]] * 2)
    s = arm_summary(arm, n_boot=4000, seed=3)
    for e, p in zip(s["suites"], (0.3, 0.6)):
        lo, hi = e["ci"]
        assert lo < e["mean"] < hi
        assert (hi - lo) / 2 == pytest.approx(1.96 * (p * (1 - p) / 1000) ** 0.5, rel=0.1)
    assert s["avg"]["mean"] == pytest.approx(0.45) and s["avg"]["ci"][0] < 0.45 < s["avg"]["ci"][1]
    assert s == arm_summary(arm, n_boot=4000, seed=3)  # seeded: reproducible
    assert "ci" not in arm_summary(arm)["suites"][0]  # no bootstrap unless asked for
    with pytest.raises(ValueError, match="too few"):
        arm_summary(arm, n_boot=10)


def test_bad_counts_are_refused_with_what_arrived():
    with pytest.raises(ValueError, match="successes <= rollouts"):
        Arm.from_counts([[[11]]], [[[10]]])
    with pytest.raises(ValueError, match=r"\[seeds, tasks\]"):
        Arm.from_counts([[1, 2]], [[3, 4]])
    with pytest.raises(ValueError, match="same suites"):
        compare_arms(_arm([[1]], [[2]]), Arm.from_counts([[[1]], [[1]]], [[[2]], [[2]]]))
