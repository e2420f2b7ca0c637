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
5. the start's context computed once per call (``ARPredictor.share_prefix``, the default) against
   the per-row path of every candidate (``share_prefix = False``, the path before it): both
   planners' calls/s ratio, interleaved calls, and the FLOPs of both;
6. the planner with its predictor's planning path compiled (``compile_planning``, torch.compile):
   at the round's torch threads, and with the candidates split over ``--workers`` Python threads
   of one torch thread each (``LatentCEMPlanner(workers=...)``, which uses ``--workers`` cores
   whatever the round's thread count), and the bare loop compiled; ``--no-compile`` leaves them out;
7. with ``--bf16 yes`` (default ``auto``: where the CPU has bf16 matrix units, such as AMX), the
   planner and the bare loop with the predictor under bf16 autocast (``precision="bf16"`` of the
   latent env), eager and (unless ``--no-compile``) compiled at the round's torch threads (not on
   worker threads: compiled bf16 there hangs at its first call, a known deadlock);
8. the CPU kind, and the machine's load average before and after each thread count (other
   processes share the cores).

Every timing is repeated for each ``--threads`` value (default 1 and 2) in the same run.

    python benchmarks/planning.py                        # cpu preset, 1 and 2 threads
    python benchmarks/planning.py --wm-checkpoint runs/wm --threads 1
    python benchmarks/planning.py --quick                # a smoke run (used by the tests)
    python benchmarks/planning.py --threads 2 --bf16 yes # the bf16 rows too (AMX Xeon: the fast path)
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

from tclewm_rl.config import cpu_supports_bf16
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


def _env_copy(env, predictor, precision: str = "fp32"):
    """The same latent env over another predictor (a copy, to compile without touching ``env``)."""
    low, high = env.action_spec.space.low, env.action_spec.space.high
    return LatentPlanningEnv(predictor, low, high, horizon=env.horizon, precision=precision)


def _no_share(env):
    """A context manager: the predictor's per-row path (no shared prefix) while it is open."""
    import contextlib

    pred = getattr(env.predictor, "predictor", env.predictor)

    @contextlib.contextmanager
    def ctx():
        before = pred.share_prefix
        pred.share_prefix = False
        try:
            yield
        finally:
            pred.share_prefix = before

    return ctx()


def _time_at(threads: int, calls: dict, args, prepare=None) -> dict:
    """Every timing at ``threads`` torch threads: interleaved calls of each planner, then the naive
    (``prepare(threads)`` first: the compiled kernels' thread count is fixed when they compile)."""
    threads = configure_threads(threads)
    if prepare is not None:
        prepare(threads)
    load_before = _loadavg()
    for fn in calls.values():  # warm-up at this thread count
        fn()
    names = [n for n in calls if n != "naive"]
    wall = {n: [] for n in names}
    cpu = {n: [] for n in names}
    for _ in range(args.calls):  # interleaved, so a load change hits all
        for n in names:
            wall[n].append(_timed(calls[n], cpu[n]))
    wall["naive"] = [_timed(calls["naive"]) for _ in range(args.naive_calls)]
    peak = matmul_flops()
    return {
        "threads": threads,
        "load_before": load_before,
        "load_after": _loadavg(),
        "seconds_per_call": {n: statistics.median(t) for n, t in wall.items()},
        "seconds_per_call_all": wall,
        # CPU seconds of the process (all its threads): less sensitive to other processes than wall
        # time; with one thread it approximates the wall time on an idle core
        "cpu_seconds_per_call": {n: statistics.median(c) for n, c in cpu.items()},
        "matmul_gflops": peak / 1e9,
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--wm-checkpoint", help="a trained world model (default: the cpu preset, random weights)")
    p.add_argument("--candidates", type=int, default=300)
    p.add_argument("--top-k", type=int, default=30)
    p.add_argument("--iterations", type=int, default=30)
    p.add_argument("--horizon", type=int, default=5, help="action blocks per plan")
    p.add_argument("--calls", type=int, default=5, help="timed calls of each planner (after one warm-up)")
    p.add_argument("--naive-calls", type=int, default=1, help="timed calls of the naive-predictor loop")
    p.add_argument(
        "--threads", type=int, nargs="+", default=[1, 2],
        help="torch threads, one measurement each (0: the library's thread policy)",
    )  # fmt: skip
    p.add_argument("--workers", type=int, default=2, help="Python threads of the split-candidates rows")
    p.add_argument("--no-compile", action="store_true", help="leave out the compiled rows (no C++ compiler)")
    p.add_argument(
        "--bf16", choices=("auto", "yes", "no"), default="auto",
        help="also time the planner under bf16 autocast (auto: where the CPU has bf16 matrix units)",
    )  # fmt: skip
    p.add_argument("--json", help="also write the numbers to this file")
    p.add_argument("--quick", action="store_true", help="tiny settings: a smoke run")
    args = p.parse_args(argv)
    if args.quick:
        args.candidates, args.top_k, args.iterations, args.calls = 20, 4, 2, 1
    configure_threads(args.threads[0])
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

    def torchrl_per_row_call():
        with _no_share(env):
            torchrl_call()

    def bare_per_row_call():
        with _no_share(env):
            bare_call()

    calls = {"torchrl": torchrl_call, "bare": bare_call, "torchrl_env_rollout": torchrl_rollout_call,
             "torchrl_per_row": torchrl_per_row_call, "bare_per_row": bare_per_row_call,
             "naive": naive_call}  # fmt: skip
    at_round_threads = []  # the envs whose compiled kernels take each round's thread count
    if not args.no_compile:
        import copy

        # each compiled variant on its own copy of the predictor (the eager rows stay eager)
        env_c, env_w = (_env_copy(env, copy.deepcopy(env.predictor)) for _ in range(2))
        planner_c = LatentCEMPlanner(env_c, args.horizon, args.iterations, args.candidates, args.top_k)
        planner_w = LatentCEMPlanner(
            env_w, args.horizon, args.iterations, args.candidates, args.top_k, workers=args.workers
        )
        env_w.predictor.compile_planning(threads=1)

        at_round_threads.append(env_c)
        calls["torchrl_compiled"] = lambda: planner_c(start.clone(False))
        calls["torchrl_compiled_workers"] = lambda: planner_w(start.clone(False))
        calls["bare_compiled"] = lambda: bare_cem_plan(env_c, start, **kw)
    bf16 = args.bf16 == "yes" or (args.bf16 == "auto" and cpu_supports_bf16())
    if bf16:
        import copy

        env_b = _env_copy(env, env.predictor, "bf16")  # eager: shares the fp32 rows' predictor
        start_b = env_b.reset(make_start(start[CTX_LATENT], past, start[GOAL_LATENT], history=h))
        planner_b = LatentCEMPlanner(env_b, args.horizon, args.iterations, args.candidates, args.top_k)
        calls["torchrl_bf16"] = lambda: planner_b(start_b.clone(False))
        calls["bare_bf16"] = lambda: bare_cem_plan(env_b, start_b, **kw)
        if not args.no_compile:
            # compiled at the round's torch threads, on one Python thread: compiled bf16 on worker
            # threads hangs at its first call (a known deadlock; LatentCEMPlanner refuses it)
            env_bc = _env_copy(env, copy.deepcopy(env.predictor), "bf16")
            planner_bc = LatentCEMPlanner(env_bc, args.horizon, args.iterations, args.candidates, args.top_k)
            at_round_threads.append(env_bc)
            calls["torchrl_bf16_compiled"] = lambda: planner_bc(start_b.clone(False))
    cpu_name = _cpu_name()
    print(f"machine: {cpu_name}, {os.cpu_count()} CPUs, load {_loadavg()}")
    print(f"model: {source}; h={h}, D={D}, A={A}; CEM {args.candidates} x {args.iterations} x {args.horizon}")
    flops_inc = _count_flops(bare_call)
    flops_per_row = _count_flops(bare_per_row_call)
    flops_naive = _count_flops(naive_call)
    print(f"FLOPs per call: incremental {flops_inc / 1e9:.1f} GFLOP (per-row path without the shared "
          f"context {flops_per_row / 1e9:.1f}, {1 - flops_inc / flops_per_row:.1%} fewer), naive "
          f"{flops_naive / 1e9:.1f} GFLOP ({flops_naive / flops_inc:.2f}x)")  # fmt: skip

    def prepare(threads):  # the compiled kernels' thread count is fixed when they compile
        for e in at_round_threads:
            e.predictor.compile_planning(threads=threads)

    runs = [_time_at(t, calls, args, prepare) for t in args.threads]
    for r in runs:
        s, peak = r["seconds_per_call"], r["matmul_gflops"] * 1e9
        r["torchrl_over_bare_calls_per_s"] = s["bare"] / s["torchrl"]
        r["torchrl_env_rollout_over_bare_calls_per_s"] = s["bare"] / s["torchrl_env_rollout"]
        r["naive_over_incremental_seconds"] = s["naive"] / s["bare"]
        # > 1: computing the start's context once is faster than every candidate's own copy of it
        r["shared_over_per_row_calls_per_s"] = {
            "torchrl": s["torchrl_per_row"] / s["torchrl"],
            "bare": s["bare_per_row"] / s["bare"],
        }
        r["share_of_matmul"] = {
            "torchrl": flops_inc / s["torchrl"] / peak,
            "bare": flops_inc / s["bare"] / peak,
            "naive": flops_naive / s["naive"] / peak,
        }
        cs = r["cpu_seconds_per_call"]
        print(f"\n{r['threads']} thread(s), load average before {r['load_before']}, after {r['load_after']}:")
        print(f"  seconds per planning call (median of {args.calls}): TorchRL planner {s['torchrl']:.3f} s "
              f"(goal <= 1.5 s on 2 cores), with env.rollout {s['torchrl_env_rollout']:.3f} s, bare loop "
              f"{s['bare']:.3f} s; naive predictor {s['naive']:.3f} s")  # fmt: skip
        print(f"  CPU seconds per call (all threads): TorchRL planner {cs['torchrl']:.3f} s, "
              f"bare loop {cs['bare']:.3f} s")  # fmt: skip
        print(f"  TorchRL/bare calls/s ratio: {r['torchrl_over_bare_calls_per_s']:.3f} (goal >= 0.8; with "
              f"env.rollout {r['torchrl_env_rollout_over_bare_calls_per_s']:.3f}); "
              f"incremental speed-up over naive: {r['naive_over_incremental_seconds']:.2f}x")  # fmt: skip
        sp = r["shared_over_per_row_calls_per_s"]
        print(f"  shared context / per-row calls/s ratio: TorchRL {sp['torchrl']:.3f}, bare {sp['bare']:.3f} "
              f"(per-row: TorchRL {s['torchrl_per_row']:.3f} s, bare {s['bare_per_row']:.3f} s)")  # fmt: skip
        if "torchrl_compiled" in s:
            r["compiled_over_eager_calls_per_s"] = {
                "torchrl": s["torchrl"] / s["torchrl_compiled"],
                "torchrl_workers": s["torchrl"] / s["torchrl_compiled_workers"],
                "bare": s["bare"] / s["bare_compiled"],
            }
            print(f"  compiled planning path: TorchRL planner {s['torchrl_compiled']:.3f} s; with the "
                  "candidates "
                  f"split over {args.workers} worker threads (1 torch thread each, {args.workers} cores) "
                  f"{s['torchrl_compiled_workers']:.3f} s (goal <= 1.5 s on 2 cores); bare loop "
                  f"{s['bare_compiled']:.3f} s")  # fmt: skip
        if "torchrl_bf16" in s:
            r["bf16_over_fp32_calls_per_s"] = {"torchrl": s["torchrl"] / s["torchrl_bf16"],
                                               "bare": s["bare"] / s["bare_bf16"]}  # fmt: skip
            line = (f"  bf16 autocast: TorchRL planner {s['torchrl_bf16']:.3f} s "
                    f"({r['bf16_over_fp32_calls_per_s']['torchrl']:.2f}x fp32's calls/s), bare loop "
                    f"{s['bare_bf16']:.3f} s")  # fmt: skip
            if "torchrl_bf16_compiled" in s:
                line += f"; compiled {s['torchrl_bf16_compiled']:.3f} s (goal <= 1.5 s on 2 cores)"
            print(line + ("" if cpu_supports_bf16() else " [no bf16 matrix units: emulated]"))
        sh = r["share_of_matmul"]
        print(f"  achieved FLOP/s as a share of a 2048^2 fp32 matmul ({r['matmul_gflops']:.0f} GFLOP/s): "
              f"TorchRL {100 * sh['torchrl']:.1f} %, bare {100 * sh['bare']:.1f} %, "
              f"naive {100 * sh['naive']:.1f} %")  # fmt: skip
    first = runs[0]
    res = {
        "machine": cpu_name,
        "cpus": os.cpu_count(),
        "settings": {
            "candidates": args.candidates,
            "top_k": args.top_k,
            "iterations": args.iterations,
            "horizon": args.horizon,
            "source": source,
            "bf16": bf16,
        },  # fmt: skip
        "gflop_per_call": {
            "incremental": flops_inc / 1e9,
            "per_row": flops_per_row / 1e9,
            "naive": flops_naive / 1e9,
        },  # fmt: skip
        "by_threads": runs,
        # the first --threads value's numbers at the top level, as before several thread counts
        **{k: v for k, v in first.items()},
    }
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return res


if __name__ == "__main__":
    main()
