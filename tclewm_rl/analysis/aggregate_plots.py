"""The rliable-style figure of every setting: IQM per arm, P(TC > Raw), and performance profiles.

Drawn from :func:`tclewm_rl.analysis.results_page.aggregate_inputs` (``scripts/readme_tables.py
--aggregate-figure PNG``): top left, each arm's interquartile mean with its stratified-bootstrap
95 % interval, one block of rows per setting; top right, the probability that a TC-LeWM unit beats
a Raw LeWM unit on the same task, with its interval and the 0.5 of no tendency; below, one panel
per setting with the share of units scoring above each success rate (with a pointwise band).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["draw_aggregates", "plot_aggregates"]

_COLORS = {"raw": "#1f77b4", "tc": "#d62728", "random": "#7f7f7f", "oracle": "#2ca02c"}


def _color(label: str, i: int) -> str:
    return _COLORS.get(label, f"C{i + 4}")


def plot_aggregates(inputs: Sequence[dict], path: str | Path) -> Path:
    """Draw the figure of ``inputs`` (one entry per setting) into ``path`` (PNG); returns it."""
    fig = draw_aggregates(inputs)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


def draw_aggregates(inputs: Sequence[dict]):
    """The figure of ``inputs`` as a matplotlib ``Figure`` (not attached to pyplot: nothing to close)."""
    from matplotlib.figure import Figure

    if not inputs:
        raise ValueError("no settings to draw: give at least one results record with a comparison")
    n = len(inputs)
    fig = Figure(figsize=(max(10.0, 3.0 * n), 7.6), layout="constrained")
    gs = fig.add_gridspec(2, 2 * n, height_ratios=[1.25, 1])
    ax_iqm = fig.add_subplot(gs[0, :n])
    ax_poi = fig.add_subplot(gs[0, n:])
    # IQM per arm, settings stacked from the top
    y, ticks, labels = 0.0, [], []
    for st in inputs:
        arms = st["summary"]["arms"]
        for i, (lab, e) in enumerate(arms.items()):
            v, (lo, hi) = 100 * e["iqm"]["value"], (100 * x for x in e["iqm"]["ci"])
            ax_iqm.plot([lo, hi], [-y, -y], lw=5, color=_color(lab, i), solid_capstyle="butt", alpha=0.6)
            ax_iqm.plot([v], [-y], "|", ms=12, mew=2, color="black")
            y += 1
        ticks.append(-(y - (len(arms) + 1) / 2))
        labels.append(st["name"].replace(", ", "\n", 1))
        y += 0.8
    ax_iqm.set_yticks(ticks, labels, fontsize=8)
    ax_iqm.set_xlabel("IQM of the unit success rates (%), 95 % interval", fontsize=9)
    ax_iqm.set_xlim(0, 100)
    ax_iqm.grid(axis="x", alpha=0.3)
    # P(TC > Raw)
    for j, st in enumerate(inputs):
        poi = st["summary"]["poi"]
        lo, hi = poi["ci"]
        ax_poi.plot([lo, hi], [-j, -j], lw=5, color="#555555", solid_capstyle="butt", alpha=0.6)
        ax_poi.plot([poi["value"]], [-j], "|", ms=12, mew=2, color="black")
    ax_poi.axvline(0.5, color="black", lw=0.8, ls="--")
    ax_poi.set_yticks(
        [-j for j in range(n)], [st["name"].replace(", ", "\n", 1) for st in inputs], fontsize=8
    )
    ax_poi.set_xlim(0, 1)
    ax_poi.set_ylim(-n + 0.5, 0.5)
    ax_poi.set_xlabel("P(a TC-LeWM unit beats a Raw LeWM unit on a task), 95 % interval", fontsize=9)
    ax_poi.grid(axis="x", alpha=0.3)
    # performance profiles
    handles = {}
    for j, st in enumerate(inputs):
        ax = fig.add_subplot(gs[1, 2 * j : 2 * j + 2])
        top = 0.0
        for i, (lab, e) in enumerate(st["summary"]["arms"].items()):
            prof = e["profile"]
            t = 100 * np.asarray(prof["taus"])
            (line,) = ax.plot(t, prof["value"], color=_color(lab, i), lw=1.5)
            handles.setdefault(st["display"][lab], line)
            ax.fill_between(t, prof["lo"], prof["hi"], color=_color(lab, i), alpha=0.15, lw=0)
            nz = np.nonzero(np.asarray(prof["value"]) > 0)[0]
            top = max(top, t[nz[-1] + 1] if nz.size and nz[-1] + 1 < t.size else 100.0)
        ax.set_xlim(0, min(100.0, top + 5))
        ax.set_ylim(0, 1.02)
        ax.set_title(st["name"], fontsize=9)
        ax.set_xlabel("success rate τ (%)", fontsize=8)
        if j == 0:
            ax.set_ylabel("share of units > τ", fontsize=8)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
    # one legend for every panel, below them: no panel's data sits under it
    fig.legend(list(handles.values()), list(handles), loc="outside lower center", ncol=len(handles),
               fontsize=8, frameon=False)  # fmt: skip
    fig.suptitle(
        "Secondary summaries over the units (rliable's definitions; descriptive, not tests)", fontsize=10
    )
    return fig
