"""Latency of the flow-matching BC policy: milliseconds per action chunk (all Euler steps, the
de-normalisation and the clamp) from cached visual tokens, at a few batch sizes.

The frozen encoder is not included (its cost belongs to the world model; with the token cache it
runs once per frame at evaluation). Evaluation env-steps/s against the env-only throughput, encoder
included, is measured by benchmarks/eval_throughput.py.

    python benchmarks/policy_latency.py                      # cpu preset, batch 1 and 16
    python benchmarks/policy_latency.py --presets cpu paper --threads 2
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch
from tensordict import TensorDict

from tclewm_rl import keys
from tclewm_rl.modules.dit_policy import DiTHeadConfig
from tclewm_rl.modules.policy import VISUAL_TOKENS, make_bc_policy

GOAL_MS = 20.0  # issue #5: <= 20 ms per chunk at batch 1 for the cpu preset


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", nargs="+", default=["cpu"], choices=["cpu", "paper"], help="head presets")
    p.add_argument("--batch-sizes", nargs="+", type=int, default=[1, 16], help="batch sizes")
    p.add_argument("--num-steps", type=int, default=10, help="Euler steps per chunk")
    p.add_argument("--token-dim", type=int, default=192, help="visual token width C (ViT-Tiny: 192)")
    p.add_argument("--num-tasks", type=int, default=10, help="task embedding size")
    p.add_argument("--repeats", type=int, default=50, help="timed chunks per setting")
    p.add_argument("--warmup", type=int, default=5, help="untimed chunks per setting")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--device", default="cpu", help="torch device")
    return p.parse_args(argv)


def time_chunks(policy, td, repeats, warmup, device):
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for _ in range(warmup):
        policy(td.clone(False))
    sync()
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.thread_time()
        policy(td.clone(False))
        sync()
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.thread_time() - c0) * 1e3)
    return wall, cpu


def main(argv=None):
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(0)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"# policy latency: {args.num_steps} Euler steps, 34 tokens x {args.token_dim}, "
        f"H={keys.ACTION_CHUNK_LEN}, "
        f"device={device}, threads={args.threads}, cpus={os.cpu_count()}, load avg (1 min) {load:.2f}"
    )
    rows = []
    for preset in args.presets:
        cfg = DiTHeadConfig.preset(preset, token_dim=args.token_dim, num_tasks=args.num_tasks)
        policy = (
            make_bc_policy(
                cfg,
                action_mean=torch.zeros(keys.ACTION_DIM),
                action_std=torch.ones(keys.ACTION_DIM),
                num_steps=args.num_steps,
            )
            .to(device)
            .eval()
        )
        with torch.no_grad():  # AdaLN-zero makes a fresh head's output 0; time a "trained-looking" one
            for prm in policy.head.parameters():
                prm.normal_(0, 0.02)
        n_params = sum(prm.numel() for prm in policy.head.parameters())
        for B in args.batch_sizes:
            td = TensorDict(
                {
                    VISUAL_TOKENS: torch.randn(B, 34, args.token_dim, device=device),
                    keys.TASK_ID: torch.randint(0, args.num_tasks, (B,), device=device),
                },
                [B],
                device=device,
            )
            wall, cpu = time_chunks(policy, td, args.repeats, args.warmup, device)
            med = statistics.median(wall)
            p90 = sorted(wall)[int(0.9 * (len(wall) - 1))]
            rows.append((preset, n_params, B, med, p90, statistics.median(cpu), med / B))
    # Wall time counts time the OS gave to other processes; thread CPU time does not, so on a shared
    # machine it is the better estimate of the latency on an idle core.
    header = ("preset", "params", "batch", "wall ms/chunk", "p90 wall", "CPU ms/chunk", "wall ms/sample")
    widths = (6, 7, 5, 13, 8, 12, 14)
    print("| " + " | ".join(f"{h:>{w}}" for h, w in zip(header, widths)) + " |")
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for preset, n, B, med, p90, cpu_med, per in rows:
        vals = (
            f"{preset:>6}",
            f"{n / 1e6:6.2f}M",
            f"{B:5d}",
            f"{med:13.2f}",
            f"{p90:8.2f}",
            f"{cpu_med:12.2f}",
        )
        print("| " + " | ".join(vals) + f" | {per:14.2f} |")
    for preset, _, B, med, _, cpu_med, _ in rows:
        if preset == "cpu" and B == 1 and device.type == "cpu":
            verdict = "meets" if med <= GOAL_MS else "MISSES"
            print(
                f"# cpu preset, batch 1: {med:.2f} ms wall ({cpu_med:.2f} ms CPU) per chunk; wall {verdict} "
                f"the {GOAL_MS:.0f} ms goal"
            )
    return rows


if __name__ == "__main__":
    main()
