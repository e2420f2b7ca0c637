"""Does a figure read at a glance? Overlapping or cut text, and legends over the data, from matplotlib's
own window extents.

:func:`layout_problems` draws a figure on its canvas and lists, in words, every place where

- a title, axis label, tick label, legend entry or annotation is cut by the canvas edge;
- two such texts overlap one another (e.g. tick labels running into each other, a p-value on a
  tick label, a legend on a title);
- a legend covers the data of its axes (a bar, a scatter point, a line's points, an image).

The tests render every figure of :mod:`tclewm_rl.analysis.plots` from a small fixture and require an
empty list; a user's own figure can be checked the same way.

Examples:
    >>> from matplotlib.figure import Figure
    >>> from matplotlib.backends.backend_agg import FigureCanvasAgg
    >>> fig = Figure(figsize=(3, 2), layout="constrained"); _ = FigureCanvasAgg(fig)
    >>> ax = fig.add_subplot(); _ = ax.plot([0, 1], [0, 1], label="line"); _ = ax.legend(loc="lower right")
    >>> layout_problems(fig)
    []
    >>> _ = ax.set_title("a title far too long for a figure this small, cut at both sides of it")
    >>> [p.split(":")[0] for p in layout_problems(fig)]
    ['cut by the canvas']
"""

from __future__ import annotations

import itertools

import numpy as np
from matplotlib.collections import Collection
from matplotlib.image import AxesImage
from matplotlib.legend import Legend
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle
from matplotlib.text import Text
from matplotlib.transforms import Bbox

__all__ = ["layout_problems"]


def _drawn_tick_labels(fig) -> tuple[set[int], set[int]]:
    """(every tick and axis label, the drawn ones) as sets of ``id``s: ticks outside the view keep
    their Text objects but are not drawn, nor is anything of an axis turned off."""
    every, drawn = set(), set()
    for ax in fig.axes:
        for axis in (getattr(ax, name, None) for name in ("xaxis", "yaxis", "zaxis")):
            if axis is None:
                continue
            for tick in axis.get_major_ticks() + axis.get_minor_ticks():
                every.update((id(tick.label1), id(tick.label2)))
            if not ax.axison:  # ax.axis("off"): neither ticks nor axis labels are drawn
                every.add(id(axis.label))
                continue
            for tick in axis._update_ticks():  # the ticks inside the view interval: the drawn ones
                drawn.update(id(t) for t in (tick.label1, tick.label2) if t.get_visible())
            drawn.add(id(axis.label))
    return every, drawn


def _describe(t: Text) -> str:
    text = " ".join(t.get_text().split())
    return repr(text if len(text) <= 40 else text[:37] + "...")


def _texts(fig, renderer) -> list[tuple[Text, Bbox]]:
    every, drawn = _drawn_tick_labels(fig)
    out = []
    for t in fig.findobj(Text):
        if not t.get_visible() or not t.get_text().strip():
            continue
        if id(t) in every and id(t) not in drawn:
            continue
        if t.axes is not None and t.axes.name == "3d" and id(t) in every:
            continue  # 3-D tick labels are placed by the projection; the 3-D plots here hide them
        out.append((t, t.get_window_extent(renderer)))
    return out


def _data_extents(ax, renderer) -> list[Bbox]:
    """Window extents of the data drawn in ``ax``: bars, images, and each point of lines/scatters."""
    boxes = []
    for p in ax.patches:
        if isinstance(p, Rectangle) and p.get_visible() and p.get_width() and p.get_height():
            boxes.append(p.get_window_extent(renderer))
    for im in ax.images:
        if isinstance(im, AxesImage) and im.get_visible():
            boxes.append(im.get_window_extent(renderer))
    points = []
    for line in ax.lines:
        if isinstance(line, Line2D) and line.get_visible() and line.get_transform().is_affine is not None:
            xy = np.column_stack(line.get_data(orig=False)).astype(float)
            if len(xy):
                points.append(line.get_transform().transform(xy))
    for c in ax.collections:
        if isinstance(c, Collection) and c.get_visible() and len(c.get_offsets()):
            points.append(c.get_offset_transform().transform(np.asarray(c.get_offsets(), dtype=float)))
    for xy in points:
        xy = xy[np.isfinite(xy).all(axis=1)]
        boxes.extend(Bbox.from_bounds(x - 1, y - 1, 2, 2) for x, y in xy)
    return boxes


def _overlap(a: Bbox, b: Bbox, tol: float) -> bool:
    return a.x0 + tol < b.x1 and b.x0 + tol < a.x1 and a.y0 + tol < b.y1 and b.y0 + tol < a.y1


def _outline(t: Text, bb: Bbox, renderer) -> np.ndarray:
    """The four corners [4, 2] of ``t``'s own rectangle in pixels. A slanted label's window extent is
    the upright box around it, which overlaps its neighbours' though the labels do not; the slanted
    rectangle has the same centre as that box, and the size of the text drawn upright."""
    angle = np.deg2rad(t.get_rotation() % 180)
    if np.isclose(np.sin(2 * angle), 0.0):
        return np.array([[bb.x0, bb.y0], [bb.x1, bb.y0], [bb.x1, bb.y1], [bb.x0, bb.y1]])
    rotation = t.get_rotation()
    t.set_rotation(0)
    upright = t.get_window_extent(renderer)
    t.set_rotation(rotation)
    w, h = upright.width / 2, upright.height / 2
    c, s = np.cos(angle), np.sin(angle)
    corners = np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) @ np.array([[c, s], [-s, c]])
    return corners + [(bb.x0 + bb.x1) / 2, (bb.y0 + bb.y1) / 2]


def _outlines_overlap(a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    """Separating-axis test of two convex quadrilaterals, ``tol`` pixels of shared depth allowed."""
    for poly in (a, b):
        for i in range(4):
            edge = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-edge[1], edge[0]]) / (np.hypot(*edge) or 1.0)
            pa, pb = a @ axis, b @ axis
            if pa.max() <= pb.min() + tol or pb.max() <= pa.min() + tol:
                return False
    return True


def layout_problems(fig, *, tol: float = 1.0) -> list[str]:
    """Every cut or overlapping text and every legend over data in ``fig``, in words (``[]``: none).

    Args:
        fig: a ``matplotlib.figure.Figure`` with a canvas (drawn here).
        tol: pixels two extents may share before they count as overlapping.
    """
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    canvas = fig.bbox
    problems = []
    texts = _texts(fig, renderer)
    for t, bb in texts:
        if (
            bb.x0 < canvas.x0 - tol
            or bb.y0 < canvas.y0 - tol
            or bb.x1 > canvas.x1 + tol
            or bb.y1 > canvas.y1 + tol
        ):
            problems.append(f"cut by the canvas: {_describe(t)}")
    outlines = [_outline(t, bb, renderer) for t, bb in texts]
    for (i, (t1, b1)), (j, (t2, b2)) in itertools.combinations(enumerate(texts), 2):
        if _overlap(b1, b2, tol) and _outlines_overlap(outlines[i], outlines[j], tol):
            problems.append(f"texts overlap: {_describe(t1)} and {_describe(t2)}")
    for leg in fig.findobj(Legend):
        ax = leg.axes
        if ax is None or not leg.get_visible():
            continue
        lb = leg.get_window_extent(renderer)
        if any(_overlap(lb, d, tol) for d in _data_extents(ax, renderer)):
            title = ax.get_title() or "an axes"
            problems.append(f"legend over the data: the legend of {title!r}")
    return problems
