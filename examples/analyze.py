"""Representation report over trained world-model checkpoints (paper appendix "Representation
Analysis Details" and "Additional Latent-Space Analysis").

    python examples/analyze.py --wm-checkpoint runs/wm_raw --wm-checkpoint runs/wm_tc \\
        --data data/spatial-wm --out outputs/analysis
    python examples/analyze.py --wm-checkpoint runs/wm_raw --wm-checkpoint runs/wm_tc \\
        --label Raw --label TC --data data/spatial-wm --out outputs/analysis --max-frames 20000 --device cuda

Encodes the dataset's frames with every frozen encoder and writes ``OUT/report.md`` (every figure,
checkpoints side by side, a Delta column for two), ``OUT/report.json`` (all numbers; schema in
``tclewm_rl.analysis.report``) and the PNGs. Every protocol option is a field of
``tclewm_rl.analysis.report.ReportConfig``.
"""

from __future__ import annotations

from pathlib import Path

from tclewm_rl.cli import REFERENCE_S, about, command, config_parser, finish, run, setup_logging

CONFIG = "tclewm_rl.analysis.report:ReportConfig"


def parse(argv: list[str] | None = None) -> dict:
    """The validated options of this command line (checkpoints, labels, data, out, config); runs nothing."""
    parser = config_parser(CONFIG, description=__doc__, argv=argv)
    parser.add_argument(
        "--wm-checkpoint",
        action="append",
        required=True,
        dest="checkpoint",
        metavar="WM_CHECKPOINT",
        help="world-model checkpoint.pt or run directory (repeat for more)",
    )
    parser.add_alias("--wm-checkpoint", "--checkpoint")
    parser.add_argument(
        "--label", action="append", default=None, help="column name per --wm-checkpoint, in order"
    )
    parser.add_argument("--data", required=True, help="dataset directory (DemoDataset)")
    parser.add_argument("--out", required=True, help="output directory for report.md, report.json, PNGs")
    args = vars(parser.parse_args(argv))
    checkpoints, labels, data, out = (args.pop(k) for k in ("checkpoint", "label", "data", "out"))
    if labels is not None and len(labels) != len(checkpoints):
        parser.error(f"{len(labels)} --label for {len(checkpoints)} --wm-checkpoint: give one per checkpoint")
    from tclewm_rl.analysis.report import ReportConfig
    from tclewm_rl.config import config_from_args

    # Protocol: the paper's defaults, then what was given on the command line.
    cfg = config_from_args(ReportConfig(), args)
    return dict(checkpoints=checkpoints, labels=labels, data=data, out=out, config=cfg)


def ending(opts: dict, rep: dict) -> dict:
    """What the run prints last (:func:`tclewm_rl.cli.finish`'s arguments)."""
    out = Path(opts["out"])
    key = "variance/consecutive/residual_share"
    shares = {lab: s.get(key) for lab, s in rep.get("scalars", {}).items()}
    listed = ", ".join(f"{lab} {v:.1%}" for lab, v in shares.items() if v is not None)
    meaning = (
        f"residual share of the variance over windows of consecutive frames: {listed} (the part of the "
        "latent that changes within a window, r = z − z̄; the paper's claim is that Raw LeWM suppresses it)."
        if listed
        else ""
    )
    nxt = [
        (
            command("train_bc.py", "--wm-checkpoint", ckpt, "--data", opts["data"], "--out", out / f"bc_{i}"),
            "does it matter in closed loop? BC on this encoder",
            about(20_000 * REFERENCE_S["bc_step"]),  # the cpu BC preset's steps
        )
        for i, ckpt in enumerate(opts["checkpoints"][:2])
    ]
    nxt.append((command("train_bc.py", "--wm-checkpoint", opts["checkpoints"][0], "--data", opts["data"],
                        "--steps", 2000, "--eval-rollouts", 0, "--out", out / "bc_quick"),
                "quick: 2,000 BC steps", about(2000 * REFERENCE_S["bc_step"])))  # fmt: skip
    return dict(
        done=f"analysed {len(opts['checkpoints'])} encoder(s) in {rep['seconds']['total']:.1f} s",
        outputs={"report": f"{out / 'report.md'}, {out / 'report.json'}", "figures": f"{out}/*.png"},
        meaning=meaning,
        next_steps=nxt,
    )


def main(argv: list[str] | None = None) -> dict:
    opts = parse(argv)
    setup_logging()
    from tclewm_rl.analysis.report import analyze_checkpoints

    rep = analyze_checkpoints(
        opts["checkpoints"], opts["data"], opts["out"], labels=opts["labels"], config=opts["config"]
    )
    finish(**ending(opts, rep))
    return rep


if __name__ == "__main__":
    run(main)
