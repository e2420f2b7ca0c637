"""What the ``paper`` preset costs: peak memory, FLOPs and seconds per training step at the batch
sizes that fit this machine, extrapolated to the paper's batch (world model B = 128, BC B = 256).

Each (model, batch, precision) point runs in a fresh subprocess, so that its peak resident set
(``ru_maxrss``) is its own. A world-model step is the real one: the ``paper`` ViT-Tiny encoder at
224 px on two views, the 6-block predictor, :class:`~tclewm_rl.losses.LeWMLoss` (prediction MSE +
SIGReg with J = 1024 directions; TC-LeWM), backward, gradient clipping and an AdamW step, on a
synthetic [B, T = 4] window. A BC step is the ``paper`` DiT head (width 384, depth 6) with
:class:`~tclewm_rl.losses.FlowMatchingBCLoss` on 34 cached visual tokens of width 192.

FLOPs are counted by ``torch.utils.flop_counter`` (matmuls and convolutions, forward + backward)
and are exactly linear in B; memory and seconds are fitted by least squares as ``a + b·B`` over
the measured points and extrapolated, which assumes activations grow linearly with B (they do:
nothing in either model is quadratic in B except SIGReg's [N, J] projections, which are linear in
B too). SIGReg and BatchNorm are batch statistics, so B = 128 cannot be reached exactly by
accumulating smaller batches: the extrapolation is what one B = 128 step would need.

    python benchmarks/paper_scale.py                               # WM B = 2, 4, 8; BC B = 16, 32, 64
    python benchmarks/paper_scale.py --wm-batches 2 4 --bc-batches 32 --steps 1 --precisions fp32
    python benchmarks/paper_scale.py --json out.json               # also write the points
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time


def _child(kind: str, batch: int, precision: str, steps: int, threads: int, device: str = "cpu") -> dict:
    import torch
    from tensordict import TensorDict
    from torch.utils.flop_counter import FlopCounterMode

    from tclewm_rl import keys

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    if kind == "wm":
        from tclewm_rl.checkpoints import build_world_model
        from tclewm_rl.losses import LeWMLoss
        from tclewm_rl.modules import get_preset

        cfg = get_preset("paper")
        e, p = cfg.encoder, cfg.predictor
        zero, one = torch.zeros(keys.ACTION_DIM), torch.ones(keys.ACTION_DIM)
        model = build_world_model(cfg, zero, one, targets_only=True)
        loss_fn = LeWMLoss(model, method="tc", num_directions=1024, seed=0)
        params = list(model.parameters())
        shape = (batch, 4, 3, e.image_size, e.image_size)
        td = TensorDict(
            {
                keys.PIXELS: {v: torch.randint(0, 256, shape, dtype=torch.uint8) for v in e.views},
                keys.ACTION: torch.randn(batch, 4, p.action_dim),
            },
            batch_size=[batch, 4],
        )

        def loss_of(out):
            return out["loss_pred"] + out["loss_sigreg"]
    else:
        from tclewm_rl.losses import FlowMatchingBCLoss
        from tclewm_rl.modules.dit_policy import DiTHeadConfig
        from tclewm_rl.modules.policy import VISUAL_TOKENS, make_bc_policy

        head = DiTHeadConfig.preset("paper", token_dim=192, num_tasks=10)
        model = make_bc_policy(head, action_mean=torch.zeros(7), action_std=torch.ones(7))
        loss_fn = FlowMatchingBCLoss(model)
        params = list(model.head.parameters())
        td = TensorDict(
            {
                VISUAL_TOKENS: torch.randn(batch, 34, 192),
                keys.TASK_ID: torch.randint(0, 10, (batch,)),
                keys.ACTION_CHUNK: torch.rand(batch, 8, 7) * 2 - 1,
            },
            [batch],
        )

        def loss_of(out):
            return out["loss_bc"]

    model.to(device).train()
    loss_fn.to(device)
    td = td.to(device)
    cuda = device.startswith("cuda")
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    rss_model = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # GiB (Linux: KiB)
    opt = torch.optim.AdamW(params, lr=5e-5, weight_decay=1e-3)
    with FlopCounterMode(display=False) as fc:
        loss_of(loss_fn(td)).backward()
    flops = fc.get_total_flops()
    opt.zero_grad(set_to_none=True)
    times, cpu_times = [], []
    for i in range(steps + 1):  # one warm-up step
        t0, c0 = time.perf_counter(), time.process_time()
        with torch.autocast(device.split(":")[0], dtype=torch.bfloat16, enabled=precision == "bf16"):
            loss = loss_of(loss_fn(td))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sync()
        if i:
            times.append(time.perf_counter() - t0)
            cpu_times.append(time.process_time() - c0)
    return {
        "kind": kind,
        "batch": batch,
        "precision": precision,
        "threads": threads,
        "device": torch.cuda.get_device_name() if cuda else "cpu",
        "peak_cuda_gib": torch.cuda.max_memory_allocated() / 2**30 if cuda else None,
        "flops": flops,
        "step_s": statistics.median(times),
        # process CPU time: with --threads 1 it is the step's time on a core of its own, even on a
        # shared machine (it excludes time spent waiting for a core); it sums threads otherwise
        "cpu_s": statistics.median(cpu_times),
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
        "model_rss_gib": rss_model,
        "loss": float(loss.detach()),
    }


def _fit(xs: list[float], ys: list[float]) -> tuple[float, float]:
    """Least-squares ``y = a + b·x``; with one point, a line through the origin."""
    if len(xs) == 1:
        return 0.0, ys[0] / xs[0]
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    b = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
    return my - b * mx, b


def extrapolate(points: list[dict], target: int) -> dict:
    """Memory, FLOPs and seconds of one step at batch ``target`` from the measured ``points`` (one
    kind and precision). FLOPs scale exactly with B (taken from the largest measured batch).

    Examples:
        >>> pts = [dict(batch=b, flops=10 * b, step_s=1 + b / 2, peak_rss_gib=2 + b / 4) for b in (1, 2, 4)]
        >>> e = extrapolate(pts, 8)
        >>> round(e["step_s"], 6), round(e["peak_rss_gib"], 6), e["flops"]
        (5.0, 4.0, 80.0)
    """
    xs = [float(p["batch"]) for p in points]
    big = max(points, key=lambda p: p["batch"])
    out = {"batch": target, "flops": big["flops"] / big["batch"] * target}
    for key in ("step_s", "cpu_s", "peak_rss_gib"):
        if key not in points[0]:
            continue
        a, b = _fit(xs, [float(p[key]) for p in points])
        out[key] = a + b * target
        out[f"{key}_per_sample"] = b
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--wm-batches", type=int, nargs="*", default=[2, 4, 8])
    ap.add_argument("--bc-batches", type=int, nargs="*", default=[16, 32, 64])
    ap.add_argument("--precisions", nargs="+", choices=["fp32", "bf16"], default=["fp32", "bf16"])
    ap.add_argument("--steps", type=int, default=2, help="timed steps per point, after one warm-up step")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: CPU time = time on a core)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda[:i] (scripts/gpu_check.sh uses cuda)")
    ap.add_argument("--json", help="also write every point and the extrapolations here")
    ap.add_argument("--child", nargs=3, metavar=("KIND", "BATCH", "PRECISION"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        kind, b, prec = args.child
        print(json.dumps(_child(kind, int(b), prec, args.steps, args.threads, args.device)))
        return

    points: list[dict] = []
    runs = [("wm", b) for b in args.wm_batches] + [("bc", b) for b in args.bc_batches]
    for kind, b in runs:
        for prec in args.precisions:
            cmd = [sys.executable, os.path.abspath(__file__), "--child", kind, str(b), prec, "--steps",
                   str(args.steps), "--threads", str(args.threads), "--device", args.device]  # fmt: skip
            res = subprocess.run(cmd, capture_output=True, text=True)
            if res.returncode:
                print(f"{kind} B={b} {prec}: failed ({res.stderr.strip().splitlines()[-1:]})", flush=True)
                continue
            pt = json.loads(res.stdout.strip().splitlines()[-1])
            points.append(pt)
            print(
                f"{kind} B={b:>3} {prec}: {pt['step_s']:7.2f} s/step (CPU {pt['cpu_s']:7.2f} s), "
                f"{pt['flops'] / 1e9:8.1f} GFLOP/step "
                f"({pt['flops'] / pt['step_s'] / 1e9:6.1f} GFLOP/s), peak RSS {pt['peak_rss_gib']:.2f} GiB "
                f"(model alone {pt['model_rss_gib']:.2f})"
                + (f", peak CUDA {pt['peak_cuda_gib']:.2f} GiB" if pt["peak_cuda_gib"] is not None else ""),
                flush=True,
            )
    extra = {}
    print("\nextrapolated to the paper's batch (linear fit a + b·B over the points above):")
    for kind, target in (("wm", 128), ("bc", 256)):
        for prec in args.precisions:
            pts = [p for p in points if p["kind"] == kind and p["precision"] == prec]
            if not pts:
                continue
            e = extrapolate(pts, target)
            extra[f"{kind}_{prec}"] = e
            print(
                f"{kind} B={target} {prec}: {e['step_s']:.1f} s/step on {args.device} "
                f"(process CPU {e['cpu_s']:.1f} s), "
                f"{e['flops'] / 1e12:.2f} TFLOP/step, peak RSS {e['peak_rss_gib']:.1f} GiB "
                f"({e['peak_rss_gib_per_sample'] * 1024:.0f} MiB per sample)"
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"points": points, "extrapolated": extra}, f, indent=1)


if __name__ == "__main__":
    main()
