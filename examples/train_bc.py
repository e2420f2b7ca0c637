"""Train the flow-matching BC policy (DiT head) on the frozen encoder of a trained world model.

    python examples/train_bc.py --wm-checkpoint runs/wm                # cpu preset, the WM's dataset
    python examples/train_bc.py --wm-checkpoint runs/wm --encoder random --out runs/bc_random  # lower bound
    python examples/train_bc.py --encoder oracle --data data/spatial --out runs/bc_oracle      # upper bound
    python examples/train_bc.py --preset paper --wm-checkpoint runs/wm --data data/goal  # 2e-4, B 256, 40k

The visual tokens (per view CLS + 4x4 pooled patches = 34) are computed once per (dataset,
encoder checkpoint) into --cache-dir. The run ends with a short closed-loop evaluation
(--eval-rollouts per task, 0 disables) when the env of the dataset's suite exists; evaluate
properly with examples/evaluate.py. Every option is a field of
``tclewm_rl.trainers.bc.TrainBCConfig``; --preset sets steps, batch size and learning rate,
which options given here then override.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from tclewm_rl.cli import run, setup_logging  # noqa: E402
from tclewm_rl.config import config_from_args, config_parser  # noqa: E402
from tclewm_rl.trainers.bc import TrainBCConfig, train_bc  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    parser = config_parser(TrainBCConfig, description=__doc__)
    args = parser.parse_args(argv)
    # Create config: preset defaults first, then what was given on the command line.
    base = TrainBCConfig.from_preset(
        args.preset or "cpu", wm_checkpoint=args.wm_checkpoint or "", encoder=args.encoder or "wm",
        data=args.data or "",
    )  # fmt: skip
    cfg = config_from_args(base, args)
    setup_logging()
    # Train (tokens cached on the first run), then a short closed-loop evaluation.
    return train_bc(cfg)


if __name__ == "__main__":
    run(main)
