"""Train the flow-matching BC policy (DiT head) on the frozen encoder of a trained world model.

    python examples/train_bc.py --wm-checkpoint runs/wm                # cpu preset, the WM's dataset
    python examples/train_bc.py --wm-checkpoint runs/wm --encoder random --out runs/bc_random  # lower bound
    python examples/train_bc.py --encoder random --random-architecture cpu --data data/spatial \\
        --out runs/bc_random   # lower bound without a world model: the cpu preset's encoder, at random
    python examples/train_bc.py --encoder oracle --data data/spatial --out runs/bc_oracle      # upper bound
    python examples/train_bc.py --preset paper --wm-checkpoint runs/wm --data data/goal  # 2e-4, B 256, 40k

The visual tokens (per view CLS + 4x4 pooled patches = 34) are computed once per (dataset,
encoder checkpoint) into --cache-dir. The run ends with a short closed-loop evaluation
(--eval-rollouts per task, 0 disables) when the env of the dataset's suite exists; evaluate
properly with examples/evaluate.py, the command the run prints last. Every option is a field of
``tclewm_rl.trainers.bc.TrainBCConfig``; --preset sets steps, batch size and learning rate,
which options given here then override.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING

from tclewm_rl.cli import REFERENCE_S, about, command, config_parser, finish, run, setup_logging

if TYPE_CHECKING:  # imported where used: --help stays instant (no torch)
    from tclewm_rl.trainers.bc import TrainBCConfig

CONFIG = "tclewm_rl.trainers.bc:TrainBCConfig"

ENCODERS = {"wm": "trained world model's", "random": "random frozen", "oracle": "oracle-state (no pixels)"}


def parse(argv: list[str] | None = None) -> TrainBCConfig:
    """The validated config of this command line; runs nothing."""
    args = config_parser(CONFIG, description=__doc__, argv=argv).parse_args(argv)
    from tclewm_rl.trainers.bc import TrainBCConfig

    # Create config: preset defaults first, then everything given on the command line, validated
    # once on the result (validating the preset alone refused --encoder random --random-architecture).
    given = {k: v for k, v in vars(args).items() if v is not None}
    return TrainBCConfig.from_preset(given.pop("preset", "cpu"), **given)


def _suite(dataset: str) -> str | None:
    from tclewm_rl.safe_io import read_json  # here, not at the top: --help stays free of torch

    try:  # plain JSON; None when the manifest cannot be read
        return read_json(Path(dataset) / "manifest.json", shape={"suite": str}, what="manifest")["suite"]
    except (OSError, ValueError):
        return None


def _tasks(dataset: str) -> int:
    from tclewm_rl.safe_io import read_json

    try:  # the dataset's task count (plain JSON; 0 when the manifest cannot be read)
        return len(read_json(Path(dataset) / "manifest.json", what="manifest")["tasks"])
    except (OSError, ValueError, KeyError, TypeError):
        return 0


def _seconds_per_rollout(ev: dict | None) -> float | None:
    try:  # the closing check's wall time per rollout
        from tclewm_rl.safe_io import read_json

        res = read_json(Path(ev["results"]), what="evaluation results")
        return float(res["throughput"]["wall_s"]) / max(1, int(res["overall"]["rollouts"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _cache_size(cfg) -> str:
    path = Path(cfg.cache_dir)
    if cfg.encoder == "oracle" or not path.is_dir():
        return ""
    size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    return f"{size / 1e6:.0f} MB"


def _init_states(suite: str) -> int:
    """The fixed evaluation starts per task of ``suite`` (50 where no benchmark answers)."""
    try:
        from tclewm_rl.envs import suite_spec

        return int(suite_spec(suite).n_init_states)
    except (KeyError, LookupError, ImportError):
        return 50


def ending(cfg: TrainBCConfig, summary: dict, argv: list[str]) -> dict:
    """What the run prints last (:func:`tclewm_rl.cli.finish`'s arguments)."""
    out = Path(cfg.out)
    outputs = {"checkpoint": summary["checkpoint"]}
    outputs["logs"] = (f"{out / 'logs'} ({cfg.logger}), " if cfg.logger != "none" else "") + str(
        out / "summary.json"
    )
    if summary["steps"] < cfg.steps:  # --stop-after: a session, not the run
        resume = [*argv, *([] if "--resume" in argv else ["--resume"])]
        return dict(
            done=f"stopped BC at step {summary['steps']} of {cfg.steps}",
            outputs=outputs,
            next_steps=[(command("train_bc.py", *resume), "continue it")],
        )
    ev = summary.get("eval")
    if ev:
        outputs["evaluation"] = ev["results"]
    cache = _cache_size(cfg)
    if cache:  # outside --out by default: shared by every BC run on the same dataset and encoder
        outputs["token cache"] = f"{cfg.cache_dir} ({cache}; reused by later runs on this dataset + encoder)"
    mse = (summary.get("final_val") or {}).get("action_mse")
    parts = []
    if ev:
        parts.append(
            f"the short closed-loop check succeeded in {ev['success_rate']:.1%} of {ev['rollouts']} rollouts "
            "(too few to compare policies: run the evaluation below)"
        )
    if mse is not None:
        parts.append(f"validation action error {mse:.3f} (MSE of sampled chunks in normalised units)")
    meaning = ("; ".join(parts) + ".") if parts else ""
    suite = _suite(summary["dataset"])
    nxt = []
    if suite:
        per = _seconds_per_rollout(ev)
        basis = "at the closing check's pace" if per else "on a 2-core CPU"
        tasks = _tasks(summary["dataset"]) or 10
        n = _init_states(suite)
        more = [] if n >= 50 else ["--rollouts-per-task", n]  # a benchmark with fewer fixed starts
        full = min(n, 50) * 3 * tasks
        nxt += [
            (command("evaluate.py", "--policy", out, "--suite", suite, *more, "--out", out / "eval_full"),
             f"the evaluation protocol: {min(n, 50)} rollouts per task x 3 eval seeds ({full} rollouts)",
             about(full * (per or REFERENCE_S["rollout"]), basis)),
            (command("evaluate.py", "--policy", out, "--suite", suite, "--rollouts-per-task", 5,
                     "--eval-seeds", 1, "--out", out / "eval_quick"),
             f"quick: 5 rollouts per task ({5 * tasks})",
             about(5 * tasks * (per or REFERENCE_S["rollout"]), basis)),
        ]  # fmt: skip
    return dict(
        done=f"trained a BC policy on the {ENCODERS[cfg.encoder]} encoder, {summary['steps']} steps "
        f"({summary['precision']} on {summary['device']})",
        outputs=outputs,
        meaning=meaning,
        next_steps=nxt,
    )


def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    cfg = parse(argv)
    setup_logging()
    from tclewm_rl.trainers.bc import train_bc

    # Train (tokens cached on the first run), then a short closed-loop evaluation.
    summary = train_bc(cfg)
    finish(**ending(cfg, summary, argv))
    return summary


if __name__ == "__main__":
    run(main)
