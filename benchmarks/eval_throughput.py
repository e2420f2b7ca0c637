"""Closed-loop evaluation throughput: env steps/s with the BC policy in the loop against the same
envs stepped by random actions (env-only), through the same TorchRL collector, in the same run.

    python benchmarks/eval_throughput.py                              # smoke suite, untrained cpu policy
    python benchmarks/eval_throughput.py --policy runs/bc --suite spatial --task pick_place_bowl
    python benchmarks/eval_throughput.py --workers 2 --frames 2000

Without ``--policy`` the policy is an untrained cpu-preset one (a randomly initialised frozen
cpu-preset encoder + the cpu DiT head): it costs exactly what a trained one costs. The policy
re-plans every ``--execution-horizon`` steps (default H = 8), so its cost per env step is one
encoder pass + 10 Euler steps per 8 env steps. Timing starts at the first collected batch
(worker start-up excluded) and counts steps of all workers.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import argparse  # noqa: E402
import functools  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default="", help="BC checkpoint (default: an untrained cpu-preset policy)")
    p.add_argument("--suite", default="smoke")
    p.add_argument("--task", default="pick_place_bowl")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument(
        "--workers", type=int, default=1, help="env workers (1: Collector, >1: MultiSyncCollector)"
    )
    p.add_argument("--frames", type=int, default=600, help="timed env steps per measurement")
    p.add_argument("--execution-horizon", type=int, default=0, help="actions per chunk (0: H)")
    p.add_argument("--threads", type=int, default=1, help="torch threads per process")
    return p.parse_args(argv)


def untrained_actor(execution_horizon: int = 0, seed: int = 0):
    """The cpu-preset policy with random weights (random frozen encoder) in a chunk executor."""
    from tclewm_rl import keys
    from tclewm_rl.modules.dit_policy import DiTHeadConfig
    from tclewm_rl.modules.factories import make_encoder
    from tclewm_rl.modules.policy import ActionChunkExecutor, ViewTokensAdapter, make_bc_policy
    from tclewm_rl.modules.presets import get_preset

    torch.manual_seed(seed)
    enc_cfg = get_preset("cpu").encoder
    encoder = ViewTokensAdapter(make_encoder(enc_cfg), cameras=enc_cfg.views)
    cfg = DiTHeadConfig.preset("cpu", token_dim=enc_cfg.width, num_tasks=10)
    zeros, ones = torch.zeros(keys.ACTION_DIM), torch.ones(keys.ACTION_DIM)
    policy = make_bc_policy(cfg, action_mean=zeros, action_std=ones, encoder=encoder)
    with torch.no_grad():  # AdaLN-zero makes a fresh head's output 0; time a "trained-looking" one
        for prm in policy.head.parameters():
            prm.normal_(0, 0.02)
    return ActionChunkExecutor(policy.eval(), execution_horizon=execution_horizon or None)


def random_actor(suite: str, task: str):
    from torchrl.envs.utils import RandomPolicy

    from tclewm_rl.envs import make_env

    env = make_env(suite, task, cameras=())
    try:
        return RandomPolicy(env.action_spec)
    finally:
        env.close()


def steps_per_s(env_fns, factory, frames: int, backend: str) -> tuple[float, int]:
    from tclewm_rl.collectors import torchrl_collectors

    Collector, MultiSyncCollector = torchrl_collectors()  # without TorchRL's WeightUpdaterBase warnings
    kw = dict(frames_per_batch=64 * len(env_fns), total_frames=-1, auto_register_policy_transforms=False)
    if backend == "direct":
        collector = Collector(env_fns[0], policy_factory=factory, **kw)
    else:
        collector = MultiSyncCollector(list(env_fns), policy_factory=factory, cat_results="stack", **kw)
    n, t0 = 0, None
    try:
        for batch in collector:
            if t0 is None:  # the first batch includes worker start-up: not timed
                t0 = time.perf_counter()
                continue
            n += batch.numel()
            if n >= frames:
                break
    finally:
        collector.shutdown()
    return n / (time.perf_counter() - t0), n


def main(argv=None):
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    from tclewm_rl.collectors.evaluate import make_bc_actor, make_eval_env

    backend = "direct" if args.workers == 1 else "process"
    env_fns = [
        functools.partial(
            make_eval_env,
            args.suite,
            args.task,
            slots=list(range(50)),
            num_states=50,
            image_size=args.image_size,
            seed=w,
        )  # fmt: skip
        for w in range(args.workers)
    ]
    if args.policy:
        policy = functools.partial(make_bc_actor, args.policy, execution_horizon=args.execution_horizon)
    else:
        policy = functools.partial(untrained_actor, args.execution_horizon)
    load = os.getloadavg()[0]
    print(
        f"# eval throughput: {args.suite}/{args.task}, {args.image_size} px, both cameras, {args.workers} "
        f"worker(s) ({backend}), torch threads {args.threads}, cpus {os.cpu_count()}, load avg {load:.2f}"
    )
    random_policy = functools.partial(random_actor, args.suite, args.task)
    env_only, n_env = steps_per_s(env_fns, random_policy, args.frames, backend)
    with_policy, n_pol = steps_per_s(env_fns, policy, args.frames, backend)
    print("| loop | env steps/s | steps timed |")
    print("|---|---|---|")
    print(f"| env only (random actions) | {env_only:.1f} | {n_env} |")
    print(f"| BC policy in the loop ({'checkpoint' if args.policy else 'untrained cpu preset'}) | "
          f"{with_policy:.1f} | {n_pol} |")  # fmt: skip
    print(f"# evaluation runs at {with_policy / env_only:.2f}x the env-only throughput")
    return {"env_only": env_only, "with_policy": with_policy}


if __name__ == "__main__":
    main()
