"""Environment throughput: TorchRL env vs a bare MuJoCo loop, and ParallelEnv scaling.

For each image size, both cameras rendered every step:

* ``torchrl``: ``env.rollout(N)`` with random actions through :class:`tclewm_rl.envs.TableTopEnv`;
* ``bare``: the same compiled model and render settings driven directly (10 ``mj_step`` per control
  step with the same inner-loop servo, both cameras through one ``mujoco.Renderer``) — the cost floor;
* ``ratio`` = torchrl / bare (goal >= 0.8).

Then ``ParallelEnv`` with 2 workers vs 1 env (goal >= 1.6x), with TorchRL's default shared-memory
buffers (the parent spin-waits on the workers: it needs a core of its own) and with
``use_buffers=False`` (the parent blocks on the pipes), and with our ``YieldingParallelEnv``.

    python benchmarks/env_throughput.py --steps 300 --out outputs/bench
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from torchrl.envs import ParallelEnv  # noqa: E402

from tclewm_rl.envs import YieldingParallelEnv, make_env  # noqa: E402
from tclewm_rl.envs.scene import CONTROL_SUBSTEPS  # noqa: E402


def bench_torchrl(env, steps: int) -> float:
    env.set_seed(0)
    env.rollout(5, break_when_any_done=False)  # warm-up (renderer creation)
    t = time.perf_counter()
    env.rollout(steps, break_when_any_done=False)
    return steps / (time.perf_counter() - t)


def bench_bare(env, steps: int) -> float:
    """Same model, same controller servo and render settings, no TorchRL/observation plumbing."""
    sim = env.sim
    sim.reset(np.random.default_rng(0))
    sim.render()  # creates the renderer with the env's settings
    m, d, ctrl, renderer = sim.model, sim.data, sim.controller, sim._renderer
    cams = list(sim._cam_ids.values())
    opt = sim._scene_option
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (steps, 7))
    t = time.perf_counter()
    for i in range(steps):
        ctrl.set_action(actions[i])
        for _ in range(CONTROL_SUBSTEPS):
            ctrl.apply()
            mujoco.mj_step(m, d)
        for cam in cams:
            renderer.update_scene(d, camera=cam, scene_option=opt)
            renderer.render()
        if i % 200 == 199:
            sim.reset(rng)
    return steps / (time.perf_counter() - t)


def _independent_worker(args) -> float:
    suite, task, size, steps = args
    torch.set_num_threads(1)
    return bench_torchrl(make_env(suite, task, image_size=size), steps)


def bench_independent(suite: str, task: str, size: int, steps: int, procs: int) -> float:
    """``procs`` independent env processes (no lock-step parent), total steps/s; with 2, the
    ceiling for 2 workers; with 1, a baseline in a fresh process (this process has built
    several envs and renderers by then, which makes its own 1-env figure noisier)."""
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(procs) as pool:
        rates = pool.map(_independent_worker, [(suite, task, size, steps)] * procs)
    return procs * min(rates)  # all steps done when the slowest process is


def bench_parallel(suite: str, task: str, size: int, steps: int) -> dict[str, float]:
    """1 env in this process vs 2 workers: TorchRL's ``ParallelEnv`` in its two waiting modes and
    :class:`~tclewm_rl.envs.YieldingParallelEnv`.

    ``use_buffers=True`` (TorchRL's default) exchanges data through shared memory and the parent
    *spin-polls* shared done flags while the workers step (``ParallelEnv._wait_for_workers``): the
    parent then occupies a core of its own. ``use_buffers=False`` sends the data through the pipes
    and the parent blocks on them (``multiprocessing.connection.wait``), leaving the cores to the
    workers, but pickles every observation. ``YieldingParallelEnv`` keeps the buffers and yields
    the CPU between polls.
    """
    create = functools.partial(make_env, suite, task, image_size=size)
    single = create()
    out = {"workers_1": bench_torchrl(single, steps)}
    single.close()
    variants = {
        "torchrl_default": (ParallelEnv, {}),
        "torchrl_use_buffers_false": (ParallelEnv, {"use_buffers": False}),
        "yielding": (YieldingParallelEnv, {}),
    }
    for name, (cls, kw) in variants.items():
        # spawn, not fork: this process already holds an EGL context, which forked workers cannot reuse
        penv = cls(2, create, mp_start_method="spawn", **kw)
        penv.set_seed(0)
        penv.rollout(5, break_when_any_done=False)
        t = time.perf_counter()
        penv.rollout(steps, break_when_any_done=False)
        out[f"workers_2_{name}"] = 2 * steps / (time.perf_counter() - t)
        penv.close()
    out["workers_1_fresh_process"] = bench_independent(suite, task, size, steps, 1)
    out["workers_2_independent_processes"] = bench_independent(suite, task, size, steps, 2)
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suite", default="spatial")
    parser.add_argument("--task", default="pick_block_between_bowl_and_plate")
    parser.add_argument("--steps", type=int, default=300, help="control steps per measurement")
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 128])
    parser.add_argument("--no-parallel", action="store_true", help="skip the ParallelEnv measurement")
    parser.add_argument(
        "--out", type=Path, default=Path("outputs/env_throughput"), help="writes DIR/env_throughput.json"
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    results = {
        "machine": f"{os.cpu_count()} CPUs; load average {os.getloadavg()[0]:.1f} at start",
        "sizes": {},
    }
    env = make_env(args.suite, args.task, image_size=64, cameras=())
    rate = bench_torchrl(env, args.steps)
    print(f"no rendering: torchrl {rate:.0f} steps/s")
    results["no_render_torchrl"] = rate
    for size in args.sizes:
        env = make_env(args.suite, args.task, image_size=size)
        tr = bench_torchrl(env, args.steps)
        bare = bench_bare(env, args.steps)
        env.close()
        results["sizes"][size] = {"torchrl": tr, "bare": bare, "ratio": tr / bare}
        print(
            f"{size:4d}px both cameras: torchrl {tr:7.1f} steps/s | bare mujoco {bare:7.1f} "
            f"| ratio {tr / bare:.2f}"
        )
    if not args.no_parallel:
        par = bench_parallel(args.suite, args.task, args.sizes[0], args.steps)
        one, fresh = par["workers_1"], par["workers_1_fresh_process"]
        results["parallel"] = par
        print(f"{args.sizes[0]}px, 1 env: {one:.1f} steps/s in this process, {fresh:.1f} in a fresh process")
        for name in ("torchrl_default", "torchrl_use_buffers_false", "yielding", "independent_processes"):
            two = par[f"workers_2_{name}"]
            results["parallel"][f"speedup_{name}"] = two / one
            results["parallel"][f"speedup_vs_fresh_{name}"] = two / fresh
            print(
                f"{args.sizes[0]}px, 2 workers {name:26s}: {two:6.1f} steps/s | speedup {two / one:.2f}x "
                f"(vs the fresh-process env: {two / fresh:.2f}x)"
            )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "env_throughput.json").write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
