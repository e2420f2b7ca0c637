"""Rollout videos: the camera views side by side under a caption that reads at a glance.

Above the frames, on a dark bar and never over the image: the label (the task; wrapped, never cut
mid-word), the time step and the outcome (``running``, ``SUCCESS`` in green, ``FAIL`` in red at the
last frame), and each panel's name over its panel (``agentview``, ``wrist``, ``goal agentview``, ...).
The text is drawn once, anti-aliased, at a size that follows the panel's (about 12 px high at the
default 3× scale of 64 px frames).
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase

from tclewm_rl import keys

__all__ = ["episode_frames", "text_lines", "write_video"]

_FONT_HEIGHT_PX = 22  # cv2.FONT_HERSHEY_SIMPLEX at font scale 1: cap height about 22 px
_BAR_BG = (24, 24, 24)
_TEXT = (235, 235, 235)
_GREEN = (60, 210, 60)
_RED = (235, 70, 70)


def episode_frames(ep: TensorDictBase, cameras: Sequence[str]) -> tuple[list[torch.Tensor], torch.Tensor]:
    """The views of one collected episode ``ep`` [T] as ``[T + 1, 3, H, W]`` each (every observation
    and the final one), with the success flag per frame ``[T + 1]`` (false at the first)."""
    views = []
    for c in cameras:
        obs = ep.get((keys.PIXELS, c))  # [T, 3, H, W]: observation at each step
        last = ep.get((keys.NEXT, keys.PIXELS, c))[-1:]  # the final observation
        views.append(torch.cat([obs, last]))
    success = ep.get((keys.NEXT, keys.SUCCESS)).reshape(ep.shape[0], -1).any(-1)
    success = torch.cat([success[:1].new_zeros(1), success])
    return views, success


def text_lines(text: str, width_px: int, font_scale: float) -> list[str]:
    """``text`` in lines that each fit ``width_px`` at ``font_scale``, broken after ``_``, ``/`` or a
    space (task names are long; a word longer than a line is broken where it must)."""
    import cv2

    def fits(s: str) -> bool:
        return cv2.getTextSize(s, cv2.FONT_HERSHEY_SIMPLEX, font_scale, 1)[0][0] <= width_px

    lines, line = [], ""
    for token in re.findall(r"[^_/ ]*[_/ ]?", text):
        if not token:
            continue
        if fits(line + token):
            line += token
            continue
        if line:
            lines.append(line.rstrip())
        line = ""
        for ch in token:  # a token wider than the line: broken by characters
            if line and not fits(line + ch):
                lines.append(line)
                line = ""
            line += ch
    if line.strip():
        lines.append(line.rstrip())
    return lines or [""]


def _put(img, text, x, y, font_scale, color) -> None:
    import cv2

    cv2.putText(img, text, (int(x), int(y)), cv2.FONT_HERSHEY_SIMPLEX, font_scale, color, 1, cv2.LINE_AA)


def _caption(width: int, panel_w: int, label: str, names: Sequence[str], font_scale: float):
    """The constant part of the caption bar, and the baseline y of its status line."""
    import cv2

    line_h = int(_FONT_HEIGHT_PX * font_scale * 1.6) + 2
    lines = text_lines(label, width - 8, font_scale) if label else []
    rows = len(lines) + 1 + (1 if names else 0)  # label lines, the status line, the panel names
    bar = np.zeros((rows * line_h + 4, width, 3), np.uint8)
    bar[:] = _BAR_BG
    y = line_h - 4
    for ln in lines:
        _put(bar, ln, 4, y, font_scale, _TEXT)
        y += line_h
    status_y = y
    y += line_h
    if names:
        small = font_scale * 0.85
        for i, name in enumerate(names):
            text = text_lines(name, panel_w - 6, small)[0]
            w = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, small, 1)[0][0]
            _put(bar, text, i * panel_w + (panel_w - w) / 2, y, small, (190, 190, 190))
    return bar, status_y


def write_video(
    path: str | os.PathLike,
    views: Sequence[torch.Tensor],
    success: torch.Tensor,
    *,
    fps: int = 20,
    scale: int = 3,
    label: str = "",
    view_names: Sequence[str] | None = None,
) -> Path:
    """Write an mp4 of the camera ``views`` (each uint8 [T, 3, H, W]) side by side, under a caption
    with ``label``, the step, the per-frame success flag ``success`` [T], and ``view_names`` over the
    panels.

    Examples:
        >>> import tempfile
        >>> v = torch.zeros(4, 3, 16, 16, dtype=torch.uint8)
        >>> p = write_video(tempfile.mkdtemp() + "/x.mp4", [v, v], torch.tensor([0, 0, 1, 1]).bool(),
        ...                 label="smoke/pick_place_bowl", view_names=["agentview", "wrist"])
        >>> p.stat().st_size > 0
        True
    """
    import cv2
    import imageio.v2 as imageio

    if view_names is not None and len(view_names) != len(views):
        raise ValueError(f"view_names={list(view_names)} must name each of the {len(views)} views")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = torch.cat([v.permute(0, 2, 3, 1) for v in views], dim=2).cpu().numpy()  # [T, H, V·W, 3]
    T, H, W, _ = frames.shape
    panel_w = W // max(len(views), 1) * scale
    font_scale = max(0.4, min(0.9, panel_w / 360))
    bar, status_y = _caption(W * scale, panel_w, label, list(view_names or []), font_scale)
    flags = success.reshape(T, -1).any(-1).tolist()
    writer = imageio.get_writer(str(path), fps=fps, codec="libx264", quality=7, macro_block_size=1)
    try:
        for t in range(T):
            img = cv2.resize(frames[t], (W * scale, H * scale), interpolation=cv2.INTER_NEAREST)
            head = bar.copy()
            ok, last = flags[t], t == T - 1
            state, color = ("SUCCESS", _GREEN) if ok else ("FAIL", _RED) if last else ("running", _TEXT)
            _put(head, f"t = {t}", 4, status_y, font_scale, _TEXT)
            _put(head, state, 4 + int(_FONT_HEIGHT_PX * font_scale * 4.2), status_y, font_scale, color)
            writer.append_data(np.ascontiguousarray(np.concatenate([head, img], axis=0)))
    finally:
        writer.close()
    return path
