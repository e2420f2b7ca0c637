"""The comparison's statistics glue (experiments.results): results.json["statistics"] takes its CIs and
p-values from the seed-level method with >= 2 training seeds per arm and labels one seed "rollouts only"."""

import json
import types

import numpy as np
import pytest

from tclewm_rl.analysis.stats import Arm, compare_arms
from tclewm_rl.experiments.arms import Baseline, Variant
from tclewm_rl.experiments.report import RESULTS_FORMAT
from tclewm_rl.experiments.results import _delta_cell, _statistics

TASKS = ["t0", "t1"]
ARMS = [Variant("raw", "raw", 4, 0.09), Variant("tc", "tc", 4, 0.09), Baseline("random")]


def _per_suite(tmp_path, seeds: int, rng) -> tuple[dict, dict]:
    """Evaluation records as the eval stage leaves them (results.json with per-task counts)."""
    per_suite, counts = {}, {}
    for suite, base in (("spatial", 0.3), ("goal", 0.6)):
        ev = {}
        for arm in ARMS:
            for seed in range(seeds):
                c = rng.binomial(100, base + 0.1 * (arm.label == "tc") + rng.normal(0, 0.05), size=2)
                d = tmp_path / f"eval-{suite}-{arm.label}-{seed}"
                d.mkdir()
                tasks = {t: {"successes": int(x), "rollouts": 100} for t, x in zip(TASKS, c)}
                (d / "results.json").write_text(json.dumps({"tasks": tasks}))
                ev[(arm.label, seed)] = {"dir": str(d), "outputs": {"results": "results.json"}}
                counts.setdefault(arm.label, {}).setdefault(suite, []).append([int(x) for x in c])
        per_suite[suite] = {"collect": {"config": {"tasks": TASKS, "suite": suite}}, "eval": ev}
    return per_suite, counts


def test_three_seeds_give_seed_level_entries_that_agree_with_themselves(tmp_path):
    per_suite, counts = _per_suite(tmp_path, 3, np.random.default_rng(0))
    cfg = types.SimpleNamespace(seeds=3, n_boot=200)
    st = _statistics(cfg, ARMS, per_suite)
    assert [(c["a"], c["b"]) for c in st["comparisons"]] == [
        ("tc", "raw"),
        ("raw", "random"),
        ("tc", "random"),
    ]
    arm = {lab: Arm.from_counts([counts[lab][s] for s in ("spatial", "goal")], [[[100, 100]] * 3] * 2)
           for lab in counts}  # fmt: skip
    for c in st["comparisons"]:
        assert c["method"] == "seed level" and "p < 0.05 exactly when" in c["method_text"]
        ref = compare_arms(arm[c["a"]], arm[c["b"]])
        for col, e in (("spatial", ref["suites"][0]), ("goal", ref["suites"][1]), ("avg", ref["avg"])):
            got = c[col]
            assert got["ci"] == pytest.approx(e["ci"]) and got["p"] == pytest.approx(e["p"])
            assert (got["p"] < 0.05) == (got["ci"][0] > 0 or got["ci"][1] < 0)
            assert "welch" not in got and "rollouts only" not in _delta_cell(got)
    for lab in counts:
        assert st["arms"][lab]["avg"]["method"] == "seed level" and st["arms"][lab]["spatial"]["df"] == 2
    assert RESULTS_FORMAT.endswith("/6")  # the report reruns; no other stage key depends on the statistics


def test_one_seed_is_labelled_rollouts_only(tmp_path):
    per_suite, _ = _per_suite(tmp_path, 1, np.random.default_rng(1))
    st = _statistics(types.SimpleNamespace(seeds=1, n_boot=200), ARMS, per_suite)
    for c in st["comparisons"]:
        assert c["method"] == "rollouts only" and c["avg"]["method"] == "rollouts only"
        assert _delta_cell(c["avg"]).endswith("(rollouts only)")
