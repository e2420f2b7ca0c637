r"""Closed-loop evaluation of a BC policy (or the scripted experts) from the fixed init states.

    python examples/evaluate.py --policy runs/bc --suite spatial --out runs/bc/eval_full
    python examples/evaluate.py --policy runs/bc --suite spatial --tasks pick_block_next_to_can \
        --rollouts-per-task 10 --eval-seeds 1 --workers 2 --out runs/eval_quick
    python examples/evaluate.py --policy expert --suite smoke --rollouts-per-task 5 --out runs/eval_expert

--suite defaults to the suite the policy was trained on, as its checkpoint records it (a policy
evaluated on another suite is refused with the suite it was trained on). Writes results.json,
results.md (per-task success mean ± std over eval seeds; grasp rate and placement given grasp over
the tasks with a lift stage, n/a for the others) and --videos mp4s per task. Each rollout's policy
noise is seeded from (--seed, task, eval seed, init state), so reruns repeat every rollout whatever
--workers is. Every option is a field of
``tclewm_rl.collectors.evaluate.EvalConfig``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

from tclewm_rl.cli import UsageError, about, check_suite, command, config_parser, finish, run, setup_logging  # noqa: E402

if TYPE_CHECKING:  # imported where used: --help stays instant (no torch)
    from tclewm_rl.collectors.evaluate import EvalConfig

CONFIG = "tclewm_rl.collectors.evaluate:EvalConfig"


def parse(argv: list[str] | None = None) -> EvalConfig:
    """The validated config of this command line; runs nothing."""
    parser = config_parser(CONFIG, description=__doc__, argv=argv)
    args = parser.parse_args(argv)
    from tclewm_rl.collectors.evaluate import EvalConfig, policy_suite
    from tclewm_rl.config import config_from_args

    if not args.policy:
        parser.error("--policy is required: a BC run (examples/train_bc.py) or 'expert'")
    if not args.suite:  # the suite the policy was trained on, as its checkpoint records it
        args.suite = policy_suite(args.policy) if args.policy != "expert" else None
        if not args.suite:
            raise UsageError(f"--suite is required: {args.policy} records no suite (e.g. --suite spatial)")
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

    def extend(seeds: int) -> list:
        return [
            "--policy", cfg.policy, "--suite", cfg.suite, "--rollouts-per-task", cfg.rollouts_per_task,
            "--eval-seeds", seeds, "--reuse", out, "--out", f"{out}_{seeds}seeds",
            *(["--tasks", *cfg.tasks] if cfg.tasks else []),
        ]  # fmt: skip

    more = cfg.eval_seeds + 2
    throughput = results.get("throughput") or {}
    ran = max(1, o["rollouts"] - throughput.get("reused_rollouts", 0))
    per_seed = (throughput.get("wall_s") or 0.0) / ran * o["rollouts"] / cfg.eval_seeds  # s per new seed
    pace = "at this run's pace"
    return dict(
        done=f"evaluated {cfg.policy} on {cfg.suite} closed loop",
        outputs=outputs,
        meaning=meaning,
        next_steps=[
            (
                command("evaluate.py", *extend(more)),
                f"{more} eval seeds, these {cfg.eval_seeds} replayed",
                about(2 * per_seed, pace),
            ),
            (command("evaluate.py", *extend(more - 1)), "quick: one more eval seed", about(per_seed, pace)),
        ],  # fmt: skip
    )


def main(argv: list[str] | None = None) -> dict:
    cfg = parse(argv)
    check_suite(cfg.suite, cfg.tasks)
    setup_logging()
    from tclewm_rl.collectors.evaluate import evaluate

    # Evaluate: one collector per task, results.json / results.md / videos in --out.
    results = evaluate(cfg)
    sys.stdout.write(open(os.path.join(cfg.out, "results.md")).read())
    finish(**ending(cfg, results))
    return results


if __name__ == "__main__":
    run(main)
