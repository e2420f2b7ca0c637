"""Budget pilot: the smallest budget at which a trained world-model encoder beats a random one.

    python examples/pilot_budget.py --out ~/runs/pilot               # spatial, method tc, default ladder
    python examples/pilot_budget.py --out ~/runs/pilot --budgets 20:1500:20000 50:5000:20000
    python examples/compare.py --suite spatial --suite goal --seeds 3 --preset decisive \
        --budget ~/runs/pilot/budget.json --out ~/runs/decisive            # the comparison it chose

Per budget DEMOS:WM_STEPS:BC_STEPS (cheapest first): one world model of --method (fixed before any
TC-vs-Raw policy result is looked at; the default tc is recorded in pilot.json), BC on its frozen
encoder and on a random frozen encoder, >= 200 closed-loop rollouts each, Fisher's exact test and
a bootstrap CI of Δ(trained − random), and the proxies (BC validation action error, object-pose
decodability). Writes --out/pilot.md, pilot.json and budget.json. Stages are cached like
compare.py's, so re-running resumes. Every option is a field of
``tclewm_rl.experiments.pilot.PilotConfig``.
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from tclewm_rl.cli import run, setup_logging  # noqa: E402
from tclewm_rl.config import config_from_args, config_parser  # noqa: E402
from tclewm_rl.experiments.pilot import PilotConfig, run_pilot  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    parser = config_parser(PilotConfig, description=__doc__)
    args = parser.parse_args(argv)
    # Create config: defaults, then what was given on the command line.
    cfg = config_from_args(PilotConfig(), args)
    setup_logging()
    # Run every budget (cached stages are skipped), then print the table.
    out = run_pilot(cfg)
    if out["results"] is None:  # one arm only: nothing to compare yet
        print(f"the {cfg.arms[0]} arm's stages are in {cfg.out}/stages; run without --arms to compare")
    else:
        sys.stdout.write(open(os.path.join(cfg.out, "pilot.md")).read())
    return out


if __name__ == "__main__":
    run(main)
