"""Export a demonstration dataset to MCAP for Foxglove.

    python examples/export_mcap.py --data data/goal --out data/goal.mcap
    python examples/export_mcap.py --data data/goal --out data/goal_mcap --per-episode --jpeg

Open the file(s) in Foxglove (File > Open local file): Image panels on /camera/agentview/image and
/camera/wrist/image, a Plot panel on /robot/action.action[0..6] or /robot/joint_states.position,
a 3D panel on /robot/ee_pose.
"""

from __future__ import annotations

import argparse
import logging
import time

from tclewm_rl.cli import ArgumentParser, about, add_dataset_argument, command, finish, run


def parse(argv=None) -> argparse.Namespace:
    """The validated options of this command line; runs nothing."""
    parser = ArgumentParser(description=__doc__)
    add_dataset_argument(parser)
    parser.add_argument("--out", required=True, help="output .mcap file, or a directory with --per-episode")
    parser.add_argument("--per-episode", action="store_true", help="one file per episode")
    parser.add_argument("--jpeg", action="store_true", help="JPEG images instead of lossless PNG")
    parser.add_argument("--jpeg-quality", type=int, default=95)
    parser.add_argument("--episodes", type=int, nargs="*", default=None, help="episode ids (default: all)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing output files")
    args = parser.parse_args(argv)
    args.dataset = args.data  # the exporters' name for it below
    if not 0 <= args.jpeg_quality <= 100:
        parser.error(f"--jpeg-quality {args.jpeg_quality} must be in 0..100 (OpenCV's JPEG quality)")
    return args


def main(argv=None) -> None:
    args = parse(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from tclewm_rl.data import export_mcap, mcap_summary  # after argparse: --help stays instant

    t0 = time.perf_counter()

    files = export_mcap(
        args.dataset,
        args.out,
        image_format="jpeg" if args.jpeg else "png",
        jpeg_quality=args.jpeg_quality,
        per_episode=args.per_episode,
        episodes=args.episodes,
        overwrite=args.overwrite,
    )
    wall = time.perf_counter() - t0
    summary = mcap_summary(files[0])
    print(f"wrote {len(files)} file(s), e.g. {files[0]}:")
    for topic, (schema, count) in sorted(summary.items()):
        print(f"  {topic:28s} {schema:26s} {count} messages")
    back = f"{args.out.rstrip('/').removesuffix('.mcap')}_from_mcap"
    finish(
        f"exported {len(files)} MCAP file(s) from {args.dataset}",
        {"mcap": args.out if not args.per_episode else f"{args.out}/ ({len(files)} files)"},
        f"{len(summary)} topics, {'JPEG' if args.jpeg else 'PNG (lossless: round-trips exactly)'} images; "
        "open it in Foxglove (File > Open local file).",
        [
            (
                command("import_demos.py", "--mcap", args.out, "--out", back),
                "and back into a dataset",
                about(wall, "(as long as this export)"),
            )
        ],
    )


if __name__ == "__main__":
    run(main)
