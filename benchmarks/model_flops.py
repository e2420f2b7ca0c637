"""Parameter counts, FLOPs and forward+backward(+AdamW) step time of the world model.

Runs the TensorDict world model on a synthetic [B, T] window (two uint8 views, stacked actions)
with a stand-in loss (next-latent MSE + mean square of the latent; SIGReg is timed in
benchmarks/sigreg.py), in fp32 and under ``torch.autocast(device, torch.bfloat16)``.

    python benchmarks/model_flops.py                       # cpu preset, B=32, T=4, 1 thread
    python benchmarks/model_flops.py --preset paper --batch 8 --steps 3
    python benchmarks/model_flops.py --set encoder.width=96 --set predictor.depth=3
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch
from tensordict import TensorDict
from torch.utils.flop_counter import FlopCounterMode

from tclewm_rl import keys
from tclewm_rl.modules import get_preset, make_world_model, parameter_count


def _apply_overrides(cfg, overrides: list[str]):
    for item in overrides:
        path, _, value = item.partition("=")
        part, _, name = path.partition(".")
        sub = getattr(cfg, part)
        old = getattr(sub, name)
        new = type(old)(float(value)) if isinstance(old, (int, float)) else type(old)(value)
        setattr(cfg, part, dataclasses.replace(sub, **{name: new}))
    return cfg


def _batch(cfg, B: int, T: int, device: str) -> TensorDict:
    e, p = cfg.encoder, cfg.predictor
    shape = (B, T, 3, e.image_size, e.image_size)
    pixels = {v: torch.randint(0, 256, shape, dtype=torch.uint8, device=device) for v in e.views}
    action = torch.randn(B, T, p.action_dim, device=device)
    return TensorDict({keys.PIXELS: pixels, keys.ACTION: action}, batch_size=[B, T], device=device)


def _loss(out: TensorDict) -> torch.Tensor:
    z, zp = out[keys.LATENT], out[keys.PRED_LATENT]
    return (zp[:, :-1].float() - z[:, 1:].float()).square().mean() + z.float().square().mean()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="cpu", help="world-model preset (cpu | paper)")
    ap.add_argument("--set", action="append", default=[], help="override, e.g. encoder.width=96 (repeatable)")
    ap.add_argument("--batch", type=int, default=32, help="B")
    ap.add_argument("--time", type=int, default=4, help="T, frames per window")
    ap.add_argument("--steps", type=int, default=10, help="timed steps per precision (after 2 warm-up steps)")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--precision", choices=["fp32", "bf16", "both"], default="both")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = _apply_overrides(get_preset(args.preset), args.set)
    wm = make_world_model(cfg).to(args.device)
    enc, pred = wm["encoder"].module, wm["predictor"].module
    print(f"config: {cfg}")
    print(
        f"params: total {parameter_count(wm) / 1e6:.3f} M = encoder {parameter_count(enc) / 1e6:.3f} M "
        f"(ViT {parameter_count(enc.vit) / 1e6:.3f} M) + predictor {parameter_count(pred) / 1e6:.3f} M"
    )
    B, T = args.batch, args.time
    td = _batch(cfg, B, T, args.device)
    with FlopCounterMode(display=False) as fc:
        _loss(wm(td.clone(False))).backward()
    flops = fc.get_total_flops()
    print(f"FLOPs per forward+backward at B={B}, T={T}: {flops / 1e9:.2f} GFLOP")

    init_state = {k: v.clone() for k, v in wm.state_dict().items()}
    precisions = ["fp32", "bf16"] if args.precision == "both" else [args.precision]
    sync = torch.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)
    for precision in precisions:
        # same start for each precision, so the printed losses are comparable
        torch.manual_seed(0)
        wm.load_state_dict(init_state)
        opt = torch.optim.AdamW(wm.parameters(), lr=1e-4)
        times, cpu_times = [], []
        for i in range(args.steps + 2):
            t0, c0 = time.perf_counter(), time.process_time()
            with torch.autocast(args.device.split(":")[0], dtype=torch.bfloat16, enabled=precision == "bf16"):
                loss = _loss(wm(td.clone(False)))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sync()
            if i >= 2:
                times.append(time.perf_counter() - t0)
                cpu_times.append(time.process_time() - c0)
        times.sort()
        cpu_times.sort()
        med = times[len(times) // 2]
        print(
            f"{precision}: step median {med * 1e3:.1f} ms "
            f"(min {times[0] * 1e3:.1f}, max {times[-1] * 1e3:.1f}) "
            f"over {len(times)} steps, {flops / med / 1e12:.3f} TFLOP/s; process CPU time median "
            f"{cpu_times[len(cpu_times) // 2] * 1e3:.1f} ms (sums all threads; with 1 thread it excludes "
            f"time waiting for a core on a shared machine); loss {loss.item():.4f}"
        )


if __name__ == "__main__":
    main()
