"""A finished planning run's success by how far each pair's start is from its goal: per k, the pairs
in quantile bins of a start distance (the same bins for every arm), and each arm's success per bin,
pooled over its training seeds. A post-hoc description of the committed per-pair records, not a test.

    python scripts/planning_by_distance.py results/planning-spatial-2026-12-25
    python scripts/planning_by_distance.py results/planning-spatial-2026-12-25 --field start_object_dist
"""

from __future__ import annotations

import argparse
import sys

from tclewm_rl.cli import run


def main(argv: list[str] | None = None) -> str:
    from tclewm_rl.analysis.results_files import planning_by_start_distance

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("experiment", help="a folder under results/ with planning results")
    p.add_argument("--field", default="start_ee_dist", choices=["start_ee_dist", "start_object_dist"])
    p.add_argument("--bins", type=int, default=4, help="quantile bins (default 4: quartiles)")
    args = p.parse_args(argv)
    md = planning_by_start_distance(args.experiment, field=args.field, bins=args.bins)
    sys.stdout.write(md + "\n")
    return md


if __name__ == "__main__":
    run(main)
