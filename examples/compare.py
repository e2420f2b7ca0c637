r"""Raw LeWM vs TC-LeWM end to end: demonstrations → world models → BC → evaluation → analyses → report.

    python examples/compare.py --suite spatial --suite goal --seeds 3 --out ~/runs/decisive
        # the default (decisive) preset: the budget the project's pilot chose (README)
    python examples/compare.py --suite goal --seeds 3 --preset cpu --out runs/cmp_goal   # small budget
    python examples/compare.py --suite goal --seeds 3 --preset cpu --out runs/cmp_goal --stage wm  # by stage
    python examples/compare.py --suite long --preset cpu --out runs/cmp_w --window 2 4 8  # TC windows:
        # every arm (Raw too) trains on clips of T = 8 frames (--num-frames), only W differs
    python examples/compare.py --suite long --preset cpu --out runs/cmp_l --sigreg-weight 0.01 0.03 0.09
    python examples/compare.py --suite spatial --suite object --suite goal --suite long --seeds 3 \
        --preset paper --device cuda --out runs/cmp_paper   # GPU, paper protocol
    python examples/pilot_budget.py --out ~/runs/pilot     # choose a budget of your own: writes budget.json
    python examples/compare.py --suite spatial --suite goal --seeds 3 --preset decisive \
        --budget ~/runs/pilot/budget.json --out ~/runs/decisive   # the comparison at that budget
    python examples/compare.py --suite spatial --out ~/runs/decisive --plan   # what is done, running, to do
    python examples/compare.py --setting single-task --suite long --seeds 2 --preset cpu \
        --demos-per-task 50 --precision fp32 --out ~/runs/single_long   # one WM + BC head per task
    python examples/compare.py --setting all-suites --suite spatial --suite object --suite goal \
        --suite long --out ~/runs/all_suites   # one WM on the 40 tasks, then one BC head per suite
    python examples/compare.py --suite spatial --seeds 3 --precision fp32 --planning-ks 20 40 \
        --planning-only --out ~/runs/planning   # Raw vs TC planning: collect, WMs, MPC, report (no BC)
    python examples/compare.py --suite spatial --suite goal --seeds 3 --preset paper --device cuda \
        --ray HEAD_IP:6379 --out /shared/runs/paper   # every stage a Ray task on a cluster (docs/cluster.md)

Every stage is cached in --out/stages/<stage>-<hash of its inputs and config>/ (done.json marks a
finished one), so re-running the same command resumes a killed run and skips finished stages,
and changing an option recomputes only the stages it affects. Writes --out/results.md and
--out/results.json (success per arm with its rollouts, the random-encoder and oracle-state rows,
every difference with the 95 % CI and p of one seed-level t test, or with one training seed a
rollouts-only bootstrap CI and Fisher's exact p). --archive DIR copies the finished stages' records and
per-rollout results (no checkpoints) into a folder small enough to commit; --restore DIR on another
machine resumes from it. Every option is a field of
``tclewm_rl.experiments.comparison.CompareConfig``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

from tclewm_rl.cli import (  # noqa: E402
    about,
    check_suite,
    command,
    config_parser,
    finish,
    run,
    setup_logging,
    without_option,
)

if TYPE_CHECKING:  # imported where used: --help stays instant (no torch)
    from tclewm_rl.experiments.comparison import CompareConfig

CONFIG = "tclewm_rl.experiments.comparison:CompareConfig"


def parse(argv: list[str] | None = None) -> CompareConfig:
    """The validated config of this command line; runs nothing."""
    parser = config_parser(CONFIG, description=__doc__, skip=("suite", "ray"), argv=argv)
    # --suite a --suite b and --suite a b both work
    parser.add_argument(
        "--suite",
        action="extend",
        nargs="+",
        dest="suite",
        default=None,
        help="suites to compare (repeat --suite or give several)",
    )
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
    if not args.suite:
        parser.error("--suite is required (e.g. --suite goal)")
    from tclewm_rl.config import config_from_args
    from tclewm_rl.experiments.comparison import CompareConfig

    # Create config: defaults, then what was given on the command line.
    return config_from_args(CompareConfig(suite=args.suite), args)


def _pct(x: float) -> str:
    return f"{100 * x:+.1f}"


def ending(cfg: CompareConfig, out: dict, argv: list[str]) -> dict:
    """What the run prints last (:func:`tclewm_rl.cli.finish`'s arguments)."""
    root = Path(cfg.out)
    ran = sum(s.get("status") in ("ran", "resumed") for s in out.get("stages", []))
    res = out.get("results")
    if res is None:  # --stage: the stages up to it, no report yet
        rest = without_option(argv, "--stage")
        return dict(
            done=f"ran the comparison's stages up to {cfg.stage!r} ({ran} run, the rest cached)",
            outputs={"stages": root / "stages"},
            next_steps=[
                (
                    command("compare.py", *rest),
                    "the remaining stages and the report",
                    "its --plan estimates the time",
                ),
                (command("compare.py", *rest, "--plan"), "quick: that estimate", "seconds"),
            ],  # fmt: skip
        )
    meaning = "results.md lists each arm's success with its 95 % CI and every difference with its CI and p."
    try:  # the headline: the first difference (TC vs its Raw partner), averaged over suites
        c = res["statistics"]["comparisons"][0]
        avg = c["avg"]
        lo, hi = avg["ci"]
        meaning = (
            f"Δ({c['a']} − {c['b']}) averaged over {', '.join(cfg.suite)}: {_pct(avg['delta'])} points "
            f"[{_pct(lo)}, {_pct(hi)}] (95 % CI), p = {avg['p']:.2g}; an interval that covers 0 does not "
            f"separate the arms. {meaning}"
        )
    except (KeyError, IndexError, TypeError, ValueError):
        pass
    try:  # --planning-ks: the planning headline, TC vs Raw at each k averaged over the groups
        parts = []
        for k, b in res["planning"]["by_k"].items():
            avg = b["comparisons"][0]["avg"]
            lo, hi = avg["ci"]
            parts.append(f"k={k}: {_pct(avg['delta'])} [{_pct(lo)}, {_pct(hi)}], p = {avg['p']:.2g}")
        c = res["planning"]["by_k"][next(iter(res["planning"]["by_k"]))]["comparisons"][0]
        meaning += f" Planning success Δ({c['a']} − {c['b']}), points (95 % CI): " + "; ".join(parts) + "."
    except (KeyError, IndexError, TypeError, ValueError, StopIteration):
        pass
    return dict(
        done=f"compared the arms on {', '.join(cfg.suite)} ({ran} stages run, the rest cached)",
        outputs={
            "results": f"{root / 'results.md'}, {root / 'results.json'}, {root / 'results.png'}",
            "stages": root / "stages",
        },
        meaning=meaning,
        next_steps=[
            (
                command("compare.py", *argv, "--plan"),
                "where it stands: every stage, its key, its minutes",
                "seconds",
            )
        ],
    )


def archive_ending(cfg: CompareConfig, out: dict, argv: list[str]) -> dict:
    """What ``--archive`` prints last: what it wrote, what it left open, how to restore it."""
    got = out["archive"]
    rest = without_option(argv, "--archive")
    open_n = len(out["stages"]) - len(out["closed"])
    return dict(
        done=f"archived {len(got['archived'])} closed stage(s) ({len(got['present'])} were in it already); "
        f"{open_n} stage(s) are not closed (unfinished, or read by an unfinished stage) and stay out",
        outputs={"archive": got["archive"]},
        meaning="the archive holds stage records and result files, no datasets or checkpoints: commit it, "
        "and a new machine resumes the comparison from it, rerunning only what is not closed",
        next_steps=[
            (
                command("compare.py", *rest, "--restore", cfg.archive),
                "resume on a machine without --out",
                "the open stages' time: its --plan estimates it",
            ),
        ],
    )


def _say_how_long(cfg: CompareConfig) -> float | None:
    """Before a run starts: its stages to run and their time (the --plan estimate); a warning over an
    hour, or where some stage has no estimate."""
    import dataclasses
    import logging

    from tclewm_rl.experiments.comparison import run_comparison
    from tclewm_rl.experiments.scheduler import time_left_s

    events = run_comparison(dataclasses.replace(cfg, plan=True))["stages"]  # writes nothing
    todo = sum(e["status"] != "cached" for e in events)
    sec = time_left_s(events)
    log = logging.getLogger("compare")
    what = f"{todo} of {len(events)} stage(s) to run, " + (
        f"{about(sec)} of stage time" if sec is not None else "some without a time estimate"
    )
    if sec is None or sec > 3600:
        log.warning("%s: this runs for a long time; `--plan` lists every stage with its estimate, "
                    "`--preset cpu` or `--stage collect` runs less, Ctrl-C stops it (a re-run resumes)",
                    what)  # fmt: skip
    elif todo:
        log.info("%s", what)
    return sec


def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    cfg = parse(argv)
    for suite in cfg.suite:  # --tasks may name tasks of any of the suites (single-task setting)
        check_suite(suite)
    setup_logging()
    from tclewm_rl.experiments.comparison import run_comparison

    if not (cfg.plan or cfg.archive or cfg.restore):  # what it is about to start, in time
        _say_how_long(cfg)
    # Run every stage up to --stage (cached stages are skipped), then print the table.
    out = run_comparison(cfg)
    md = os.path.join(cfg.out, "results.md")
    if out.get("archive") is not None:  # --archive: nothing ran, the closed stages were copied
        finish(**archive_ending(cfg, out, argv))
        return out
    if out.get("plan"):  # --plan: what would run, nothing ran
        sys.stdout.write(out["plan"])
    elif out["results"] is not None:
        sys.stdout.write(open(md).read())
    if not out.get("plan"):  # --plan ran and wrote nothing
        finish(**ending(cfg, out, argv))
    return out


if __name__ == "__main__":
    run(main)
