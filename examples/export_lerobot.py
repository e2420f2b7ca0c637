"""Export a demonstration dataset to the LeRobot v3.0 format (parquet tables + MP4 videos).

    python examples/export_lerobot.py --data data/goal --out data/goal_lerobot
    python examples/export_lerobot.py --data data/goal --out data/goal_lerobot --video-codec lossless

Train a LeRobot policy on it (lerobot-train --dataset.repo_id=tclewm/goal --dataset.root=DIR), open it
with TorchRL's LeRobotExperienceReplay, or import it back with
examples/import_demos.py --lerobot DIR --out data/goal_back.
"""

from __future__ import annotations

import logging
import time
from argparse import BooleanOptionalAction

from tclewm_rl.cli import ArgumentParser, about, add_dataset_argument, command, finish, run

CODECS = ("h264", "av1", "hevc", "lossless")  # tclewm_rl.data.lerobot.VIDEO_CODECS (not imported: --help)


def parse(argv=None):
    """The options and the validated ``LeRobotExportConfig`` of this command line; runs nothing."""
    parser = ArgumentParser(description=__doc__)
    add_dataset_argument(parser)
    parser.add_argument("--out", required=True, help="LeRobot dataset folder to create")
    parser.add_argument("--repo-id", default="tclewm/demos", help="dataset name recorded in meta/tclewm.json")
    parser.add_argument("--fps", type=float, default=None, help="frame rate (default: the dataset's, 20 Hz)")
    parser.add_argument(
        "--video-codec",
        choices=CODECS,
        default="h264",
        help="h264 (default), av1 (LeRobot's default encoder), hevc, or lossless (exact frames)",
    )
    parser.add_argument("--crf", type=int, default=None, help="quality override (lower is better)")
    parser.add_argument("--gop", type=int, default=2, help="frames between key frames (LeRobot: 2)")
    parser.add_argument("--task-text", choices=["instruction", "name"], default="instruction")
    parser.add_argument("--no-privileged", action="store_true", help="leave out privileged/* entries")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing LeRobot dataset")
    parser.add_argument("--progress", action=BooleanOptionalAction, default=True, help="show a progress bar")
    args = parser.parse_args(argv)
    args.dataset = args.data  # the exporters' name for it below
    from tclewm_rl.data.lerobot import LeRobotExportConfig  # after argparse: --help stays instant

    cfg = LeRobotExportConfig(
        repo_id=args.repo_id,
        fps=args.fps,
        video_codec=args.video_codec,
        crf=args.crf,
        gop=args.gop,
        task_text=args.task_text,
        privileged=not args.no_privileged,
    )
    return args, cfg


def main(argv=None) -> None:
    args, cfg = parse(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from tclewm_rl.data.lerobot import export_lerobot

    t0 = time.perf_counter()

    out = export_lerobot(args.dataset, args.out, config=cfg, overwrite=args.overwrite, progress=args.progress)
    wall = time.perf_counter() - t0
    back = f"{str(args.out).rstrip('/')}_back"
    finish(
        f"exported {args.dataset} as a LeRobot v3.0 dataset ({args.video_codec} video)",
        {"dataset": f"{out} (meta/, data/, videos/)"},
        "frames come back bit-exact only with --video-codec lossless; h264, av1 and hevc are lossy.",
        [
            (
                command("import_demos.py", "--lerobot", args.out, "--out", back),
                "read it back",
                about(wall, "(about as long as this export)"),
            )
        ],
    )


if __name__ == "__main__":
    run(main)
