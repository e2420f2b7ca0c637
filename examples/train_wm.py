"""Train a LeWM world model from pixels: Raw (SIGReg on z) or TC (SIGReg on r = z - mean_W z).

    python examples/train_wm.py                       # cpu preset, TC-LeWM, collects a small dataset
    python examples/train_wm.py --method raw --out runs/wm_raw
    python examples/train_wm.py --preset paper --data data/goal --steps 10000
    torchrun --nproc-per-node 2 examples/train_wm.py --data data/goal   # data parallel

Every option is a field of ``tclewm_rl.trainers.TrainWMConfig``; ``--preset`` chooses the model
size and the step count, batch size and learning rate that options given here then override.
"""

from __future__ import annotations

from tclewm_rl.cli import run, setup_logging
from tclewm_rl.config import config_from_args, config_parser
from tclewm_rl.trainers.world_model import TrainWMConfig, train_world_model


def main(argv: list[str] | None = None) -> dict:
    parser = config_parser(TrainWMConfig, description=__doc__)
    args = parser.parse_args(argv)
    # Create config: preset defaults first, then what was given on the command line.
    cfg = config_from_args(TrainWMConfig.from_preset(args.preset or "cpu"), args)
    setup_logging()
    # Train (collects the default dataset first when --data does not exist).
    return train_world_model(cfg)


if __name__ == "__main__":
    run(main)
