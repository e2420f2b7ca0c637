"""Figures of the analyses, written as PNG files.

Every function builds its own ``matplotlib.figure.Figure`` on the Agg canvas (no pyplot, no global
backend switch), writes ``path`` and returns it, so it is safe in headless workers and tests.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from matplotlib.ticker import NullFormatter

from tclewm_rl.analysis.latent_stats import latent_norms
from tclewm_rl.analysis.variance import normalized_progress

__all__ = [
    "plot_mc_heatmap",
    "plot_mc_delta_ep",
    "plot_norm_histograms",
    "plot_task_pca",
    "plot_attention_overlay",
    "plot_comparison",
]


def _new_figure(figsize) -> Figure:
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)
    return path


def plot_mc_heatmap(result, path) -> Path:
    """Fig. 2(a): ``L_Raw`` over the (var(c), var(eps)) plane with its minimum marked.

    Args:
        result: a :class:`~tclewm_rl.analysis.monte_carlo.MonteCarloResult`.
        path: output PNG.
    """
    var_c = np.asarray(result.var_c)
    var_eps = np.asarray(result.var_eps)
    loss = result.loss.numpy().T  # [E, C]: var_eps on the y axis
    fig = _new_figure((5.2, 4.2))
    ax = fig.add_subplot()
    dc = (var_c[1] - var_c[0]) / 2 if len(var_c) > 1 else 0.05
    de = (var_eps[1] - var_eps[0]) / 2 if len(var_eps) > 1 else 0.05
    extent = (var_c[0] - dc, var_c[-1] + dc, var_eps[0] - de, var_eps[-1] + de)
    # Log colour scale: L spans ~0.5 to ~8 and the interesting structure sits near the minimum.
    norm = LogNorm(vmin=float(loss.min()), vmax=float(loss.max()))
    im = ax.imshow(loss, origin="lower", aspect="auto", extent=extent, cmap="viridis", norm=norm)
    if len(var_c) > 1 and len(var_eps) > 1 and loss.max() > loss.min():
        levels = np.geomspace(loss.min() * 1.02, loss.max(), 12)
        ax.contour(var_c, var_eps, loss, levels=levels, colors="white", linewidths=0.4, alpha=0.6)
    ax.plot(
        result.argmin_var_c,
        result.argmin_var_eps,
        marker="*",
        color="red",
        markersize=14,
        markeredgecolor="white",
        label=f"min at var(c)={result.argmin_var_c:.2f}, var(ε)={result.argmin_var_eps:.2f}",
    )
    ax.set_xlabel("var(c)")
    ax.set_ylabel("var(ε)")
    lam = f"{result.config.lam:.2g}"
    ax.set_title(r"$L_\mathrm{Raw} = \mathrm{var}(\varepsilon) + " + lam + r"\,\mathrm{EP}(x)$")
    ax.legend(loc="upper right", fontsize=7)
    cb = fig.colorbar(im, ax=ax, label=r"$L_\mathrm{Raw}$")
    cb.set_ticks(
        np.geomspace(norm.vmin, norm.vmax, 6),
        labels=[f"{v:.2f}" for v in np.geomspace(norm.vmin, norm.vmax, 6)],
    )
    cb.ax.yaxis.set_minor_formatter(NullFormatter())
    return _save(fig, path)


def plot_mc_delta_ep(result, path) -> Path:
    """Fig. 2(b): Delta EP relative to var(c) = 0 at fixed var(eps), for x and for its residual."""
    fig = _new_figure((4.6, 3.6))
    ax = fig.add_subplot()
    ax.plot(result.fig_b_var_c, result.delta_ep_latent.numpy(), "o-", ms=3, label=r"$x = c + \varepsilon$")
    ax.plot(
        result.fig_b_var_c,
        result.delta_ep_residual.numpy(),
        "s-",
        ms=3,
        label=r"centred residual $\varepsilon$",
    )
    ax.axhline(0.0, color="gray", lw=0.6)
    ax.set_xlabel("var(c)")
    ax.set_ylabel(r"$\Delta L_\mathrm{EP}$ (vs var(c) = 0)")
    v, w = result.config.fig_b_var_eps, result.config.window
    ax.set_title(f"var(ε) = {v:.2f} before centring ({(w - 1) / w * v:.3f} after, W = {w})", fontsize=9)
    ax.legend()
    return _save(fig, path)


def plot_norm_histograms(latents: Mapping[str, np.ndarray], path, *, bins: int = 60) -> Path:
    """Latent norm histograms: (a) ``||z|| / sqrt(D)`` and (b) ``||z|| / mean ||z||``.

    Args:
        latents: label -> latents [N, D] (e.g. ``{"Raw LeWM": z_raw, "TC-LeWM": z_tc}``).
        path: output PNG.
    """
    fig = _new_figure((8.4, 3.4))
    ax_a, ax_b = fig.subplots(1, 2)
    for label, z in latents.items():
        dim_norm, mean_norm = latent_norms(z)
        ax_a.hist(dim_norm, bins=bins, density=True, histtype="stepfilled", alpha=0.45, label=label)
        ax_b.hist(mean_norm, bins=bins, density=True, histtype="stepfilled", alpha=0.45, label=label)
    ax_a.axvline(1.0, color="k", ls="--", lw=0.8, label="N(0, I) reference")
    ax_a.set_xlabel(r"$\|z_t\| / \sqrt{D}$")
    ax_b.set_xlabel(r"$\|z_t\| / \overline{\|z\|}$")
    for ax, t in ((ax_a, "(a) dimension-normalised"), (ax_b, "(b) mean-normalised")):
        ax.set_ylabel("density")
        ax.set_title(t)
        ax.legend(fontsize=7)
    return _save(fig, path)


def plot_task_pca(
    z,
    task,
    episode,
    step,
    path,
    *,
    task_names: Mapping[int, str] | None = None,
    max_tasks: int = 10,
    ncols: int = 5,
) -> Path:
    """Per-task 3-D PCA of the latents, points coloured by normalised within-episode progress.

    PCA is fitted separately on each task's frames (paper, "Per-task PCA visualization").

    Args:
        z: latents [N, D]; task, episode, step: [N] integer ids / step indices (see
            :mod:`tclewm_rl.analysis`).
        path: output PNG.
        task_names: optional titles per task id.
        max_tasks: at most this many tasks (smallest ids first).
    """
    from sklearn.decomposition import PCA

    z = np.asarray(z, dtype=np.float64)
    task = np.asarray(task)
    progress = normalized_progress(episode, step)
    tasks = np.unique(task)[:max_tasks]
    ncols = min(ncols, len(tasks))
    nrows = int(np.ceil(len(tasks) / ncols))
    fig = _new_figure((3.0 * ncols, 2.9 * nrows))
    sc = None
    for i, tid in enumerate(tasks):
        ax = fig.add_subplot(nrows, ncols, i + 1, projection="3d")
        sel = task == tid
        k = min(3, z.shape[1], int(sel.sum()))
        pcs = np.zeros((int(sel.sum()), 3))
        pcs[:, :k] = PCA(n_components=k).fit_transform(z[sel])
        sc = ax.scatter(pcs[:, 0], pcs[:, 1], pcs[:, 2], c=progress[sel], cmap="viridis", s=3, vmin=0, vmax=1)
        title = task_names.get(int(tid), f"task {tid}") if task_names else f"task {tid}"
        ax.set_title(title, fontsize=8)
        ax.set_xticklabels([])
        ax.set_yticklabels([])
        ax.set_zticklabels([])
    if sc is not None:
        fig.colorbar(sc, ax=fig.axes, shrink=0.6, label="normalised progress")
    return _save(fig, path)


def plot_attention_overlay(
    images: Mapping[str, np.ndarray], maps: Mapping[str, np.ndarray], path, *, alpha=0.5
):
    """Attention maps upsampled onto their camera images, one panel per view.

    Args:
        images: view name -> uint8 image [H, W, 3] (or [3, H, W]).
        maps: view name -> attention grid [gh, gw] (e.g. from
            :func:`~tclewm_rl.analysis.attention.attention_rollout`), any non-negative scale.
        path: output PNG.
        alpha: weight of the heat map in the blend.
    """
    from tclewm_rl.analysis.attention import upsample_map

    names = list(images)
    fig = _new_figure((3.2 * len(names), 3.3))
    axes = np.atleast_1d(fig.subplots(1, len(names)))
    for ax, name in zip(axes, names):
        img = np.asarray(images[name])
        if img.ndim == 3 and img.shape[0] == 3 and img.shape[-1] != 3:
            img = img.transpose(1, 2, 0)
        heat = upsample_map(maps[name], img.shape[:2])
        ax.imshow(img)
        ax.imshow(heat, cmap="jet", alpha=alpha, extent=(-0.5, img.shape[1] - 0.5, img.shape[0] - 0.5, -0.5))
        ax.set_title(name)
        ax.axis("off")
    return _save(fig, path)


_ARM_COLORS = {"raw": "#4c72b0", "tc": "#dd8452", "random": "#8c8c8c", "oracle": "#55a868"}


def _arm_color(label: str, i: int) -> str:
    base = label.split("_")[0]
    return _ARM_COLORS.get(base, f"C{i % 10}")


def plot_comparison(results: Mapping, path) -> Path:
    """The comparison's result at a glance, from ``compare.py``'s ``results.json``.

    Left: success per arm in every suite and on average; the bar is the mean over training seeds,
    each dot one seed. Right: every difference of ``results["statistics"]["comparisons"]`` (TC − Raw,
    trained − random) per column, with its 95 % CI and p (:func:`tclewm_rl.analysis.stats.compare_arms`:
    the seed-level t interval with >= 2 training seeds per arm, else the rollouts-only bootstrap), in
    percentage points; an entry of results format <= 5 with a Welch interval beside its CI shows it
    as a thin line.

    Examples:
        >>> arm = {"mean": 0.4, "std": 0.0, "n_seeds": 1, "per_seed": [0.4], "rollouts": 200, "successes": 80}
        >>> e = {"delta": 0.1, "ci": [0.02, 0.18], "p": 0.04, "welch": None}
        >>> res = {"suites": ["spatial"], "variants": [{"label": "tc", "display": "TC"},
        ...        {"label": "random", "display": "Random"}],
        ...        "statistics": {"arms": {"tc": {"spatial": arm, "avg": arm},
        ...                                "random": {"spatial": arm, "avg": arm}},
        ...                       "comparisons": [{"a": "tc", "b": "random", "spatial": e, "avg": e}]}}
        >>> import tempfile, os
        >>> plot_comparison(res, os.path.join(tempfile.mkdtemp(), "r.png")).name
        'r.png'
    """
    suites = list(results["suites"])
    cols = [*suites, "avg"] if len(suites) > 1 else suites
    # many columns (the single-task setting's ten tasks): T0, T1, ... in the tables' order, as the
    # paper's Table 1, and on the right the first comparison per column with every average
    from tclewm_rl.analysis.results_files import MANY_STRATA

    many = len(suites) > MANY_STRATA
    col_names = ([f"T{i}" for i in range(len(suites))] if many else suites) + (
        ["average"] if len(suites) > 1 else []
    )
    display = {v["label"]: v.get("display", v["label"]) for v in results["variants"]}
    arms = results["statistics"]["arms"]
    labels = [lab for lab in display if lab in arms]
    comps = results["statistics"]["comparisons"]
    fig = _new_figure((14, 5.2) if many else (11, 4.2))
    ax, axd = fig.subplots(1, 2, width_ratios=[1.6 if many else 1.25, 1])
    width = 0.8 / max(len(labels), 1)
    for i, lab in enumerate(labels):
        color = _arm_color(lab, i)
        for j, col in enumerate(cols):
            e = arms[lab].get(col)
            if not e:
                continue
            x = j + (i - (len(labels) - 1) / 2) * width
            ax.bar(
                x,
                100 * e["mean"],
                width * 0.9,
                color=color,
                alpha=0.75,
                label=display[lab] if j == 0 else None,
            )
            pts = 100 * np.asarray(e["per_seed"], dtype=float)
            ax.scatter(np.full(pts.shape, x), pts, s=12, color="black", zorder=3)
    ax.set_xticks(range(len(cols)), col_names)
    ax.set_ylabel("success rate (%)")
    ax.set_title("success per arm (bar: mean over seeds, dots: seeds)", fontsize=10)
    top = max((100 * max(e["per_seed"]) for lab in labels for e in arms[lab].values() if e), default=100)
    if many:  # the legend below the axis: the bars may reach the top in any column
        ax.set_ylim(0, 100)
        ax.set_xlabel("task (T0, T1, ...: the tables' order)")
        ax.legend(
            fontsize=8, frameon=False, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=len(labels)
        )
    else:
        ax.set_ylim(0, min(100, 1.3 * top + 2))  # room for the legend above the bars
        ax.legend(fontsize=8, frameon=False, loc="upper left", ncol=2)
    ax.grid(axis="y", alpha=0.3)
    rows = [(c, col, name) for c in comps for col, name in zip(cols, col_names) if c.get(col)]
    if many:
        rows = [r for r in rows if r[0] is comps[0] and r[1] != "avg"] + [r for r in rows if r[1] == "avg"]
    for k, (c, col, _name) in enumerate(rows):
        e = c[col]
        y = len(rows) - 1 - k
        lo, hi = (100 * v for v in e["ci"])
        axd.plot([lo, hi], [y, y], lw=4, color=_arm_color(c["a"], 0), solid_capstyle="butt")
        right = hi
        if e.get("welch"):
            wl, wh = (100 * v for v in e["welch"]["ci"])
            axd.plot([wl, wh], [y, y], lw=1, color="black")
            right = max(hi, wh)
        axd.plot(100 * e["delta"], y, "o", color="black", ms=4)
        axd.annotate(
            f"p={e['p']:.2g}", (right, y), xytext=(4, 0), textcoords="offset points", va="center", fontsize=7
        )
    ticks = [f"{display[c['a']]} − {display[c['b']]}, {name}" for c, _, name in rows]
    axd.set_yticks(range(len(rows)), ticks[::-1], fontsize=7)
    axd.axvline(0, color="black", lw=0.8, ls="--")
    axd.set_xlabel("Δ success (percentage points)")
    # two short lines: the long tick labels push this axis right, and one long line ran off the figure
    methods = {c[col].get("method") for c, col, _ in rows}
    titles = {"seed level": "seed level: t over training seeds", "rollouts only": "rollouts only (one seed)"}
    # results format <= 5 entries have no method: their CI was the stratified bootstrap
    what = titles.get(next(iter(methods), None), "thick: stratified bootstrap; thin: Welch t over seeds")
    what = what if len(methods) <= 1 else "seed level where >= 2 seeds, else rollouts only"
    axd.set_title(f"Δ with 95 % intervals and p\n{what}", fontsize=9)
    axd.grid(axis="x", alpha=0.3)
    axd.margins(x=0.25)  # room for the p-values right of the intervals
    return _save(fig, path)
