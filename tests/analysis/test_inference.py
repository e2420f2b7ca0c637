"""What goes beside a primary result (tclewm_rl.analysis.inference), checked against hand
computations, scipy, and the committed records; and the calibration study's three designs."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from tclewm_rl.analysis.inference import (
    holm,
    leave_one_out,
    minimum_detectable_effect,
    newcombe_interval,
    primary_result,
    stratified_permutation_p,
    unit_successes,
)
from tclewm_rl.analysis.results_files import arms_from_results, load_results
from tclewm_rl.analysis.stats import Arm, arm_summary, compare_arms, wilson_interval

ROOT = Path(__file__).resolve().parents[2]
LONG = ROOT / "results" / "single-task-long-2026-12-24"
DECISIVE = ROOT / "results" / "decisive-2026-12-17"


def test_holm_steps_down_and_keeps_the_order():
    assert holm([0.01, 0.04, 0.03]) == [0.03, 0.06, 0.06]  # 0.01·3, max(0.03·2, 0.04·1)
    assert holm([0.5]) == [0.5] and holm([0.6, 0.7]) == [1.0, 1.0]
    with pytest.raises(ValueError, match="p-values in"):
        holm([0.2, 1.5])


def test_newcombe_is_the_hybrid_score_interval_and_does_not_collapse_at_zero():
    lo, hi = newcombe_interval(0, 100, 0, 100)
    w = wilson_interval(0, 100)[1]
    assert (lo, hi) == pytest.approx((-w, w)) and w == pytest.approx(0.037, abs=5e-4)
    # Newcombe (1998), Table II, example (a): 56/70 against 48/80 -> [0.0524, 0.3339]
    lo, hi = newcombe_interval(56, 70, 48, 80)
    assert (round(lo, 4), round(hi, 4)) == (0.0524, 0.3339)
    with pytest.raises(ValueError, match="successes <= rollouts"):
        newcombe_interval(5, 4, 0, 10)


def test_rollouts_only_comparisons_use_score_intervals():
    a, b = Arm.from_counts([[[0]]], [[[100]]]), Arm.from_counts([[[0]]], [[[100]]])
    d = compare_arms(a, b)["avg"]
    assert d["method"] == "rollouts only" and d["ci"][0] < 0 < d["ci"][1] and d["p"] == 1.0
    s = arm_summary(a)["avg"]
    assert s["ci"] == pytest.approx([0.0, wilson_interval(0, 100)[1]])


def _brute_permutation_p(ya, yb):
    """Every labelling of every stratum, written out: the share with |Δ| >= the observed one."""
    obs = abs(np.mean([np.mean(a) - np.mean(b) for a, b in zip(ya, yb)]))
    per = []
    for a, b in zip(ya, yb):
        y = list(a) + list(b)
        per.append([np.mean([y[i] for i in s]) - np.mean([y[i] for i in range(len(y)) if i not in s])
                    for s in itertools.combinations(range(len(y)), len(a))])  # fmt: skip
    ds = [abs(np.mean(c)) for c in itertools.product(*per)]
    return float(np.mean([d >= obs - 1e-12 for d in ds]))


def test_exact_permutation_p_is_every_split_of_every_stratum():
    rng = np.random.default_rng(3)
    ya = [rng.random(3), rng.random(2)]
    yb = [rng.random(3), rng.random(3)]
    r = stratified_permutation_p(ya, yb)
    assert r["exact"] and r["splits"] == 20 * 10
    assert r["p"] == pytest.approx(_brute_permutation_p(ya, yb))
    # 3 against 3 in one stratum: 20 splits, so p >= 0.10 whatever the data (the planning run)
    far = stratified_permutation_p([np.array([0.9, 0.91, 0.92])], [np.array([0.1, 0.11, 0.12])])
    assert far["p"] == pytest.approx(0.1) and far["min_p"] == pytest.approx(0.1)


def test_monte_carlo_permutation_p_is_seeded_and_near_the_exact_one():
    rng = np.random.default_rng(4)
    ya = [rng.random(2) + 0.1 for _ in range(6)]
    yb = [rng.random(2) for _ in range(6)]
    exact = stratified_permutation_p(ya, yb)["p"]
    mc = stratified_permutation_p(ya, yb, exact_max=10, n_perm=4000, seed=1)
    assert not mc["exact"] and mc == stratified_permutation_p(ya, yb, exact_max=10, n_perm=4000, seed=1)
    assert abs(mc["p"] - exact) < 4 * math.sqrt(exact * (1 - exact) / 4000) + 1e-3


def test_leave_one_task_out_of_the_single_task_run_finds_the_task_it_rests_on():
    rec = load_results(LONG)
    arms = arms_from_results(rec)
    loo = leave_one_out(arms["raw"], arms["random"], rec["strata"])
    assert loo["unit"] == "stratum" and len(loo["delta"]) == 10
    t7 = rec["strata"].index("long/put_blue_block_on_plate_and_press_button")
    # Raw − random without T7: +1.9 points, p = 0.17 (the review's figures); with it +3.5, p = 0.023
    assert round(100 * loo["delta"][t7], 1) == 1.9 and round(loo["p"][t7], 2) == 0.17
    assert loo["max_p"] == loo["p"][t7] and loo["range"][0] == loo["delta"][t7]
    # per-task columns inside a stratum: one task column left out at a time
    a = Arm.from_counts([[[5, 9], [6, 8]]], [[[20, 20], [20, 20]]])
    b = Arm.from_counts([[[4, 2], [3, 3]]], [[[20, 20], [20, 20]]])
    both = leave_one_out(a, b, ["g"])
    assert both["unit"] == "task" and both["delta"][1] == pytest.approx((5 + 6) / 40 - (4 + 3) / 40)
    assert (
        leave_one_out(
            Arm.from_counts([[[1], [2]]], [[[9], [9]]]), Arm.from_counts([[[1], [2]]], [[[9], [9]]])
        )
        is None
    )


def test_mde_is_where_the_simulated_power_reaches_80_percent():
    rec = load_results(DECISIVE)
    arms = arms_from_results(rec)
    m = minimum_detectable_effect(arms["tc"], arms["raw"], replicates=300, seed=0)
    assert m["reachable"] and 0.05 < m["mde"] < 0.15 and m["power_at_mde"] >= 0.8
    # a larger design detects a smaller effect: ten times the rollouts, same spread
    big = Arm.from_counts([c * 10 for c in arms["tc"].successes], [n * 10 for n in arms["tc"].rollouts])
    big_b = Arm.from_counts([c * 10 for c in arms["raw"].successes], [n * 10 for n in arms["raw"].rollouts])
    assert minimum_detectable_effect(big, big_b, replicates=300, seed=0, seed_sd=0.0)["mde"] < m["mde"]
    with pytest.raises(ValueError, match=">= 2 units per arm"):
        minimum_detectable_effect(Arm.from_counts([[[3]]], [[[9]]]), Arm.from_counts([[[3]]], [[[9]]]))


def test_primary_result_carries_all_three_and_is_a_pure_function():
    rec = load_results(DECISIVE)
    arms = arms_from_results(rec)
    r = primary_result(arms["tc"], arms["raw"], rec["strata"], replicates=100)
    assert r["permutation"]["exact"] and r["permutation"]["splits"] == 400
    assert r["leave_one_out"]["unit"] == "stratum" and len(r["leave_one_out"]["delta"]) == 2
    assert r["mde"]["replicates"] == 100 and r == primary_result(
        arms["tc"], arms["raw"], rec["strata"], replicates=100
    )
    assert r["delta"] == pytest.approx(compare_arms(arms["tc"], arms["raw"])["avg"]["delta"])
    assert [u.tolist() for u in unit_successes(arms["tc"])] == [[0.415, 0.29, 0.315], [0.605, 0.57, 0.525]]


@pytest.mark.parametrize("design", ["suite", "single-task", "planning"])
def test_the_chosen_test_holds_its_size_in_every_design_the_results_use(design):
    """The calibration study's three designs (benchmarks/stats_calibration.py --design all): with
    no true effect the seed-level t test rejects at most about 5 % (200 replicates per point: a
    true 5 % exceeds 9 % with probability < 1 %); the permutation test of 3 against 3 seeds in one
    stratum (planning) cannot reject at all."""
    from tclewm_rl.analysis.stats_calibration import design_table

    rows = design_table(design, replicates=200, methods=("seed_t", "permutation"), effects=(0.0,))
    seed_t = [r for r in rows if r["method"] == "seed_t"]
    assert len(seed_t) == 3 and all(r["design"] == design for r in rows)
    assert all(r["avg"]["reject"] <= 0.09 and r["avg"]["cover"] >= 0.9 for r in seed_t), seed_t
    if design == "planning":
        perm = [r for r in rows if r["method"] == "permutation"]
        assert perm and all(r["avg"]["reject"] == 0.0 for r in perm)
