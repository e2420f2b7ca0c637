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
from matplotlib.lines import Line2D
from matplotlib.ticker import NullFormatter

from tclewm_rl.analysis.anova import FACTORS
from tclewm_rl.analysis.inference import holm
from tclewm_rl.analysis.latent_stats import latent_norms
from tclewm_rl.analysis.variance import normalized_progress

__all__ = [
    "plot_mc_heatmap",
    "plot_mc_delta_ep",
    "plot_norm_histograms",
    "plot_task_pca",
    "plot_attention_overlay",
    "plot_comparison",
    "plot_summary",
]


def _wrap(text: str, width: int) -> str:
    """``text`` broken after ``_``, ``/`` or spaces into lines of at most ``width`` characters (task
    names are long; cut at a fixed length, two of them read the same)."""
    import re

    lines, line = [], ""
    for token in re.findall(r"[^_/ ]*[_/ ]?", text):
        if line and len(line) + len(token) > width:
            lines.append(line.rstrip())
            line = ""
        line += token
    lines.append(line.rstrip())
    return "\n".join(ln for ln in lines if ln) or text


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
    # below the axes: inside, it covered the map's upper right corner
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), fontsize=7, frameon=False)
    cb = fig.colorbar(im, ax=ax, label=r"$L_\mathrm{Raw}$ (log colour scale)")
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
        ax.set_title(_wrap(title, 34), fontsize=8)
        ax.set_xticklabels([])
        ax.set_yticklabels([])
        ax.set_zticklabels([])
        # the projection has no units worth a tick; the axes still need names (labelpad: no ticks)
        for axis, name in zip((ax.xaxis, ax.yaxis, ax.zaxis), ("PC1", "PC2", "PC3")):
            axis.set_label_text(name, fontsize=7)
            axis.labelpad = -12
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
    fig = _new_figure((3.2 * len(names) + 0.8, 3.3))
    axes = np.atleast_1d(fig.subplots(1, len(names)))
    heat_im = None
    for ax, name in zip(axes, names):
        img = np.asarray(images[name])
        if img.ndim == 3 and img.shape[0] == 3 and img.shape[-1] != 3:
            img = img.transpose(1, 2, 0)
        heat = upsample_map(maps[name], img.shape[:2])
        heat = heat / max(float(heat.max()), 1e-12)  # one scale for every view: its own maximum = 1
        ax.imshow(img)
        extent = (-0.5, img.shape[1] - 0.5, img.shape[0] - 0.5, -0.5)
        heat_im = ax.imshow(heat, cmap="jet", alpha=alpha, extent=extent, vmin=0.0, vmax=1.0)
        ax.set_title(name)
        ax.axis("off")
    fig.colorbar(heat_im, ax=list(axes), shrink=0.8, label="attention rollout (view max = 1)")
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
    fig = _new_figure((14, 5.0) if many else (12, 4.6))
    ax, axd = fig.subplots(1, 2, width_ratios=[1.6 if many else 1.2, 1])
    _success_bars(ax, arms, labels, display, cols, col_names, many)
    _difference_rows(axd, comps, display, cols, col_names, many)
    return _save(fig, path)


def _nice_top(value: float) -> float:
    """The y limit of a success axis: the next multiple of 10 above ``value`` (percent), at most 100."""
    return float(min(100.0, 10.0 * np.ceil((value + 2.0) / 10.0)))


def _success_bars(ax, arms, labels, display, cols, col_names, many) -> None:
    width = 0.8 / max(len(labels), 1)
    top = 0.0
    for i, lab in enumerate(labels):
        color = _arm_color(lab, i)
        for j, col in enumerate(cols):
            e = arms[lab].get(col)
            if not e:
                continue
            x = j + (i - (len(labels) - 1) / 2) * width
            bar_label = display[lab] if j == 0 else None
            ax.bar(x, 100 * e["mean"], width * 0.9, color=color, alpha=0.75, label=bar_label)
            pts = 100 * np.asarray(e["per_seed"], dtype=float)
            # clip_on=False: a seed at 0 % stays visible on the axis line instead of half hidden
            ax.scatter(np.full(pts.shape, x), pts, s=10, color="black", zorder=3, clip_on=False)
            top = max(top, float(pts.max(initial=0.0)), 100 * e["mean"])
    ax.set_xticks(range(len(cols)), col_names)
    ax.set_ylabel("success rate (%)")
    ax.set_title("success per arm (bar: mean over seeds; dot: one seed)", fontsize=10)
    upper = _nice_top(top)
    ax.set_ylim(-0.02 * upper, upper)  # the axis only as high as the data: small rates stay readable
    if many:
        ax.set_xlabel("task (T0, T1, ...: the tables' order)")
    # below the axis, outside it: inside, the legend covered bars and their seed dots
    ax.legend(
        fontsize=8,
        frameon=False,
        loc="upper center",
        bbox_to_anchor=(0.5, -0.16 if many else -0.09),
        ncol=len(labels),
    )
    ax.grid(axis="y", alpha=0.3)


def _difference_rows(axd, comps, display, cols, col_names, many) -> None:
    """Every difference with its 95 % interval and p, one colour per comparison (the legend names
    them; the first is the primary one). With many columns (single-task: two seeds per task) the
    per-task differences are drawn as points without an interval or p: a t interval on 1–2 degrees
    of freedom says nothing, and only the average is tested."""
    rows = []  # (comparison index, column, column name, with interval)
    for ci, c in enumerate(comps):
        for col, name in zip(cols, col_names):
            if not c.get(col):
                continue
            if many and col != "avg":
                if ci == 0:
                    rows.append((ci, col, name, False))
            else:
                rows.append((ci, col, name, True))
    if many:  # the primary's tasks first, then every comparison's average
        rows = [r for r in rows if not r[3]] + [r for r in rows if r[3]]
    # p only where the tables give one: on the tested column (the average, or the one suite); the
    # first comparison is the primary, the others are Holm-adjusted over the setting's comparisons
    # (as tclewm_rl.analysis.results_files does)
    tested = "avg" if "avg" in cols else cols[-1]
    family = [c[tested]["p"] for c in comps if c.get(tested) and c[tested].get("p") is not None]
    adjusted = holm(family) if len(family) == len(comps) and len(comps) > 1 else None
    colors = [_COMPARISON_COLORS[i % len(_COMPARISON_COLORS)] for i in range(len(comps))]
    xs = []
    for k, (ci, col, _name, with_interval) in enumerate(rows):
        e = comps[ci][col]
        y = len(rows) - 1 - k
        d = 100 * e["delta"]
        xs.append(d)
        if with_interval:
            lo, hi = (100 * v for v in e["ci"])
            axd.plot([lo, hi], [y, y], lw=4, color=colors[ci], solid_capstyle="butt")
            right = hi
            if e.get("welch"):
                wl, wh = (100 * v for v in e["welch"]["ci"])
                axd.plot([wl, wh], [y, y], lw=1, color="black")
                right = max(hi, wh)
            xs += [lo, right]
            if col == tested and e.get("p") is not None:
                text = f"Holm p={adjusted[ci]:.2g}" if adjusted is not None and ci > 0 else f"p={e['p']:.2g}"
                axd.annotate(
                    text, (right, y), xytext=(4, 0), textcoords="offset points", va="center", fontsize=7
                )
        axd.plot(d, y, "o", color="black" if with_interval else colors[ci], ms=4)
    names = [name if with_interval or not many else name for _, _, name, with_interval in rows]
    axd.set_yticks(range(len(rows)), names[::-1], fontsize=8)
    axd.axvline(0, color="black", lw=0.8, ls="--")
    axd.set_xlabel("Δ success (percentage points)")
    if xs:
        lo, hi = min(xs + [0.0]), max(xs + [0.0])
        pad = 0.08 * (hi - lo) + 1.0
        axd.set_xlim(lo - pad, hi + 0.3 * (hi - lo) + 3.0)  # room right of the intervals for the p-values
    methods = {comps[ci][col].get("method") for ci, col, _, w in rows if w}
    titles = {"seed level": "seed-level t over training seeds", "rollouts only": "rollouts only (one seed)"}
    what = titles.get(next(iter(methods), None), "stratified bootstrap (thin: Welch t over seeds)")
    what = what if len(methods) <= 1 else "seed level where >= 2 seeds, else rollouts only"
    extra = ["per task: Δ of the means only (no interval on 2 seeds)"] if many else []
    if tested == "avg":
        extra.append("p on the averages only")
    axd.set_title("\n".join(["Δ with 95 % intervals and p", what, *extra]), fontsize=9)  # a line each: fits
    axd.grid(axis="x", alpha=0.3)
    handles = [Line2D([], [], color=colors[i], lw=4) for i in range(len(comps))]
    names = [
        f"{display[c['a']]} − {display[c['b']]}" + (" (primary)" if i == 0 and len(comps) > 1 else "")
        for i, c in enumerate(comps)
    ]
    axd.legend(
        handles,
        names,
        fontsize=7,
        frameon=False,
        loc="upper center",
        bbox_to_anchor=(0.5, -0.16 if many else -0.12),
        ncol=1 if len(comps) > 2 else len(comps),
    )


_COMPARISON_COLORS = ("#c44e52", "#4c72b0", "#dd8452", "#55a868", "#8172b3", "#937860")


def plot_summary(details: Mapping[str, dict], path) -> Path:
    """Bar charts of the report's main numbers, checkpoints side by side (paper Fig. 3(a-c)).

    (a) residual share var(r)/var(z) of the variance allocation, (b) content-attribution shares,
    (c) held-out decodability per quantity and derivative order.

    Args:
        details: label -> the ``details[label]`` entry of ``report.json`` (:func:`analyze_latents`).
        path: output PNG.
    """
    labels = list(details)
    fig = _new_figure((13.0, 4.0))
    ax_a, ax_b, ax_c = fig.subplots(1, 3, width_ratios=[1.0, 1.4, 2.6])
    width = 0.8 / max(1, len(labels))

    def bars(ax, groups, value, title, ylabel):
        x = np.arange(len(groups))
        for i, lab in enumerate(labels):
            v = [value(details[lab], g) for g in groups]
            ax.bar(x + (i - (len(labels) - 1) / 2) * width, np.nan_to_num(v), width, label=lab, color=f"C{i}")
        # more than two groups: slanted, or the longer names ("trajectory", "unexplained") touch
        slant = len(groups) > 2
        ax.set_xticks(
            x,
            groups,
            rotation=35 if slant else 0,
            ha="right" if slant else "center",
            rotation_mode="anchor",
            fontsize=8,
        )
        ax.set_title(title, fontsize=10)
        ax.set_ylabel(ylabel)

    va_groups = [
        g
        for g in ("consecutive", "training_stride")
        if all(g in d["variance_allocation"] for d in details.values())
    ]
    bars(
        ax_a,
        [g.replace("_", " ") for g in va_groups],
        lambda d, g: d["variance_allocation"][g.replace(" ", "_")]["residual_share"],
        "(a) residual share",
        "var(r) / var(z)",
    )
    bars(
        ax_b,
        list(FACTORS),
        lambda d, g: d["content_attribution"]["shares"][g],
        "(b) content attribution",
        "variance share",
    )
    first = details[labels[0]]["decodability"]
    dec_groups = [f"{t}/{o}" for t in first for o in first[t]]
    bars(
        ax_c, dec_groups, lambda d, g: d["decodability"][g.split("/")[0]][g.split("/")[1]]["pearson"],
        "(c) linear decodability (held out)", "Pearson r",
    )  # fmt: skip
    # one legend for the three panels (the same checkpoints in each), above them
    handles, names = ax_a.get_legend_handles_labels()
    fig.legend(
        handles, names, loc="outside upper center", ncol=max(1, len(labels)), fontsize=8, frameon=False
    )
    return _save(fig, path)


def _save_fig(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)
    return path
