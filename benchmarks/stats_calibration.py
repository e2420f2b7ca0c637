"""Size and coverage of every candidate success statistic on simulated clustered evaluations.

The issue's design (defaults): 2 suites x 10 tasks, 3 training seeds per arm, 200 rollouts per
seed (20 per task), base rates 0.3 and 0.6, seed SDs of 0, 5 and 10 points, no effect and a
+10-point effect. For each method, seed SD and effect it prints the rejection rate at 5 % (with no
effect: the test's size, nominal 5 %), the 95 % interval's coverage of the true difference
(nominal 95 %) and its mean half-width, per suite and for the average over suites. The simulation
and the methods are :mod:`tclewm_rl.analysis.stats_calibration`; ``seed_t`` is the method of
:mod:`tclewm_rl.analysis.stats`.

    python benchmarks/stats_calibration.py                        # 200 replicates per point (quick)
    python benchmarks/stats_calibration.py --replicates 4000      # the issue's study (>= 2,000)
    python benchmarks/stats_calibration.py --seeds 2 --suites 10 --tasks 1 --rollouts 50 \
        --base 0.3 --methods seed_t fisher   # the single-task setting: every (task, seed) a unit
    python benchmarks/stats_calibration.py --seed-sd 10 --seed-sd-b 2  # unequal spread between arms
    python benchmarks/stats_calibration.py --json out.json        # also write every row
    python benchmarks/stats_calibration.py --design all           # the three designs of results/:
        # suite-wise, single-task, planning (each its strata, units, rollouts, rates, seed SDs, effects)

``--design NAME`` (``suite``, ``single-task``, ``planning`` or ``all``) takes the design from
:data:`tclewm_rl.analysis.stats_calibration.DESIGNS` and ignores the options that describe one
(``--base --suites --seeds --tasks --rollouts --seed-sd --effect``).

Single-threaded numpy; on 2 shared cores the 4,000-replicate study takes a few minutes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from tclewm_rl.analysis.stats_calibration import DESIGNS, METHODS, calibration_table, design_table  # noqa: E402
from tclewm_rl.cli import run  # noqa: E402


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


def format_table(rows: list[dict]) -> str:
    cols = sorted({c for r in rows for c in r if c.startswith("stratum")}) + ["avg"]
    names = [f"s{c[len('stratum') :]}" if c != "avg" else "avg" for c in cols]
    head = " / ".join(names)
    lines = [
        f"| method | seed SD | effect | rejects % ({head}) | covers % ({head}) | half-width, pts ({head}) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:

        def cell(k, r=r):
            return " / ".join(_pct(r[c][k]) if r.get(c) else "–" for c in cols)

        lines.append(
            f"| {METHODS[r['method']]} | {100 * r['seed_sd']:.0f} | {100 * r['effect']:+.0f} | "
            f"{cell('reject')} | {cell('cover')} | {cell('half')} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--replicates", type=int, default=200, help="simulated evaluations per point (default 200)"
    )
    p.add_argument("--seed-sd", type=float, nargs="+", default=[0.0, 5.0, 10.0], help="seed SDs, points")
    p.add_argument("--seed-sd-b", type=float, default=None,
                   help="arm b's seed SD in points, where it differs from arm a's (--seed-sd)")  # fmt: skip
    p.add_argument("--effect", type=float, nargs="+", default=[0.0, 10.0], help="true effects, points")
    p.add_argument("--base", type=float, nargs="+", default=[0.3, 0.6], help="base success per suite")
    p.add_argument("--suites", type=int, default=None, help="strata (default: one per --base; a single "
                   "--base is repeated)")  # fmt: skip
    p.add_argument("--seeds", type=int, default=3, help="training seeds per arm")
    p.add_argument("--tasks", type=int, default=10, help="tasks per suite")
    p.add_argument("--rollouts", type=int, default=20, help="rollouts per (task, seed)")
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    p.add_argument("--n-boot", type=int, default=1000, help="resamples of the bootstrap methods")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="also write the rows to this file")
    p.add_argument("--design", choices=[*DESIGNS, "all"], default=None,
                   help="one of this project's designs (or all three) instead of those options")  # fmt: skip
    args = p.parse_args(argv)
    if args.replicates < 10:
        raise ValueError(f"--replicates {args.replicates} is too few for a rate; use >= 10")
    if args.n_boot < 100:
        raise ValueError(f"--n-boot {args.n_boot} is too few for a percentile interval; use >= 100")
    base = args.base
    if args.suites is not None:
        if len(base) not in (1, args.suites):
            raise ValueError(f"give one --base or {args.suites} (one per suite); got {len(base)}")
        base = base * args.suites if len(base) == 1 else base
    if args.seed_sd_b is not None and args.seed_sd_b < 0:
        raise ValueError(f"--seed-sd-b {args.seed_sd_b} must be >= 0")
    if not all(0 <= b <= 1 for b in base):
        raise ValueError(f"--base {base}: success rates must be in [0, 1]")
    if args.design is not None:
        return _designs(args)
    t0 = time.perf_counter()
    rows = calibration_table(
        replicates=args.replicates,
        seed_sds=[s / 100 for s in args.seed_sd],
        effects=[e / 100 for e in args.effect],
        base=base,
        seeds=args.seeds,
        tasks=args.tasks,
        rollouts_per_task=args.rollouts,
        methods=args.methods,
        n_boot=args.n_boot,
        seed=args.seed,
        seed_sd_b=None if args.seed_sd_b is None else args.seed_sd_b / 100,
    )
    wall = time.perf_counter() - t0
    print(
        f"{len(base)} strata (base {base}) x {args.tasks} tasks, {args.seeds} seeds per arm, {args.rollouts} "
        f"rollouts per (task, seed); {args.replicates} replicates per point"
        + ("" if args.seed_sd_b is None else f"; arm b's seed SD {args.seed_sd_b:g} points")
        + f"; {wall:.1f} s\n"
    )
    print(format_table(rows))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "wall_s": wall, "rows": rows}, f, indent=1)
    return {"rows": rows, "wall_s": wall}


def _designs(args) -> dict:
    names = list(DESIGNS) if args.design == "all" else [args.design]
    rows, t0 = [], time.perf_counter()
    for name in names:
        t = time.perf_counter()
        got = design_table(name, replicates=args.replicates, methods=args.methods, n_boot=args.n_boot,
                           seed=args.seed)  # fmt: skip
        print(f"{name}: {DESIGNS[name]['what']}; {args.replicates} replicates per point; "
              f"{time.perf_counter() - t:.1f} s\n")  # fmt: skip
        print(format_table(got))
        rows += got
    wall = time.perf_counter() - t0
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "wall_s": wall, "rows": rows}, f, indent=1)
    return {"rows": rows, "wall_s": wall}


if __name__ == "__main__":
    run(main, sys.argv[1:])
