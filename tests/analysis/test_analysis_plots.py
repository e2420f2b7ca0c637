"""Figures are written as real PNG files."""

import numpy as np
import torch

from tclewm_rl.analysis import (
    MonteCarloConfig,
    attention_rollout,
    plot_attention_overlay,
    plot_mc_delta_ep,
    plot_mc_heatmap,
    plot_norm_histograms,
    plot_task_pca,
    run_monte_carlo,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _is_png(path):
    data = path.read_bytes()
    return data.startswith(PNG_MAGIC) and len(data) > 5_000


def test_mc_figures(tmp_path):
    res = run_monte_carlo(
        MonteCarloConfig(n_layouts=2, n_batches=2, var_c=(0, 2, 0.5), var_eps=(0.05, 1.3, 0.25))
    )
    assert _is_png(plot_mc_heatmap(res, tmp_path / "a" / "heat.png"))
    assert _is_png(plot_mc_delta_ep(res, tmp_path / "b.png"))


def test_latent_figures(tmp_path):
    rng = np.random.default_rng(0)
    task = np.repeat(np.arange(3), 60)
    episode = np.repeat(np.arange(9), 20)
    step = np.tile(np.arange(20), 9)
    z = rng.normal(size=(180, 12))
    assert _is_png(plot_norm_histograms({"raw": z, "tc": 2 * z + 1}, tmp_path / "norms.png"))
    assert _is_png(plot_task_pca(z, task, episode, step, tmp_path / "pca.png", task_names={0: "open drawer"}))


def test_attention_overlay(tmp_path):
    att = [torch.softmax(torch.randn(3, 17, 17), -1) for _ in range(2)]
    heat = attention_rollout(att).numpy()
    img = np.random.default_rng(0).integers(0, 255, size=(3, 64, 64), dtype=np.uint8)
    path = plot_attention_overlay(
        {"agentview": img, "wrist": img.transpose(1, 2, 0)},
        {"agentview": heat, "wrist": heat},
        tmp_path / "att.png",
    )
    assert _is_png(path)


def test_comparison_figure_with_ten_tasks_names_them_t0_to_t9(tmp_path, monkeypatch):
    """The single-task setting's ten strata: columns T0..T9 and the average (the tables' order, as the
    paper's Table 1), and on the right the first comparison per task, as points without an interval
    (two seeds per task), with every comparison's average and its interval; the legend names them."""
    import copy
    from pathlib import Path

    from tclewm_rl.analysis import plots
    from tclewm_rl.analysis.results_files import figure_input, load_results

    rec = load_results(Path(__file__).resolve().parents[2] / "results" / "decisive-2026-12-17")
    tasks = [f"long/task_{i}" for i in range(10)]
    many = {**copy.deepcopy(rec), "setting": "single-task", "strata": tasks}
    many["counts"] = {lab: {t: by["spatial"] for t in tasks} for lab, by in rec["counts"].items()}
    figs = []
    real = plots._save
    monkeypatch.setattr(plots, "_save", lambda fig, path: figs.append(fig) or real(fig, path))
    assert _is_png(plots.plot_comparison(figure_input(many), tmp_path / "ten.png"))
    assert _is_png(plots.plot_comparison(figure_input(rec), tmp_path / "two.png"))
    (bars, forest), (bars2, forest2) = (f.axes[:2] for f in figs)
    assert [t.get_text() for t in bars.get_xticklabels()] == [*(f"T{i}" for i in range(10)), "average"]
    rows = [t.get_text() for t in forest.get_yticklabels()][::-1]  # top to bottom
    assert rows == [*(f"T{i}" for i in range(10)), "average", "average", "average"]
    intervals = [ln for ln in forest.get_lines() if ln.get_linewidth() == 4]
    assert len(intervals) == 3  # the three averages only: no per-task interval
    legend = [t.get_text() for t in forest.get_legend().get_texts()]
    assert legend[0] == "TC-LeWM − Raw LeWM (primary)" and len(legend) == 3
    # the tables' rows carry the same T0..T9 (their order is the figure's)
    from tclewm_rl.analysis.results_files import results_tables

    table = results_tables(many)
    assert "| T0 long/task_0 |" in table and "| T9 long/task_9 |" in table and "| average |" in table
    # two suites keep their names and every comparison per column
    assert [t.get_text() for t in bars2.get_xticklabels()] == ["spatial", "goal", "average"]
    assert len(forest2.get_yticklabels()) == 3 * 3
    assert len([ln for ln in forest2.get_lines() if ln.get_linewidth() == 4]) == 3 * 3
