"""Closed-loop evaluation of a BC policy (or the scripted experts) from the fixed init states.

    python examples/evaluate.py --policy runs/bc --suite spatial --out runs/bc/eval_full
    python examples/evaluate.py --policy runs/bc --suite spatial --tasks pick_place_bowl \
        --rollouts-per-task 10 --eval-seeds 1 --workers 2 --out runs/eval_quick
    python examples/evaluate.py --policy expert --suite smoke --rollouts-per-task 5 --out runs/eval_expert

Writes results.json, results.md (per-task success mean ± std over eval seeds; grasp rate and
placement given grasp over the tasks with a lift stage, n/a for the others) and --videos mp4s per
task. Each rollout's policy noise is seeded from (--seed, task, eval seed, init state), so reruns
repeat every rollout whatever --workers is. Every option is a field of
``tclewm_rl.collectors.evaluate.EvalConfig``.
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

from tclewm_rl.cli import run, setup_logging  # noqa: E402
from tclewm_rl.collectors.evaluate import EvalConfig, evaluate  # noqa: E402
from tclewm_rl.config import config_from_args, config_parser  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    parser = config_parser(EvalConfig, description=__doc__)
    args = parser.parse_args(argv)
    if not args.policy or not args.suite:
        parser.error("--policy and --suite are required")
    # Create config: defaults, then what was given on the command line.
    cfg = config_from_args(EvalConfig(policy=args.policy, suite=args.suite), args)
    setup_logging()
    # Evaluate: one collector per task, results.json / results.md / videos in --out.
    results = evaluate(cfg)
    sys.stdout.write(open(os.path.join(cfg.out, "results.md")).read())
    return results


if __name__ == "__main__":
    run(main)
