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
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

from tclewm_rl.cli import check_suite, command, finish, run, setup_logging  # noqa: E402
from tclewm_rl.collectors.evaluate import EvalConfig, evaluate  # noqa: E402
from tclewm_rl.config import config_from_args, config_parser  # noqa: E402


def parse(argv: list[str] | None = None) -> EvalConfig:
    """The validated config of this command line; runs nothing."""
    parser = config_parser(EvalConfig, description=__doc__)
    args = parser.parse_args(argv)
    if not args.policy or not args.suite:
        parser.error("--policy and --suite are required")
    # Create config: defaults, then what was given on the command line.
    return config_from_args(EvalConfig(policy=args.policy, suite=args.suite), args)


def ending(cfg: EvalConfig, results: dict) -> dict:
    """What the run prints last (:func:`tclewm_rl.cli.finish`'s arguments)."""
    out, o = Path(cfg.out), results["overall"]
    outputs = {"results": f"{out / 'results.md'}, {out / 'results.json'}"}
    if results.get("videos"):
        outputs["videos"] = str(out / "videos")
    meaning = (
        f"success {o['success_mean']:.1%} ± {o['success_std']:.1%} (mean ± std over {cfg.eval_seeds} eval "
        f"seed(s)), {o['successes']} of {o['rollouts']} rollouts from the fixed init states; the std is over "
        "policy-noise streams of one policy, not over training seeds."
    )
    more = cfg.eval_seeds + 2
    extend = [
        "--policy", cfg.policy, "--suite", cfg.suite, "--rollouts-per-task", cfg.rollouts_per_task,
        "--eval-seeds", more, "--reuse", out, "--out", f"{out}_{more}seeds",
    ]  # fmt: skip
    if cfg.tasks:
        extend += ["--tasks", *cfg.tasks]
    return dict(
        done=f"evaluated {cfg.policy} on {cfg.suite} closed loop",
        outputs=outputs,
        meaning=meaning,
        next_steps=[(command("evaluate.py", *extend), f"{more} eval seeds, these {cfg.eval_seeds} replayed")],
    )


def main(argv: list[str] | None = None) -> dict:
    cfg = parse(argv)
    check_suite(cfg.suite, cfg.tasks)
    setup_logging()
    # Evaluate: one collector per task, results.json / results.md / videos in --out.
    results = evaluate(cfg)
    sys.stdout.write(open(os.path.join(cfg.out, "results.md")).read())
    finish(**ending(cfg, results))
    return results


if __name__ == "__main__":
    run(main)
