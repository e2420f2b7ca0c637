"""Δ(A − B) of two whole-task runs (``examples/plan.py --protocol task``) on the same tasks and init
states, per task and overall, with the rollouts-only interval and test of
``tclewm_rl.analysis.stats.compare_arms`` (one world model per run: no training-seed spread).

    python scripts/task_protocol_delta.py ~/runs/issue23-task/tc-seed0 ~/runs/issue23-task/raw-seed0 \
        --labels tc raw
"""

from __future__ import annotations

import argparse
import sys

from tclewm_rl.cli import run


def main(argv: list[str] | None = None) -> dict:
    from tclewm_rl.planning.task_protocol import compare_task_runs

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a", help="the first run's --out (its results.json)")
    p.add_argument("b", help="the second run's --out")
    p.add_argument("--labels", nargs=2, default=("a", "b"), help="names of the two runs in the table")
    args = p.parse_args(argv)
    res = compare_task_runs(args.a, args.b, labels=tuple(args.labels))
    sys.stdout.write(res["markdown"] + "\n" + res["method_text"] + "\n")
    return res


if __name__ == "__main__":
    run(main, sys.argv[1:])
