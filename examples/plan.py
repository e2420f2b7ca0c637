r"""Plan with a world model: latent CEM-MPC and its baselines under the goal protocol.

    python examples/plan.py --wm-checkpoint runs/wm --suite spatial --out runs/plan
    python examples/plan.py --wm-checkpoint runs/wm --suite spatial --ks 20 40 --pairs-per-task 20
    python examples/plan.py --wm-checkpoint runs/wm --suite spatial --tasks pick_block_next_to_can \
        --pairs-per-task 2 --iterations 5 --candidates 64 --top-k 8 --out runs/plan_quick
    python examples/plan.py --suite spatial --methods noop random replay --out runs/plan_baselines
        # the baselines alone need no world model
    python examples/plan.py --wm-checkpoint runs/wm --suite spatial --out runs/plan --resume
        # a killed run: only the pairs records.jsonl lacks
    python examples/plan.py --wm-checkpoint runs/wm --suite spatial --compile-planner
        # the compiled planning path: the fastest call on 2 cores (docs/planning.md, Speed)
    python examples/plan.py --protocol task --wm-checkpoint runs/wm --suite spatial --ks 20 \
        --rollouts-per-task 10 --out runs/plan_task
        # whole tasks: follow the expert's subgoal images every k steps, the task's own success

Start/goal pairs come from replaying each task's scripted expert from the fixed evaluation init
states (never training demonstrations): the start at a seeded step t0 of the replay, the goal k
control steps later. Success is checked every step on the privileged scene (EE and every object
within 3 cm, fixture joints within 10 % of their range, the gripper as at the goal); pairs already
solved at the start are counted and left out. Baselines on the same pairs: noop, random, and the
expert's own actions replayed open loop (which must reach >= 95 %). ``--protocol task`` runs whole
tasks instead (the evaluation collectors, the fixed init states, the tasks' own predicates), the
MPC following the expert's subgoal images every k steps. Writes results.json,
results.md and videos (the goal's views beside the rollout). Every option is a field of
``tclewm_rl.planning.protocol.PlanConfig``; docs/planning.md fixes the protocol.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from tclewm_rl.cli import (
    about,
    check_suite,
    command,
    config_parser,
    finish,
    run,
    setup_logging,
    without_option,
)

CONFIG = "tclewm_rl.planning.protocol:PlanConfig"


def parse(argv: list[str] | None = None):
    """The validated config of this command line; runs nothing."""
    parser = config_parser(CONFIG, description=__doc__, argv=argv)
    args = parser.parse_args(argv)
    from tclewm_rl.config import config_from_args
    from tclewm_rl.planning.protocol import DEFAULT_METHODS, PLANNERS, PlanConfig

    if not args.suite:
        parser.error("--suite is required (e.g. --suite spatial)")
    task = args.protocol == "task"
    methods = list(args.methods or (["mpc"] if task else DEFAULT_METHODS))
    if task and not args.wm_checkpoint:
        parser.error("--protocol task plans with a world model: pass --wm-checkpoint")
    if not args.wm_checkpoint and any(m in PLANNERS for m in methods):
        parser.error("--wm-checkpoint is required to plan (or --methods noop random replay: the baselines)")
    base = PlanConfig(wm_checkpoint=args.wm_checkpoint or "", suite=args.suite, methods=methods)
    return config_from_args(base, args)


def main(argv: list[str] | None = None) -> dict:
    cfg = parse(argv)
    check_suite(cfg.suite, cfg.tasks)
    setup_logging()
    from tclewm_rl.checkpoints import resolve_checkpoint
    from tclewm_rl.planning.protocol import evaluate_goals

    if cfg.wm_checkpoint:
        resolve_checkpoint(
            cfg.wm_checkpoint, hint="train one with examples/train_wm.py or pass the right --wm-checkpoint"
        )
    out = Path(cfg.out)
    if cfg.protocol == "task":
        return _task_protocol(cfg, out, list(sys.argv[1:] if argv is None else argv))
    # Plan: pairs per task and k, MPC and baselines on each, results in --out.
    t0 = time.perf_counter()
    results = evaluate_goals(cfg)
    wall = time.perf_counter() - t0
    sys.stdout.write((out / "results.md").read_text())
    parts = []
    for k, block in results["by_k"].items():
        s = block["summary"]
        parts.append(f"k={k}: " + ", ".join(f"{m} {100 * v['success']:.0f} %" for m, v in s.items()))
    swm = cfg.protocol == "swm"
    planned = f"planned with {cfg.wm_checkpoint}" if cfg.wm_checkpoint else "ran the baselines"
    more = ["--wm-checkpoint", cfg.wm_checkpoint] if cfg.wm_checkpoint else ["--methods", *cfg.methods]
    # a pair at offset k costs about k/20 of one at k = 20 (its env steps and planning horizon scale with k)
    this = cfg.pairs_per_task * sum(k / 20 for k in cfg.ks)

    def when(pairs: int, ks=(20, 40)) -> str:
        return about(wall * pairs * sum(k / 20 for k in ks) / this, "at this run's pace")

    if swm:  # stable-worldmodel's protocol: one offset (25), LeWM's 50 episodes
        next_steps = [
            (
                command("plan.py", *more, "--suite", cfg.suite, "--pairs-per-task", 50, "--out", f"{out}_50"),
                "50 pairs per task, as LeWM's Reacher",
                when(50, cfg.ks),
            )
        ]
    else:
        next_steps = [
            (
                command(
                    "plan.py",
                    *more,
                    "--suite",
                    cfg.suite,
                    "--ks",
                    20,
                    40,
                    "--pairs-per-task",
                    20,
                    "--out",
                    f"{out}_k20_k40",
                ),
                "both offsets, more pairs",
                when(20),
            ),
            (
                command(
                    "plan.py",
                    *more,
                    "--suite",
                    cfg.suite,
                    "--ks",
                    20,
                    40,
                    "--pairs-per-task",
                    2,
                    "--out",
                    f"{out}_k20_k40_quick",
                ),
                "quick: both offsets, 2 pairs per task",
                when(2),
            ),
        ]
    finish(
        done=f"{planned} ({', '.join(cfg.methods)}) on {cfg.suite} under the "
        f"{'stable-worldmodel ' if swm else ''}goal protocol",
        outputs={"results": f"{out / 'results.md'}, {out / 'results.json'}", "videos": str(out / "videos")},
        meaning="; ".join(parts) + " of the pairs not already solved at the start (one world model: no "
        "training-seed spread).",
        next_steps=next_steps,
    )  # fmt: skip
    return results


def _task_protocol(cfg, out: Path, argv: list[str]) -> dict:
    from tclewm_rl.planning.task_protocol import run_task_protocol

    # Plan: every rollout follows the expert's subgoals every k steps; the task's predicate decides.
    results = run_task_protocol(cfg)
    sys.stdout.write((out / "results.md").read_text())
    o = results["overall"]
    finish(
        done=f"planned whole {cfg.suite} tasks with {cfg.wm_checkpoint} "
        f"(subgoals every k={results['k']} steps)",
        outputs={"results": f"{out / 'results.md'}, {out / 'results.json'}",
                 "rollouts": str(out / "task_records.jsonl"), "videos": str(out / "videos")},
        meaning=f"success {100 * o['success']:.0f} % of {o['rollouts']} rollouts by the tasks' own "
        "predicates "
        f"(the expert's replays: {100 * o['expert_success']:.0f} %); one world model, rollouts only.",
        next_steps=[(command("plan.py", *_more_rollouts(argv, 2 * cfg.rollouts_per_task)),
                     "more init states: the rollouts run so far are kept")],
    )  # fmt: skip
    return results


def _more_rollouts(argv: list[str], n: int) -> list[str]:
    """This command line with ``--rollouts-per-task n --resume`` (and without ``--overwrite``)."""
    kept = [a for a in without_option(argv, "--rollouts-per-task") if a not in ("--overwrite", "--resume")]
    return [*kept, "--rollouts-per-task", str(n), "--resume"]


if __name__ == "__main__":
    run(main)
