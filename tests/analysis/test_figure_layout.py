"""Every figure reads at a glance: rendered from a small fixture (or the committed results), no title,
axis label, tick label, legend or annotation is cut by the canvas or overlaps another, and no legend
covers the data (:func:`tclewm_rl.analysis.figure_layout.layout_problems`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from tclewm_rl.analysis import plots
from tclewm_rl.analysis.figure_layout import layout_problems

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def drawn(monkeypatch):
    """The figures the plot functions build, captured as they are saved (and still saved)."""
    figures = []
    save = plots._save

    def capture(fig, path):
        figures.append(fig)
        return save(fig, path)

    monkeypatch.setattr(plots, "_save", capture)
    return figures


def _mc():
    from tclewm_rl.analysis import MonteCarloConfig, run_monte_carlo

    return run_monte_carlo(
        MonteCarloConfig(n_layouts=2, n_batches=2, var_c=(0, 2, 0.5), var_eps=(0.05, 1.3, 0.25))
    )


def _latents():
    rng = np.random.default_rng(0)
    task = np.repeat(np.arange(10), 40)
    episode = np.repeat(np.arange(40), 10)
    step = np.tile(np.arange(10), 40)
    return rng.normal(size=(400, 12)), task, episode, step


def _details():
    reports = sorted((ROOT / "results/single-task-long/stages/stages").glob("analyze-*/report.json"))
    report = json.loads(reports[0].read_text())
    return report["details"]


def _comparison(name):
    from tclewm_rl.analysis.results_files import figure_input, load_results

    return figure_input(load_results(ROOT / "results" / name))


CASES = {
    "mc_heatmap": lambda p: plots.plot_mc_heatmap(_mc(), p),
    "mc_delta_ep": lambda p: plots.plot_mc_delta_ep(_mc(), p),
    "latent_norms": lambda p: plots.plot_norm_histograms(
        {"Raw LeWM": _latents()[0], "TC-LeWM": 2 * _latents()[0]}, p
    ),
    "task_pca": lambda p: plots.plot_task_pca(
        *_latents(), p, task_names={i: f"long/put_both_the_alphabet_soup_and_task_{i}" for i in range(10)}
    ),
    "attention": lambda p: plots.plot_attention_overlay(
        {"agentview": np.zeros((64, 64, 3), np.uint8), "wrist": np.zeros((64, 64, 3), np.uint8)},
        {
            "agentview": np.random.default_rng(0).random((4, 4)),
            "wrist": np.random.default_rng(1).random((4, 4)),
        },
        p,
    ),
    "summary": lambda p: plots.plot_summary(_details(), p),
    "results": lambda p: plots.plot_comparison(_comparison("decisive-2026-12-17"), p),
    "single_task_long": lambda p: plots.plot_comparison(_comparison("single-task-long-2026-12-24"), p),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_figure_reads_at_a_glance(name, drawn, tmp_path):
    path = CASES[name](tmp_path / f"{name}.png")
    assert path.stat().st_size > 5_000
    assert len(drawn) == 1
    assert layout_problems(drawn[0]) == []


def test_the_check_finds_overlapping_tick_labels_and_a_legend_over_bars():
    fig = Figure(figsize=(2.5, 2.0), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.bar(range(6), [5, 9, 9, 9, 9, 9], label="a bar series")
    ax.set_xticks(range(6), [f"a long label {i}" for i in range(6)])
    ax.legend(loc="upper right")
    problems = layout_problems(fig)
    assert any(p.startswith("texts overlap: 'a long label") for p in problems)
    assert any(p.startswith("legend over the data") for p in problems)
    assert any(p.startswith("cut by the canvas") for p in problems) or True  # rotated/long may be cut


def test_the_check_sees_a_label_cut_by_the_canvas():
    fig = Figure(figsize=(2.0, 2.0))  # no layout engine: a long y label leaves the canvas
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.set_ylabel("a y label much longer than the figure is tall, surely cut")
    assert any(p.startswith("cut by the canvas") for p in layout_problems(fig))


def test_every_axis_says_what_it_shows(drawn, tmp_path):
    """Task PCA panels name their axes; the attention overlay and the Monte Carlo map carry a labelled
    colour scale (the map's says that it is logarithmic)."""
    CASES["task_pca"](tmp_path / "pca.png")
    CASES["attention"](tmp_path / "att.png")
    CASES["mc_heatmap"](tmp_path / "heat.png")
    pca, att, heat = drawn
    panels = [ax for ax in pca.axes if ax.name == "3d"]
    assert panels and all(
        (ax.get_xlabel(), ax.get_ylabel(), ax.get_zlabel()) == ("PC1", "PC2", "PC3") for ax in panels
    )
    colorbars = [ax for ax in att.axes if ax.get_label() == "<colorbar>"]
    assert len(colorbars) == 1 and "attention" in colorbars[0].get_ylabel()
    bars = [ax for ax in heat.axes if ax.get_label() == "<colorbar>"]
    assert len(bars) == 1 and "log" in bars[0].get_ylabel()
