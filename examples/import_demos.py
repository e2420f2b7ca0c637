"""Import demonstrations into the tclewm dataset format: LIBERO/robomimic HDF5, tclewm MCAP or LeRobot v3.

python examples/import_demos.py --hdf5 libero_goal/*.hdf5 --out data/libero_goal --image-size 64
python examples/import_demos.py --mcap data/goal.mcap --out data/goal_from_mcap
python examples/import_demos.py --lerobot ~/lerobot/libero --out data/libero --camera-map image=agentview
"""

from __future__ import annotations

import argparse
import logging
import os

from tclewm_rl.cli import ArgumentParser, finish, run, train_wm_step


def parse(argv=None) -> argparse.Namespace:
    """The validated options of this command line (``camera_map`` as a dict); runs nothing."""
    parser = ArgumentParser(description=__doc__)
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--hdf5", nargs="+", help="HDF5 files (one task each) or a directory of them")
    src.add_argument("--mcap", nargs="+", help="MCAP file(s) from export_mcap.py, or a directory of them")
    src.add_argument("--lerobot", help="LeRobot v3.0 dataset folder (holding meta/info.json)")
    parser.add_argument("--out", required=True, help="dataset directory to create")
    parser.add_argument("--image-size", type=int, default=64, help="HDF5/LeRobot: resize frames to this size")
    parser.add_argument(
        "--suite", default=None, help="HDF5 (default libero)/LeRobot: suite name in the manifest"
    )
    parser.add_argument(
        "--camera-map",
        nargs="+",
        default=[],
        metavar="THEIRS=OURS",
        help="LeRobot: camera observation.images.THEIRS becomes our view OURS (agentview, wrist)",
    )
    parser.add_argument(
        "--image-flip",
        choices=["none", "vertical", "horizontal", "both"],
        default="none",
        help="LeRobot: flip frames (LeRobot's LIBERO releases are upright: none)",
    )
    parser.add_argument(
        "--image-convention",
        choices=["auto", "opengl", "opencv"],
        default="auto",
        help="HDF5: 'auto' reads data.attrs['macros_image_convention'] (opengl = stored upside down)",
    )
    parser.add_argument(
        "--task-order",
        choices=["auto", "libero", "files"],
        default="auto",
        help="HDF5: task ids in LIBERO's benchmark order when the files are one LIBERO suite's (auto), "
        "always (libero: an error otherwise) or in the order of the files (files)",
    )
    parser.add_argument("--max-demos-per-file", type=int, default=None)
    parser.add_argument("--val-fraction", type=float, default=0.1)
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    args = parser.parse_args(argv)
    if args.camera_map and not args.lerobot:
        parser.error("--camera-map applies to --lerobot only")
    if args.task_order != "auto" and not args.hdf5:
        parser.error("--task-order applies to --hdf5 only")
    bad = [m for m in args.camera_map if m.count("=") != 1 or not all(m.split("="))]
    if bad:
        parser.error(f"--camera-map entries {bad} must read THEIRS=OURS, e.g. front=agentview")
    args.camera_map = dict(m.split("=") for m in args.camera_map)
    return args


def main(argv=None) -> None:
    args = parse(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from tclewm_rl.data import import_hdf5, import_mcap  # after argparse: --help stays instant

    if args.lerobot:
        from tclewm_rl.data.lerobot import import_lerobot

        ds = import_lerobot(
            args.lerobot,
            args.out,
            image_size=args.image_size,
            camera_map=args.camera_map,
            image_flip=args.image_flip,
            suite=args.suite,
            overwrite=args.overwrite,
            val_fraction=args.val_fraction,
        )
    elif args.hdf5:
        paths = args.hdf5[0] if len(args.hdf5) == 1 else args.hdf5
        ds = import_hdf5(
            paths,
            args.out,
            image_size=args.image_size,
            suite=args.suite or "libero",
            image_convention=args.image_convention,
            max_demos_per_file=args.max_demos_per_file,
            task_order=args.task_order,
            overwrite=args.overwrite,
            val_fraction=args.val_fraction,
        )
    else:
        paths = args.mcap[0] if len(args.mcap) == 1 else args.mcap
        ds = import_mcap(paths, args.out, overwrite=args.overwrite, val_fraction=args.val_fraction)
    n_train, n_val = len(ds.split("train")), len(ds.split("val"))
    from tclewm_rl.data.dataset import task_names

    # the tasks the imported episodes hold (an MCAP export records its whole suite's task list)
    names = task_names(ds.manifest)
    used = sorted({int(t) for t in ds.manifest["episodes"].get("task_ids") or []})
    tasks = [names.get(t, f"task {t}") for t in used] if used else list(ds.manifest["tasks"])
    size = (ds.manifest.get("env_config") or {}).get("image_size")
    preset = ["--preset", "paper"] if size == 224 else []  # the cpu preset's encoder is 64 px
    wm_out = f"runs/wm_{os.path.basename(os.path.normpath(args.out))}"
    finish(
        f"imported {ds.manifest['episodes']['count']} episodes of {len(tasks)} task(s)",
        {"dataset": f"{args.out} (manifest.json, storage/)"},
        f"tasks {tasks}; train/val episodes {n_train}/{n_val}.",
        train_wm_step(10_000 if preset else 1500, *preset, "--data", args.out, "--out", wm_out),
    )


if __name__ == "__main__":
    run(main)
