"""The README's headline table and docs/results.md's tables, regenerated from ``results/``.

    python scripts/readme_tables.py results/decisive-2026-12-17      # print its tables (marked)
    python scripts/readme_tables.py results/*/results.json --check README.md docs/*.md  # exit 1 on a change
    python scripts/readme_tables.py results/*/results.json --write README.md docs/*.md  # rewrite the blocks
    python scripts/readme_tables.py results/decisive-2026-12-17 --figure docs/images/results.png
    python scripts/readme_tables.py results/*/results.json --aggregate-figure docs/images/aggregates.png

Each experiment's ``results.json`` (format ``tclewm-rl/results/1``) gives its arms, strata and
per-seed counts. A page holds any of three kinds of marked block, each between an opening and a
closing marker (``<!-- NAME -->`` ... ``<!-- /NAME -->``):

- ``results-tables: EXPERIMENT``: the experiment's tables (every arm's success, every difference:
  the primary one with its permutation p, leave-one-out range and minimum detectable effect, the
  others Holm-adjusted), from ``tclewm_rl.analysis.results_files``;
- ``results-aggregates: EXPERIMENT``: its rliable-style secondary summaries
  (``tclewm_rl.analysis.results_page.aggregate_table``);
- ``results-headline``: one row per setting's primary comparison of every experiment given
  (``tclewm_rl.analysis.results_page.headline_table``).

``--write`` replaces what is between the markers, ``--check`` compares; an experiment given with no
block on any of the pages is an error. The minimum detectable effects are simulated (seeded), so
the whole set takes a minute or two on one core.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tclewm_rl.analysis.results_files import figure_input, load_results, marked_block
from tclewm_rl.cli import run


def _replace(text: str, name: str, block: str) -> tuple[str, bool]:
    start, end = f"<!-- {name} -->", f"<!-- /{name} -->"
    i, j = text.find(start), text.find(end)
    if i < 0 or j < i:
        return text, False
    return text[:i] + block + text[j + len(end) :], True


def render(text: str, recs: list[dict], *, replicates: int, n_boot: int) -> tuple[str, set[str]]:
    """``text`` with every marked block it has rewritten; and the experiments it had a block of."""
    from tclewm_rl.analysis.results_page import AGGREGATES, HEADLINE, aggregate_block, headline_block

    found: set[str] = set()
    if f"<!-- {HEADLINE} -->" in text:
        text, _ = _replace(text, HEADLINE, headline_block(recs, replicates=replicates))
        found |= {r["experiment"] for r in recs}
    for r in recs:
        name = r["experiment"]
        if f"<!-- results-tables: {name} -->" in text:
            text, _ = _replace(text, f"results-tables: {name}", marked_block(r, replicates=replicates))
            found.add(name)
        if f"<!-- {AGGREGATES}: {name} -->" in text:
            text, _ = _replace(text, f"{AGGREGATES}: {name}", aggregate_block(r, n_boot=n_boot))
            found.add(name)
    return text, found


def main(argv: list[str] | None = None) -> int:
    from tclewm_rl.analysis.aggregate import N_BOOT
    from tclewm_rl.analysis.inference import MDE_REPLICATES

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("experiments", nargs="+", help="folders under results/ (or their results.json)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--check", nargs="+", metavar="PAGE", help="compare each marked block of these pages")
    g.add_argument("--write", nargs="+", metavar="PAGE", help="replace each marked block of these pages")
    p.add_argument("--figure", metavar="PNG", help="also draw the (first) experiment's figure here")
    p.add_argument("--aggregate-figure", metavar="PNG", help="also draw the rliable-style figure of them all")
    p.add_argument("--replicates", type=int, default=MDE_REPLICATES,
                   help=f"simulated runs per detectable effect (default {MDE_REPLICATES})")  # fmt: skip
    p.add_argument("--n-boot", type=int, default=N_BOOT,
                   help=f"bootstrap resamples of the secondary summaries (default {N_BOOT})")  # fmt: skip
    args = p.parse_args(argv)
    recs = [load_results(e) for e in args.experiments]
    if args.figure:
        from tclewm_rl.analysis.plots import plot_comparison

        sys.stdout.write(f"wrote {plot_comparison(figure_input(recs[0]), args.figure)}\n")
    if args.aggregate_figure:
        from tclewm_rl.analysis.aggregate_plots import plot_aggregates
        from tclewm_rl.analysis.results_page import aggregate_inputs

        out = plot_aggregates(aggregate_inputs(recs, n_boot=args.n_boot), args.aggregate_figure)
        sys.stdout.write(f"wrote {out}\n")
    targets = args.check or args.write
    if targets is None:
        if not args.figure and not args.aggregate_figure:
            blocks = [marked_block(r, replicates=args.replicates) for r in recs]
            sys.stdout.write("\n\n".join(blocks) + "\n")
        return 0
    pages = [Path(t) for t in targets]
    for path in pages:
        if not path.is_file():
            raise FileNotFoundError(
                f"{path} does not exist; give the pages (README.md, docs/*.md) to --check / --write"
            )
    seen: set[str] = set()
    changed = []
    for path in pages:
        text = path.read_text()
        new, found = render(text, recs, replicates=args.replicates, n_boot=args.n_boot)
        seen |= found
        if new != text:
            changed.append(path)
            if args.write:
                path.write_text(new)
    missing = [r["experiment"] for r in recs if r["experiment"] not in seen]
    if missing:
        blocks = ", ".join(f"<!-- results-tables: {m} -->" for m in missing)
        raise ValueError(
            f"no page of {', '.join(map(str, pages))} has a block {blocks}; put it and its closing "
            "<!-- /results-tables: NAME --> where the tables go"
        )
    if args.write:
        sys.stdout.write(
            f"rewrote {len(changed)} of {len(pages)} page(s): {' '.join(map(str, changed)) or '-'}\n"
        )
        return 0
    if changed:
        sys.stderr.write(
            f"error: the result tables of {' '.join(map(str, changed))} differ from results/; "
            f"run python scripts/readme_tables.py {' '.join(args.experiments)} --write {' '.join(targets)}\n"
        )
        raise SystemExit(1)
    sys.stdout.write(f"{len(pages)} page(s) match the results files\n")
    return 0


if __name__ == "__main__":
    run(main, sys.argv[1:])
