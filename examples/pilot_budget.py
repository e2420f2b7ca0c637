r"""Budget pilot: the smallest budget at which a trained world-model encoder beats a random one.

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
from pathlib import Path
from typing import TYPE_CHECKING

from tclewm_rl.cli import command, config_parser, finish, run, setup_logging, without_option

if TYPE_CHECKING:  # imported where used: --help stays instant (no torch)
    from tclewm_rl.experiments.pilot import PilotConfig

CONFIG = "tclewm_rl.experiments.pilot:PilotConfig"


def parse(argv: list[str] | None = None) -> PilotConfig:
    """The validated config of this command line; runs nothing."""
    parser = config_parser(CONFIG, description=__doc__, skip=("ray",), argv=argv)
    # --ray alone: a local Ray; --ray HOST:PORT joins that cluster (docs/cluster.md)
    parser.add_argument(
        "--ray",
        nargs="?",
        const="",
        default=None,
        metavar="ADDRESS",
        help="run every stage as a Ray task (needs the ray extra): a local Ray, or the cluster whose head is "
        "at ADDRESS (HOST:PORT or auto); --out must be on storage every node mounts at the same path",
    )
    args = parser.parse_args(argv)
    from tclewm_rl.config import config_from_args
    from tclewm_rl.experiments.pilot import PilotConfig

    # Create config: defaults, then what was given on the command line.
    return config_from_args(PilotConfig(), args)


def ending(cfg: PilotConfig, out: dict, argv: list[str]) -> dict:
    """What the run prints last (:func:`tclewm_rl.cli.finish`'s arguments)."""
    root = Path(cfg.out)
    if out.get("results") is None:
        return dict(
            done=f"ran the pilot's {cfg.arms[0]} arm (nothing to compare yet)",
            outputs={"stages": root / "stages"},
            next_steps=[
                (
                    command("pilot_budget.py", *without_option(argv, "--arms")),
                    "both arms and the pilot's table",
                    "the other arm's stages: about as long as this one's",
                )
            ],
        )
    meaning = ""
    try:
        from tclewm_rl.safe_io import read_json

        b = read_json(root / "budget.json", shape=dict, what="budget")  # a file this run just wrote
        lo, hi = b["delta_ci"]
        verdict = "the first significant budget" if b["significant"] else "none was significant: the best"
        meaning = (
            f"chosen {b['label']} (demos per task : WM steps : BC steps), {verdict}: trained − random "
            f"{100 * b['delta']:+.1f} points [{100 * lo:+.1f}, {100 * hi:+.1f}], p = {b['p']:.2g} "
            "(one training seed)."
        )
    except (OSError, KeyError, TypeError, ValueError):
        pass
    return dict(
        done=f"pilot of {len(cfg.budgets)} budget(s) on {cfg.suite}",
        outputs={"results": f"{root / 'pilot.md'}, {root / 'pilot.json'}", "budget": root / "budget.json"},
        meaning=meaning,
        next_steps=[
            (
                command("compare.py", "--suite", cfg.suite, "--seeds", 3, "--preset", "decisive",
                        "--budget", root / "budget.json", "--out", root),
                "the comparison at this budget", "many CPU-hours: its --plan estimates them",
            ),
            (
                command("compare.py", "--suite", cfg.suite, "--seeds", 3, "--preset", "decisive",
                        "--budget", root / "budget.json", "--out", root, "--plan"),
                "quick: that plan and its estimate first", "seconds",
            ),
        ],
    )  # fmt: skip


def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    cfg = parse(argv)
    setup_logging()
    from tclewm_rl.experiments.pilot import run_pilot

    # Run every budget (cached stages are skipped), then print the table.
    out = run_pilot(cfg)
    if out["results"] is not None:  # one arm only: nothing to compare yet (the ending says so)
        sys.stdout.write(open(os.path.join(cfg.out, "pilot.md")).read())
    finish(**ending(cfg, out, argv))
    return out


if __name__ == "__main__":
    run(main)
