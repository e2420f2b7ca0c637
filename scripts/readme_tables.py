"""The README's result tables, regenerated from the committed files under ``results/``.

    python scripts/readme_tables.py results/decisive-2026-12-17      # print its tables (marked)
    python scripts/readme_tables.py results/*/ --check README.md     # exit 1 if README differs
    python scripts/readme_tables.py results/*/ --write README.md     # replace the marked blocks
    python scripts/readme_tables.py results/decisive-2026-12-17 --figure docs/images/results.png

Each experiment's ``results.json`` (format ``tclewm-rl/results/1``) gives its arms, strata and
per-seed counts; the tables (every arm's success with its 95 % CI, every difference with its 95 % CI
and p) come from ``tclewm_rl.analysis.stats`` through ``tclewm_rl.analysis.results_files``. In the
README an experiment's tables sit between ``<!-- results-tables: NAME -->`` and
``<!-- /results-tables: NAME -->``: ``--write`` replaces what is between them, ``--check`` compares.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tclewm_rl.analysis.results_files import figure_input, load_results, marked_block, replace_marked_block
from tclewm_rl.cli import run


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("experiments", nargs="+", help="folders under results/ (or their results.json)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--check", metavar="README", help="compare each marked block of this file with the tables")
    g.add_argument("--write", metavar="README", help="replace each marked block of this file with the tables")
    p.add_argument("--figure", metavar="PNG", help="also draw the (first) experiment's figure here")
    args = p.parse_args(argv)
    recs = [load_results(e) for e in args.experiments]
    if args.figure:
        from tclewm_rl.analysis.plots import plot_comparison

        sys.stdout.write(f"wrote {plot_comparison(figure_input(recs[0]), args.figure)}\n")
    target = args.check or args.write
    if target is None:
        sys.stdout.write("\n\n".join(marked_block(r) for r in recs) + "\n")
        return 0
    path = Path(target)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist; give the README to --check / --write")
    text = new = path.read_text()
    for r in recs:
        new, found = replace_marked_block(new, r)
        if not found:
            raise ValueError(
                f"{path} has no block <!-- results-tables: {r['experiment']} --> ... "
                f"<!-- /results-tables: {r['experiment']} -->; put the two markers where its tables go"
            )
    if args.write:
        if new != text:
            path.write_text(new)
        sys.stdout.write(
            f"{path}: {'rewrote' if new != text else 'already up to date:'} {len(recs)} block(s)\n"
        )
        return 0
    if new != text:
        sys.stderr.write(
            f"error: {path}'s result tables differ from the files under results/; "
            f"run python scripts/readme_tables.py {' '.join(args.experiments)} --write {path}\n"
        )
        raise SystemExit(1)
    sys.stdout.write(f"{path}: {len(recs)} block(s) match the results files\n")
    return 0


if __name__ == "__main__":
    run(main, sys.argv[1:])
