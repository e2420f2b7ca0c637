"""rliable-style secondary summaries (tclewm_rl.analysis.aggregate, results_page, aggregate_plots):
rliable's definitions checked by hand and against scipy, the stratified bootstrap's resampling
unit, and the tables and the figure drawn from the committed records."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.stats import mannwhitneyu, trim_mean

from tclewm_rl.analysis.aggregate import (
    aggregate_summary,
    iqm,
    performance_profile,
    probability_of_improvement,
    score_lists,
    stratified_bootstrap,
)
from tclewm_rl.analysis.results_files import arms_from_results, load_results
from tclewm_rl.analysis.stats import Arm

ROOT = Path(__file__).resolve().parents[2]
RECORDS = [ROOT / "results" / n for n in ("decisive-2026-12-17", "single-task-long-2026-12-24",
                                          "planning-spatial-2026-12-25")]  # fmt: skip


def test_iqm_is_the_25_percent_trimmed_mean_of_every_run_score():
    scores = [np.array([0.0, 0.1, 0.2, 0.9]), np.array([0.3, 0.4, 0.5, 1.0])]
    assert iqm(scores) == pytest.approx(trim_mean(np.concatenate(scores), 0.25))
    assert iqm(scores) == pytest.approx(np.mean([0.2, 0.3, 0.4, 0.5]))  # the middle 4 of 8


def test_probability_of_improvement_is_mann_whitney_over_m_n_averaged_over_tasks():
    rng = np.random.default_rng(0)
    a = [rng.random(3), rng.random(4)]
    b = [rng.random(3), np.array([a[1][0], 0.2, 0.9])]  # a tie counts one half
    want = np.mean([mannwhitneyu(x, y).statistic / (x.size * y.size) for x, y in zip(a, b)])
    assert probability_of_improvement(a, b) == pytest.approx(want)
    assert probability_of_improvement(a, a) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="same tasks"):
        probability_of_improvement(a, b[:1])


def test_performance_profile_is_the_share_above_tau_averaged_over_tasks():
    scores = [np.array([0.1, 0.5]), np.array([0.2, 0.3, 0.8])]
    got = performance_profile(scores, [0.0, 0.25, 0.6, 1.0])
    assert got.tolist() == pytest.approx([1.0, (0.5 + 2 / 3) / 2, (0 + 1 / 3) / 2, 0.0])


def test_the_bootstrap_resamples_each_tasks_runs_on_their_own():
    # task 0's runs are all 0 and task 1's all 1: resampling within tasks leaves the mean at 0.5,
    # a bootstrap that mixed the tasks' runs would not
    scores = [np.zeros(3), np.ones(3)]
    r = stratified_bootstrap(lambda s: float(np.mean(np.concatenate(s))), scores, n_boot=200, seed=0)
    assert r["value"] == 0.5 and r["ci"] == [0.5, 0.5]
    r2 = stratified_bootstrap(iqm, [np.array([0.1, 0.2, 0.9])], n_boot=300, seed=1)
    assert r2 == stratified_bootstrap(iqm, [np.array([0.1, 0.2, 0.9])], n_boot=300, seed=1)
    assert r2["ci"][0] <= r2["value"] <= r2["ci"][1]
    with pytest.raises(ValueError, match="too few"):
        stratified_bootstrap(iqm, scores, n_boot=10)


def test_score_lists_use_tasks_where_the_record_counts_them():
    planning = Arm.from_counts([[[1, 2, 3], [4, 5, 6]]], [[[10, 10, 10]] * 2])
    scores, unit = score_lists(planning)
    assert unit == "task" and len(scores) == 3 and scores[0].tolist() == [0.1, 0.4]
    arms = arms_from_results(load_results(RECORDS[0]))
    scores, unit = score_lists(arms["tc"])
    assert unit == "stratum" and [s.tolist() for s in scores] == [[0.415, 0.29, 0.315], [0.605, 0.57, 0.525]]
    s = aggregate_summary(arms, "tc", "raw", n_boot=100)
    assert set(s["arms"]) == {"raw", "tc", "random", "oracle"} and 0 <= s["poi"]["value"] <= 1
    assert s["arms"]["tc"]["runs"] == 6 and len(s["arms"]["tc"]["profile"]["value"]) == 101


def test_the_aggregate_table_and_figure_come_from_the_records(tmp_path):
    from tclewm_rl.analysis.aggregate_plots import plot_aggregates
    from tclewm_rl.analysis.results_page import aggregate_inputs, aggregate_table, settings

    recs = [load_results(r) for r in RECORDS]
    names = [st["name"] for st in settings(recs)]
    assert names == ["BC, suite-wise, spatial + goal", "BC, single-task, long", "planning, spatial, k = 20",
                     "planning, spatial, k = 40"]  # fmt: skip
    table = aggregate_table(recs[2], n_boot=100)
    assert table.count("| planning, spatial, k = ") == 2 and "P(TC > Raw)" in table
    inputs = aggregate_inputs(recs, n_boot=100)
    png = plot_aggregates(inputs, tmp_path / "aggregates.png")
    assert png.stat().st_size > 20_000
    # read at a glance: nothing cut by the canvas, no label over another or a legend over data
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from tclewm_rl.analysis.aggregate_plots import draw_aggregates
    from tclewm_rl.analysis.figure_layout import layout_problems

    fig = draw_aggregates(inputs)
    FigureCanvasAgg(fig)
    assert layout_problems(fig) == []
    with pytest.raises(ValueError, match="no settings"):
        plot_aggregates([], tmp_path / "empty.png")
