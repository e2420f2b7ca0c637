"""Train a LeWM world model from pixels: Raw (SIGReg on z) or TC (SIGReg on r = z - mean_W z).

    python examples/train_wm.py                       # cpu preset, TC-LeWM, collects a small dataset
    python examples/train_wm.py --method raw --out runs/wm_raw
    python examples/train_wm.py --preset paper --data data/goal --steps 10000
    torchrun --nproc-per-node 2 examples/train_wm.py --data data/goal   # data parallel

Every option is a field of ``tclewm_rl.trainers.TrainWMConfig``; ``--preset`` chooses the model
size and the step count, batch size and learning rate that options given here then override.
The run ends by saying where the checkpoint and logs are, how the latent's variance splits between
its persistent and residual parts, and what to run next with this checkpoint.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from tclewm_rl.cli import REFERENCE_S, about, command, config_parser, finish, plan_seconds, run, setup_logging

if TYPE_CHECKING:  # imported where used: --help stays instant (no torch)
    from tclewm_rl.trainers.world_model import TrainWMConfig

METHODS = {"tc": "TC-LeWM", "raw": "Raw LeWM"}
CONFIG = "tclewm_rl.trainers.world_model:TrainWMConfig"


def parse(argv: list[str] | None = None) -> TrainWMConfig:
    """The validated config of this command line; runs nothing."""
    args = config_parser(CONFIG, description=__doc__, argv=argv).parse_args(argv)
    from tclewm_rl.trainers.world_model import TrainWMConfig

    # Create config: preset defaults first, then what was given on the command line (validated once).
    given = {k: v for k, v in vars(args).items() if v is not None}
    return TrainWMConfig.from_preset(given.pop("preset", "cpu"), **given)


def variance_sentence(metrics: dict, window: int) -> str:
    """The variance allocation in one plain sentence (empty when the run logged none)."""
    p, r = metrics.get("var_persistent"), metrics.get("var_residual")
    if p is None or r is None or not p + r > 0:
        return ""
    share = 100 * r / (p + r)
    return (
        f"variance allocation: {share:.1f} % of the latent's variance is residual (it changes within a "
        f"{window}-frame window: r = z − z̄), {100 - share:.1f} % persistent (the window mean z̄); TC-LeWM "
        "puts SIGReg on the residual, Raw LeWM on the whole latent."
    )


def _suite(data: str, default: str) -> str:
    from tclewm_rl.safe_io import read_json  # here, not at the top: --help stays free of torch

    try:  # the dataset's own suite (plain JSON; the default when the manifest cannot be read)
        return read_json(Path(data) / "manifest.json", shape={"suite": str}, what="manifest")["suite"]
    except (OSError, ValueError):
        return default


def _frames(data: str) -> int:
    from tclewm_rl.safe_io import read_json

    try:  # the dataset's frame count (plain JSON; 0 when the manifest cannot be read)
        return int(sum(read_json(Path(data) / "manifest.json", what="manifest")["episodes"]["lengths"]))
    except (OSError, ValueError, KeyError, TypeError):
        return 0


def ending(cfg: TrainWMConfig, summary: dict, argv: list[str]) -> dict:
    """What the run prints last (:func:`tclewm_rl.cli.finish`'s arguments)."""
    out = Path(cfg.out)
    logs = f"{out / 'logs'} ({cfg.logger}), {out / 'summary.json'}" if cfg.logger != "none" else ""
    outputs = {"checkpoint": summary["checkpoint"], "logs": logs or str(out / "summary.json")}
    metrics = summary.get("final_val") or summary.get("final_train") or {}
    session = " this session" if cfg.resume else ""  # a resumed run's seconds are this session's
    wall, where = summary["train_wall_s_this_session"], f"{summary['precision']} on {summary['device']}"
    done = f"trained a {METHODS[cfg.method]} world model, {summary['steps']} steps in {wall:.0f} s{session}"
    done += f" ({where})"
    if summary["steps"] < cfg.steps:  # --stop-after: a session, not the run
        done = f"stopped a {METHODS[cfg.method]} world model at step {summary['steps']} of {cfg.steps}"
        resume = [*argv, *([] if "--resume" in argv else ["--resume"])]
        return dict(done=done, outputs=outputs, next_steps=[(command("train_wm.py", *resume), "continue it")])
    bc_out = out.parent / ("bc" if out.name == "wm" else f"bc_{out.name}")
    bc_steps = 40_000 if cfg.preset == "paper" else 20_000  # the BC presets' (tclewm_rl.trainers.bc)
    frames = _frames(cfg.data)
    analyze = ["--wm-checkpoint", out, "--data", cfg.data]
    quick = [
        (command("train_bc.py", "--wm-checkpoint", out, "--steps", 2000, "--eval-rollouts", 0, "--out",
                 f"{bc_out}_quick"), "quick: 2,000 BC steps", about(2000 * REFERENCE_S["bc_step"])),
        (command("analyze.py", *analyze, "--max-frames", 3000, "--out", out / "analysis_quick"),
         "quick: a 3,000-frame report", about(3000 * REFERENCE_S["analysis_frame"])),
    ]  # fmt: skip
    nxt = [
        (command("train_bc.py", "--wm-checkpoint", out, "--out", bc_out), "BC on this frozen encoder",
         about(bc_steps * REFERENCE_S["bc_step"])),
        (command("analyze.py", *analyze, "--out", out / "analysis"), "its representation report",
         about(frames * REFERENCE_S["analysis_frame"]) if frames else "time grows with the frames"),
    ]  # fmt: skip
    if (Path(__file__).parent / "plan.py").is_file():
        suite = _suite(cfg.data, cfg.suite)
        plan = ["--wm-checkpoint", out, "--suite", suite]
        nxt.append((command("plan.py", *plan), "plan with it", about(plan_seconds(100))))
        small = ["--pairs-per-task", 1, "--iterations", 5, "--candidates", 64, "--top-k", 8]
        when = about(plan_seconds(10, iterations=5, candidates=64))
        quick.append(
            (command("plan.py", *plan, *small, "--out", "runs/plan_quick"), "quick: 1 pair per task", when)
        )
    nxt += quick  # the full steps first, then their quick variants
    return dict(done=done, outputs=outputs, meaning=variance_sentence(metrics, cfg.window), next_steps=nxt)


def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    cfg = parse(argv)
    setup_logging()
    from tclewm_rl.trainers.world_model import train_world_model

    # Train (collects the default dataset first when --data does not exist).
    summary = train_world_model(cfg)
    if os.environ.get("RANK", "0") == "0":  # under torchrun, rank 0 speaks
        finish(**ending(cfg, summary, argv))
    return summary


if __name__ == "__main__":
    run(main)
