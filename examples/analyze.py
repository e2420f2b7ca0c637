"""Representation report over trained world-model checkpoints (paper appendix "Representation
Analysis Details" and "Additional Latent-Space Analysis").

    python examples/analyze.py --checkpoint runs/wm_raw --checkpoint runs/wm_tc --data data/spatial-wm \\
        --out outputs/analysis
    python examples/analyze.py --checkpoint runs/wm_raw --checkpoint runs/wm_tc --label Raw --label TC \\
        --data data/spatial-wm --out outputs/analysis --max-frames 20000 --device cuda

Encodes the dataset's frames with every frozen encoder and writes ``OUT/report.md`` (every figure,
checkpoints side by side, a Delta column for two), ``OUT/report.json`` (all numbers; schema in
``tclewm_rl.analysis.report``) and the PNGs. Every protocol option is a field of
``tclewm_rl.analysis.report.ReportConfig``.
"""

from __future__ import annotations

from tclewm_rl.analysis.report import ReportConfig, analyze_checkpoints
from tclewm_rl.cli import run, setup_logging
from tclewm_rl.config import config_from_args, config_parser


def main(argv: list[str] | None = None) -> dict:
    parser = config_parser(ReportConfig, description=__doc__)
    parser.add_argument(
        "--checkpoint",
        action="append",
        required=True,
        help="checkpoint.pt or run directory (repeat for more)",
    )
    parser.add_argument(
        "--label", action="append", default=None, help="column name per --checkpoint, in order"
    )
    parser.add_argument("--data", required=True, help="dataset directory (DemoDataset)")
    parser.add_argument("--out", required=True, help="output directory for report.md, report.json, PNGs")
    args = vars(parser.parse_args(argv))
    checkpoints, labels, data, out = (args.pop(k) for k in ("checkpoint", "label", "data", "out"))
    # Protocol: the paper's defaults, then what was given on the command line.
    cfg = config_from_args(ReportConfig(), args)
    setup_logging()
    rep = analyze_checkpoints(checkpoints, data, out, labels=labels, config=cfg)
    print(f"wrote {out}/report.md and {out}/report.json ({rep['seconds']['total']:.1f} s)")
    return rep


if __name__ == "__main__":
    run(main)
