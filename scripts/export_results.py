"""Gather a finished comparison's per-rollout records, configs and machines into results/<experiment>/.

    python scripts/export_results.py ~/runs/decisive results/decisive-2027-01-05
    python scripts/readme_tables.py results/decisive-2027-01-05     # its tables, from those files

Reads the comparison's ``results.json`` (the report stage's: it names every stage directory), every
evaluation stage's per-rollout records and every stage's ``done.json``; writes ``results.json``
(format ``tclewm-rl/results/1``), ``rollouts/``, ``stages.json`` and ``comparison.json`` into the
destination (``tclewm_rl.analysis.results_files.export_comparison``). No checkpoints, datasets or
videos: the folder is small enough to commit, so the result survives the machine.
"""

from __future__ import annotations

import argparse
import sys

from tclewm_rl.analysis.results_files import export_comparison
from tclewm_rl.cli import run


def main(argv: list[str] | None = None) -> str:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", help="the comparison's --out folder (its report stage has run)")
    p.add_argument("dest", help="a new folder, e.g. results/<experiment>")
    p.add_argument("--experiment", default=None, help="the experiment's name (default: dest's folder name)")
    args = p.parse_args(argv)
    path = export_comparison(args.run_dir, args.dest, args.experiment)
    sys.stdout.write(f"wrote {path} (and rollouts/, stages.json, comparison.json beside it)\n")
    return str(path)


if __name__ == "__main__":
    run(main, sys.argv[1:])
