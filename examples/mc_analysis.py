"""Monte Carlo analysis of the Raw LeWM objective (paper Fig. 2(a, b); appendix "Monte Carlo
Analysis Details").

    python examples/mc_analysis.py --out outputs/mc           # full protocol (M=400, R=20)
    python examples/mc_analysis.py --out /tmp/mc --quick      # seconds: tiny M, R, coarse grid

Writes ``OUT/mc_analysis.json`` (argmin, Fig. 2(b) curves, the whole grid, wall times),
``OUT/mc_heatmap.png`` (Fig. 2(a), minimum marked) and ``OUT/mc_delta_ep.png`` (Fig. 2(b)).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING

from tclewm_rl.cli import ArgumentParser, finish, run, train_wm_step

if TYPE_CHECKING:  # imported where used: --help stays instant (no torch)
    from tclewm_rl.analysis import MonteCarloConfig


def parse(argv=None) -> tuple[argparse.Namespace, MonteCarloConfig]:
    """The options and the validated protocol of this command line; runs nothing."""
    p = ArgumentParser(description=__doc__)
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--quick", action="store_true", help="tiny M, R and a coarse grid (for tests)")
    p.add_argument("--seed", type=int, default=0, help="seed of the paired draws")
    p.add_argument("--layouts", type=int, default=None, help="M, centre layouts (default 400; quick 4)")
    p.add_argument("--batches", type=int, default=None, help="R, batches per layout (default 20; quick 2)")
    p.add_argument(
        "--method",
        choices=("factorized", "direct"),
        default="factorized",
        help="heat-map evaluator: exact characteristic-function factorisation (fast) or epps_pulley "
        "on every cell (slow); both give the same numbers up to float32 round-off",
    )
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    p.add_argument(
        "--progress", action=argparse.BooleanOptionalAction, default=True, help="show progress bars"
    )
    args = p.parse_args(argv)
    from tclewm_rl.analysis import MonteCarloConfig

    # Protocol: the paper's defaults; --quick only shrinks M, R and the grid.
    kw = {}
    if args.quick:
        kw = dict(n_layouts=4, n_batches=2, var_c=(0.0, 4.2, 0.6), var_eps=(0.05, 2.5, 0.35))
    if args.layouts is not None:
        kw["n_layouts"] = args.layouts
    if args.batches is not None:
        kw["n_batches"] = args.batches
    return args, MonteCarloConfig(seed=args.seed, **kw)


def main(argv=None) -> dict:
    args, cfg = parse(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("tclewm_rl").setLevel(logging.INFO)
    import torch

    from tclewm_rl.analysis import plot_mc_delta_ep, plot_mc_heatmap, run_monte_carlo

    if args.threads:
        torch.set_num_threads(args.threads)

    logging.info("config: %s", cfg)

    # Run
    t0 = time.perf_counter()
    result = run_monte_carlo(cfg, method=args.method, progress=args.progress)
    wall = time.perf_counter() - t0

    # Write figures and JSON
    args.out.mkdir(parents=True, exist_ok=True)
    heat = plot_mc_heatmap(result, args.out / "mc_heatmap.png")
    delta = plot_mc_delta_ep(result, args.out / "mc_delta_ep.png")
    report = result.to_json()
    report["wall_seconds"] = wall
    report["torch_threads"] = torch.get_num_threads()
    report["figures"] = {"heatmap": heat.name, "delta_ep": delta.name}
    (args.out / "mc_analysis.json").write_text(json.dumps(report, indent=1))
    finish(
        f"Monte Carlo analysis, M={cfg.n_layouts} R={cfg.n_batches}, grid {len(result.var_c)}x"
        f"{len(result.var_eps)}, {wall:.1f} s ({args.method})",
        {"results": args.out / "mc_analysis.json", "figures": f"{heat}, {delta}"},
        f"minimum L_Raw = {result.min_loss:.4f} at var(c) = {result.argmin_var_c:.2f}, var(eps) = "
        f"{result.argmin_var_eps:.2f} (the paper: about 0.6 and 0.2): Raw LeWM's objective is lowest where "
        "the residual variance is small next to the persistent one, while SIGReg on the centred residual "
        "cannot see var(c) at all.",
        train_wm_step(1500, "--method", "raw", "--out", "runs/wm_raw", out="runs/wm_raw_quick"),
    )
    return report


if __name__ == "__main__":
    run(main)
