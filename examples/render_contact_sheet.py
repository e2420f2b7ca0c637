"""Render a contact sheet (PNG) of every task's initial frame from both cameras, and optionally a
short scripted-expert rollout video (MP4) per suite.

    python examples/render_contact_sheet.py --out outputs/sheet            # all suites
    python examples/render_contact_sheet.py --out outputs/sheet --videos   # + one expert video per suite
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import TYPE_CHECKING

from tclewm_rl.cli import REFERENCE_S, ArgumentParser, about, command, finish, run

if TYPE_CHECKING:  # imported where used: --help stays instant (no torch)
    import numpy as np

logger = logging.getLogger("render_contact_sheet")
VIEWS = ("agentview", "wrist")


def initial_frames(suite: str, task: str, size: int) -> np.ndarray:
    """[H, 2W, 3] agentview | wrist of the task's first evaluation state (seed 0 if none)."""
    import numpy as np

    from tclewm_rl.envs import make_env
    from tclewm_rl.envs.init_states import init_state_path

    env = make_env(suite, task, image_size=size, seed=0)
    kw = {"init_state_index": 0} if init_state_path(suite, task).exists() else {}
    td = env.reset(**kw)
    env.close()
    views = [td["pixels", c].permute(1, 2, 0).numpy() for c in VIEWS]
    return np.concatenate(views, axis=1)


def label(img: np.ndarray, text: str, n_lines: int) -> np.ndarray:
    """``img`` under a caption: ``text`` wrapped to the tile's width in ``n_lines`` lines (never cut
    mid-name: two long tasks used to read the same), and each view's name over its half."""
    import cv2
    import numpy as np

    from tclewm_rl.collectors.video import text_lines

    scale = 0.42
    line_h = 15
    width = img.shape[1]
    lines = text_lines(text, width - 6, scale)
    bar = np.full((n_lines * line_h + line_h + 6, width, 3), 255, np.uint8)
    for i, ln in enumerate(lines):
        cv2.putText(bar, ln, (3, 12 + i * line_h), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    y = 12 + n_lines * line_h + 2
    half = width // len(VIEWS)
    for i, view in enumerate(VIEWS):
        w = cv2.getTextSize(view, cv2.FONT_HERSHEY_SIMPLEX, 0.36, 1)[0][0]
        cv2.putText(
            bar,
            view,
            (i * half + (half - w) // 2, y),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.36,
            (90, 90, 90),
            1,
            cv2.LINE_AA,
        )
    return np.concatenate([bar, img], axis=0)


def contact_sheet(suites: list[str], size: int, cols: int, max_tasks: int | None = None) -> np.ndarray:
    import numpy as np

    from tclewm_rl.collectors.video import text_lines
    from tclewm_rl.envs import list_tasks

    frames = []
    for suite in suites:
        for task in list_tasks(suite)[:max_tasks]:
            frames.append((f"{suite}/{task}", initial_frames(suite, task, size)))
            logger.info("rendered %s/%s", suite, task)
    if not frames:
        raise SystemExit(f"no tasks registered in suites {suites}")
    width = frames[0][1].shape[1]
    n_lines = max(len(text_lines(name, width - 6, 0.42)) for name, _ in frames)
    tiles = [label(img, name, n_lines) for name, img in frames]
    gap = np.full((tiles[0].shape[0], 4, 3), 255, np.uint8)  # white gutters: tiles do not run together
    tiles = [np.concatenate([t, gap], axis=1) for t in tiles]
    blank = np.full_like(tiles[0], 255)
    tiles += [blank] * (-len(tiles) % cols)
    rows = [np.concatenate(tiles[i : i + cols], axis=1) for i in range(0, len(tiles), cols)]
    sep = np.full((4, rows[0].shape[1], 3), 255, np.uint8)
    return np.concatenate([x for r in rows for x in (r, sep)][:-1], axis=0)


def expert_video(suite: str, task: str, size: int, path: Path, seed: int = 0) -> bool:
    import imageio.v2 as imageio
    import torch

    from tclewm_rl.envs import make_env, make_expert

    env = make_env(suite, task, image_size=size, seed=seed)
    td = env.rollout(env.max_steps, make_expert(env, seed=seed))
    frames = torch.cat([td["next", "pixels", "agentview"], td["next", "pixels", "wrist"]], dim=-1)
    imageio.mimsave(path, list(frames.permute(0, 2, 3, 1).numpy()), fps=20)
    env.close()
    return bool(td["next", "success"].any())


def parse(argv=None) -> argparse.Namespace:
    """The validated options of this command line; runs nothing."""
    parser = ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("outputs/contact_sheet"), help="output directory")
    parser.add_argument("--suite", nargs="+", default=None, dest="suites", help="suites (default: all)")
    parser.add_argument("--image-size", type=int, default=128, dest="size", help="image size per view")
    parser.add_alias("--suite", "--suites")
    parser.add_alias("--image-size", "--size")
    parser.add_argument("--cols", type=int, default=5, help="tasks per row")
    parser.add_argument("--max-tasks", type=int, default=None, help="at most this many tasks per suite")
    parser.add_argument("--videos", action="store_true", help="also write one expert rollout MP4 per suite")
    args = parser.parse_args(argv)
    from tclewm_rl.envs.core import SUPPORTED_IMAGE_SIZES

    if args.size not in SUPPORTED_IMAGE_SIZES:
        parser.error(f"--image-size {args.size} is not a camera size; choose one of {SUPPORTED_IMAGE_SIZES}")
    if args.cols < 1:
        parser.error(f"--cols {args.cols} must be >= 1")
    return args


def main(argv=None) -> None:
    args = parse(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    import imageio.v2 as imageio
    import torch

    from tclewm_rl.envs import list_suites, list_tasks

    torch.set_num_threads(1)
    suites = args.suites or list_suites()
    args.out.mkdir(parents=True, exist_ok=True)
    sheet = contact_sheet(suites, args.size, args.cols, args.max_tasks)
    imageio.imwrite(args.out / "contact_sheet.png", sheet)
    outputs = {"contact sheet": f"{args.out / 'contact_sheet.png'} ({sheet.shape[1]}x{sheet.shape[0]})"}
    videos = []
    if args.videos:
        for suite in suites:
            tasks = list_tasks(suite)
            if not tasks:
                continue
            path = args.out / f"{suite}_expert.mp4"
            ok = expert_video(suite, tasks[0], args.size, path)
            videos.append(f"{path.name} ({tasks[0]}, {'success' if ok else 'failed'})")
    if videos:
        outputs["videos"] = f"{args.out}/: " + ", ".join(videos)
    suite = "goal" if "goal" in suites else suites[0]
    finish(
        f"rendered the initial frames of {len(suites)} suite(s), agentview | wrist at {args.size} px",
        outputs,
        "each tile is a task's first evaluation init state from both cameras.",
        [
            (
                command("collect_demos.py", "--suite", suite, "--out", f"data/{suite}"),
                "its demonstrations",
                about(50 * len(list_tasks(suite)) * REFERENCE_S["demo"]),
            ),
            (
                command(
                    "collect_demos.py",
                    "--suite",
                    suite,
                    "--demos-per-task",
                    2,
                    "--out",
                    f"data/{suite}_quick",
                ),
                "quick: 2 per task",
                about(2 * len(list_tasks(suite)) * REFERENCE_S["demo"]),
            ),
        ],  # fmt: skip
    )


if __name__ == "__main__":
    run(main)
