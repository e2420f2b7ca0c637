"""Latent planning speed: one CEM call at LeWM's settings, TorchRL's planner against a bare loop.

Prints, all measured in this run on this machine (cpu preset predictor, fp32, a full h = 3
context, 300 candidates x 30 iterations x 5 blocks unless changed):

1. seconds per planning call of :class:`~tclewm_rl.planning.LatentCEMPlanner` (TorchRL's
   ``CEMPlanner`` stepping the latent env with ``env.step``; goal <= 1.5 s on 2 cores), and of the
   same planner with ``rollout="rollout"`` (``env.rollout``, which stacks every step's state);
2. its calls/s against :func:`~tclewm_rl.planning.bare_cem_plan`, the same algorithm as one batched
   loop on the same predictor and incremental path, without TorchRL (interleaved calls; goal >= 0.8);
3. the same call with the naive predictor (LeWM's rollout: the full forward over the h-frame
   window at every step), its FLOPs against the incremental path's, and the speed-up;
4. the predictor forward's achieved FLOP/s in a planning call as a share of a 2048^2 fp32 matmul
   timed in the same run;
5. the machine's load average before and after (other processes share the cores).

    python benchmarks/planning.py                        # cpu preset, 2 threads
    python benchmarks/planning.py --wm-checkpoint runs/wm --threads 1
    python benchmarks/planning.py --quick                # a smoke run (used by the tests)
"""

from __future__ import annotations

# isort: off
import tclewm_rl  # noqa: F401  # first: the thread policy must be in place before torch loads

# isort: on
import argparse
import json
import os
import statistics
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from tclewm_rl.modules import AdaLNZeroBlock, get_preset, make_predictor
from tclewm_rl.planning import (
    CTX_LATENT,
    GOAL_LATENT,
    LatentCEMPlanner,
    LatentPlanningEnv,
    bare_cem_plan,
    make_latent_env,
    make_start,
)
from tclewm_rl.threads import configure_threads


@torch.no_grad()
def naive_cem_plan(env, start, *, planning_horizon, optim_steps, num_candidates, top_k, past_actions):
    """The bare loop with LeWM's rollout: every step runs the full predictor over the window."""
    net, h = env.predictor, env.history
    N, K, H, A = num_candidates, top_k, planning_horizon, env.action_dim
    low, high = env.action_spec.space.low, env.action_spec.space.high
    z0, goal = start.get(CTX_LATENT).expand(N, h, env.latent_dim), start.get(GOAL_LATENT)
    past = past_actions.expand(N, h - 1, A)
    mean, std = torch.zeros(1, H, A), torch.ones(1, H, A)
    for _ in range(optim_steps):
        actions = mean + std * torch.randn(N, H, A)
        actions[:1] = mean
        actions = torch.maximum(torch.minimum(actions, high), low)
        acts = torch.cat([past, actions], 1)
        z = z0
        for t in range(H):
            z = torch.cat([z, net(z[:, -h:], acts[:, t : t + h])[:, -1:]], 1)
        top = (z[:, -1] - goal).square().sum(-1).topk(K, largest=False).indices
        mean, std = actions[top].mean(0, keepdim=True), actions[top].std(0, keepdim=True)
    return mean[0]


def matmul_flops(n: int = 2048, reps: int = 5) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    t0 = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - t0)


def _count_flops(fn) -> int:
    with FlopCounterMode(display=False) as fc:
        fn()
    return fc.get_total_flops()


def _timed(fn, cpu: list | None = None) -> float:
    """Wall seconds of ``fn()``; its process CPU seconds (all threads) are appended to ``cpu``."""
    c0, t0 = time.process_time(), time.perf_counter()
    fn()
    wall = time.perf_counter() - t0
    if cpu is not None:
        cpu.append(time.process_time() - c0)
    return wall


def _loadavg() -> str:
    try:
        return " ".join(open("/proc/loadavg").read().split()[:3])
    except OSError:
        return "n/a"


def _cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--wm-checkpoint", help="a trained world model (default: the cpu preset, random weights)")
    p.add_argument("--candidates", type=int, default=300)
    p.add_argument("--top-k", type=int, default=30)
    p.add_argument("--iterations", type=int, default=30)
    p.add_argument("--horizon", type=int, default=5, help="action blocks per plan")
    p.add_argument("--calls", type=int, default=5, help="timed calls of each planner (after one warm-up)")
    p.add_argument("--naive-calls", type=int, default=1, help="timed calls of the naive-predictor loop")
    p.add_argument("--threads", type=int, default=2, help="torch threads (0: the library's thread policy)")
    p.add_argument("--json", help="also write the numbers to this file")
    p.add_argument("--quick", action="store_true", help="tiny settings: a smoke run")
    args = p.parse_args(argv)
    if args.quick:
        args.candidates, args.top_k, args.iterations, args.calls = 20, 4, 2, 1
    threads = configure_threads(args.threads)
    torch.manual_seed(0)

    if args.wm_checkpoint:
        from tclewm_rl.checkpoints import load_world_model

        wm, _ = load_world_model(args.wm_checkpoint)
        env = make_latent_env(wm, horizon=args.horizon)
        source = f"checkpoint {args.wm_checkpoint}"
    else:
        cfg = get_preset("cpu")
        net = make_predictor(cfg.predictor, latent_dim=cfg.latent_dim)
        with torch.no_grad():  # open the zero-initialised gates, as training does (same FLOPs)
            for m in net.modules():
                if isinstance(m, AdaLNZeroBlock):
                    m.modulation[-1].weight.normal_(0, 0.02)
        A = net.action_dim
        env = LatentPlanningEnv(net.eval(), -2 * torch.ones(A), 2 * torch.ones(A), horizon=args.horizon)
        source = "cpu preset, random weights"
    h, D, A = env.history, env.latent_dim, env.action_dim
    past = torch.randn(h - 1, A).clamp(-2, 2)
    start = env.reset(make_start(torch.randn(h, D), past, torch.randn(D), history=h))
    kw = dict(planning_horizon=args.horizon, optim_steps=args.iterations, num_candidates=args.candidates,
              top_k=args.top_k)  # fmt: skip
    planner = LatentCEMPlanner(env, args.horizon, args.iterations, args.candidates, args.top_k)
    planner_rollout = LatentCEMPlanner(
        env, args.horizon, args.iterations, args.candidates, args.top_k, rollout="rollout"
    )

    def torchrl_call():
        planner(start.clone(False))

    def torchrl_rollout_call():
        planner_rollout(start.clone(False))

    def bare_call():
        bare_cem_plan(env, start, **kw)

    def naive_call():
        naive_cem_plan(env, start, past_actions=past, **kw)

    load_before = _loadavg()
    print(f"machine: {_cpu_name()}, {os.cpu_count()} CPUs, torch threads {threads}, load {load_before}")
    print(f"model: {source}; h={h}, D={D}, A={A}; CEM {args.candidates} x {args.iterations} x {args.horizon}")
    flops_inc = _count_flops(bare_call)
    flops_naive = _count_flops(naive_call)
    print(f"FLOPs per call: incremental {flops_inc / 1e9:.1f} GFLOP, naive {flops_naive / 1e9:.1f} GFLOP "
          f"({flops_naive / flops_inc:.2f}x)")  # fmt: skip
    torchrl_call(), torchrl_rollout_call(), bare_call()  # warm-up
    t_torchrl, t_rollout, t_bare, c_torchrl, c_bare = [], [], [], [], []
    for _ in range(args.calls):  # interleaved, so a load change hits all
        t_torchrl.append(_timed(torchrl_call, c_torchrl))
        t_bare.append(_timed(bare_call, c_bare))
        t_rollout.append(_timed(torchrl_rollout_call))
    t_naive = [_timed(naive_call) for _ in range(args.naive_calls)]
    peak = matmul_flops()
    load_after = _loadavg()
    s_torchrl, s_bare, s_naive = (statistics.median(t) for t in (t_torchrl, t_bare, t_naive))
    s_rollout = statistics.median(t_rollout)
    res = {
        "machine": _cpu_name(),
        "threads": threads,
        "load_before": load_before,
        "load_after": load_after,
        "settings": {
            "candidates": args.candidates,
            "top_k": args.top_k,
            "iterations": args.iterations,
            "horizon": args.horizon,
            "source": source,
        },  # fmt: skip
        "seconds_per_call": {
            "torchrl": s_torchrl,
            "torchrl_env_rollout": s_rollout,
            "bare": s_bare,
            "naive": s_naive,
        },  # fmt: skip
        "seconds_per_call_all": {
            "torchrl": t_torchrl,
            "torchrl_env_rollout": t_rollout,
            "bare": t_bare,
            "naive": t_naive,
        },  # fmt: skip
        # CPU seconds of the process (all its threads): less sensitive to other processes than wall
        # time; with one thread it approximates the wall time on an idle core
        "cpu_seconds_per_call": {"torchrl": statistics.median(c_torchrl), "bare": statistics.median(c_bare)},
        "torchrl_over_bare_calls_per_s": s_bare / s_torchrl,
        "torchrl_env_rollout_over_bare_calls_per_s": s_bare / s_rollout,
        "naive_over_incremental_seconds": s_naive / s_bare,
        "gflop_per_call": {"incremental": flops_inc / 1e9, "naive": flops_naive / 1e9},
        "matmul_gflops": peak / 1e9,
        "share_of_matmul": {
            "torchrl": flops_inc / s_torchrl / peak,
            "bare": flops_inc / s_bare / peak,
            "naive": flops_naive / s_naive / peak,
        },  # fmt: skip
    }
    print(f"seconds per planning call (median of {args.calls}): TorchRL planner {s_torchrl:.3f} s "
          f"(goal <= 1.5 s), with env.rollout {s_rollout:.3f} s, bare loop {s_bare:.3f} s; naive predictor "
          f"{s_naive:.3f} s")  # fmt: skip
    cs = res["cpu_seconds_per_call"]
    print(
        f"CPU seconds per call (all threads): TorchRL planner {cs['torchrl']:.3f} s, "
        f"bare loop {cs['bare']:.3f} s"
    )
    print(f"TorchRL/bare calls/s ratio: {res['torchrl_over_bare_calls_per_s']:.3f} (goal >= 0.8; with "
          f"env.rollout {res['torchrl_env_rollout_over_bare_calls_per_s']:.3f}); "
          f"incremental speed-up over naive: {res['naive_over_incremental_seconds']:.2f}x")  # fmt: skip
    sh = res["share_of_matmul"]
    print(f"achieved FLOP/s as a share of a 2048^2 fp32 matmul ({peak / 1e9:.0f} GFLOP/s): TorchRL "
          f"{100 * sh['torchrl']:.1f} %, bare {100 * sh['bare']:.1f} %, "
          f"naive {100 * sh['naive']:.1f} %")  # fmt: skip
    print(f"load average before {load_before}, after {load_after}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return res


if __name__ == "__main__":
    main()
