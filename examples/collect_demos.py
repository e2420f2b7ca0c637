r"""Collect scripted-expert demonstrations with TorchRL collectors into an on-disk dataset.

    python examples/collect_demos.py --suite goal --demos-per-task 50 --out data/goal
    python examples/collect_demos.py --suite goal --demos-per-task 50 --out data/goal --workers 4
    python examples/collect_demos.py --suite goal --demos-per-task 50 --out data/goal --workers 4 \
        --backend ray

Re-running the same command after an interruption (Ctrl-C, SIGKILL, a crash) resumes: committed
episodes are kept and only the missing demonstrations are collected. --overwrite starts afresh.
"""

import os

# Before anything imports torchrl (which imports MuJoCo and Ray): headless rendering, and Ray on
# loopback only (Ray reads this variable when it is imported).
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

import json  # noqa: E402
import logging  # noqa: E402
from argparse import BooleanOptionalAction  # noqa: E402

from tclewm_rl.cli import ArgumentParser, check_suite, command, finish, run, train_wm_step  # noqa: E402


def parse(argv=None):
    """The validated ``CollectConfig`` of this command line (and the torch thread count); runs nothing."""
    parser = ArgumentParser(description=__doc__)
    parser.add_argument(
        "--suite", default="goal", help="benchmark: ours, metaworld, dmc, or your own as package.module:attr"
    )
    parser.add_argument("--tasks", nargs="*", default=None, help="task names (default: the whole suite)")
    parser.add_argument("--demos-per-task", type=int, default=50)
    parser.add_argument("--out", required=True, help="dataset directory")
    parser.add_argument("--workers", type=int, default=1, help="env workers (processes or Ray actors)")
    parser.add_argument("--backend", choices=["auto", "direct", "process", "ray"], default="auto",
                        help="auto: Collector for 1 worker, MultiSyncCollector for more")  # fmt: skip
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--val-fraction", type=float, default=0.1)
    parser.add_argument("--max-attempts-per-task", type=int, default=None)
    parser.add_argument("--max-episode-steps", type=int, default=None, help="override the tasks' horizon")
    parser.add_argument("--frames-per-batch", type=int, default=64, help="collector polling granularity")
    parser.add_argument("--overwrite", action="store_true", help="delete an existing dataset at --out first")
    parser.add_argument("--progress", action=BooleanOptionalAction, default=True, help="show a progress bar")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process")
    args = parser.parse_args(argv)
    if args.threads < 1:
        parser.error(f"--threads {args.threads} must be >= 1")
    from tclewm_rl.collectors import CollectConfig  # after argparse: --help stays instant

    cfg = CollectConfig(
        suite=args.suite,
        out=args.out,
        demos_per_task=args.demos_per_task,
        tasks=args.tasks,
        workers=args.workers,
        backend=args.backend,
        image_size=args.image_size,
        seed=args.seed,
        overwrite=args.overwrite,
        max_attempts_per_task=args.max_attempts_per_task,
        frames_per_batch=args.frames_per_batch,
        val_fraction=args.val_fraction,
        env_kwargs={"max_steps": args.max_episode_steps} if args.max_episode_steps else {},
        progress=args.progress,
    )
    return cfg, args.threads


def _keeps_failures(suite: str) -> bool:
    from tclewm_rl.envs import suite_spec

    return bool(suite_spec(suite).keep_failed_demos)


def main(argv=None) -> None:
    cfg, threads = parse(argv)
    check_suite(cfg.suite, cfg.tasks)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    import torch

    from tclewm_rl.collectors import collect_demonstrations

    torch.set_num_threads(threads)
    logging.getLogger("collect_demos").info("config: %s", json.dumps(cfg.__dict__))
    ds = collect_demonstrations(cfg)
    record = ds.manifest["collection"]
    successes = record["attempts"] - record["failures"]
    wm_out = f"runs/wm_{os.path.basename(os.path.normpath(cfg.out))}"
    preset = ["--preset", "paper"] if cfg.image_size == 224 else []  # the cpu preset's encoder is 64 px
    finish(
        f"collected {ds.manifest['episodes']['count']} demonstrations of suite {cfg.suite!r}",
        {"dataset": f"{cfg.out} (manifest.json, storage/)"},
        f"the scripted experts succeeded in {successes} of {record['attempts']} attempts "
        f"({record['expert_success_rate']:.1%}); the {record['failures']} failed episodes were "
        f"{'kept (this benchmark keeps failures)' if _keeps_failures(cfg.suite) else 'dropped'}; "
        f"train/val episodes {len(ds.split('train'))}/{len(ds.split('val'))}.",
        [
            *train_wm_step(10_000 if preset else 1500, *preset, "--data", cfg.out, "--out", wm_out),
            (
                command("export_mcap.py", "--data", cfg.out, "--out", f"{cfg.out}.mcap"),
                "to look at it in Foxglove",
                "seconds to minutes: one PNG per frame and view",
            ),
        ],
    )


if __name__ == "__main__":
    run(main)
