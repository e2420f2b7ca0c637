"""Rollout videos: the caption sits above the frames (never over them), every line of it fits the
width, each panel is named, and the frames themselves come back unchanged."""

import cv2
import imageio.v2 as imageio
import numpy as np
import pytest
import torch

from tclewm_rl.collectors.video import text_lines, write_video

LONG = "long/put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket"


def _views(T=3, H=32):
    rng = np.random.default_rng(0)
    # flat colour blocks: they survive H.264 nearly exactly, unlike noise
    a = torch.from_numpy(np.repeat(rng.integers(40, 200, size=(T, 3, 1, 1), dtype=np.uint8), H * H, -1))
    return [a.reshape(T, 3, H, H), (255 - a).reshape(T, 3, H, H)]


def test_the_caption_is_above_the_frames_and_the_frames_are_intact(tmp_path):
    views = _views()
    flags = torch.tensor([False, False, True])
    path = write_video(
        tmp_path / "v.mp4", views, flags, scale=3, label=LONG, view_names=["agentview", "goal"]
    )
    reader = imageio.get_reader(str(path))
    frames = np.stack([reader.get_data(i) for i in range(3)])
    T, H, W, _ = frames.shape
    assert T == 3 and W == 2 * 32 * 3
    image = frames[:, H - 96 :]  # the bottom 96 rows: the frames, scaled 3x
    want = torch.cat([v.permute(0, 2, 3, 1) for v in views], dim=2).numpy().repeat(3, 1).repeat(3, 2)
    assert np.abs(image.astype(int) - want.astype(int)).mean() < 6  # codec noise only: no text on them
    bar = frames[:, : H - 96]
    assert bar.shape[1] >= 3 * 12  # label lines, status line, panel names
    assert (bar > 150).any(axis=-1).mean() > 0.01  # text was drawn on the bar


def test_long_labels_wrap_to_the_width_instead_of_being_cut():
    width, scale = 192, 0.53
    lines = text_lines(LONG, width - 8, scale)
    assert len(lines) > 1 and "".join(lines) == LONG  # nothing dropped
    for ln in lines:
        assert cv2.getTextSize(ln, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] <= width


def test_a_success_frame_is_marked_green_and_a_failed_end_red(tmp_path):
    views = _views()
    for flags, colour in ((torch.tensor([False, True, True]), 1), (torch.tensor([False, False, False]), 0)):
        path = write_video(tmp_path / f"v{colour}.mp4", views, flags, label="smoke/pick")
        last = np.asarray(imageio.get_reader(str(path)).get_data(2)).astype(int)
        bar = last[: last.shape[0] - 96]
        strong = bar[..., colour] - bar[..., 1 - colour]  # green over red, or red over green
        assert (strong > 60).sum() > 10  # H.264 halves the colour resolution


def test_view_names_must_name_every_view(tmp_path):
    with pytest.raises(ValueError, match="must name each of the 2 views"):
        write_video(tmp_path / "v.mp4", _views(), torch.zeros(3, dtype=torch.bool), view_names=["one"])
