"""Environment throughput: TorchRL env vs a bare MuJoCo loop, and ParallelEnv scaling.

For each image size, both cameras rendered every step:

* ``torchrl``: ``env.rollout(N)`` with random actions through :class:`tclewm_rl.envs.TableTopEnv`;
* ``bare``: the same compiled model and render settings driven directly (10 ``mj_step`` per control
  step with the same inner-loop servo, both cameras through one ``mujoco.Renderer``) — the cost floor;
* ``ratio`` = torchrl / bare (goal >= 0.8).

Every figure is measured ``--repeats`` times in interleaved rounds and each ratio is formed within a
round, so the slow drift of a shared VM's speed cancels out of it; the median and range are printed.

Then ``ParallelEnv`` with 2 workers vs 1 env (goal >= 1.6x), with TorchRL's default shared-memory
buffers (the parent spin-waits on the workers: it needs a core of its own) and with
``use_buffers=False`` (the parent blocks on the pipes), and with our ``YieldingParallelEnv``.

    python benchmarks/env_throughput.py --steps 300 --out outputs/bench
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import os
import statistics
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from torchrl.envs import ParallelEnv  # noqa: E402

from tclewm_rl.envs import YieldingParallelEnv, make_env  # noqa: E402
from tclewm_rl.envs.scene import CONTROL_SUBSTEPS  # noqa: E402

log = logging.getLogger("env_throughput")


def bench_torchrl(env, steps: int) -> float:
    """Env steps/s of ``env.rollout(steps)`` with random actions (a batched env counts each of its
    sub-envs' steps)."""
    env.set_seed(0)
    env.rollout(5, break_when_any_done=False)  # warm-up (renderer creation)
    t = time.perf_counter()
    env.rollout(steps, break_when_any_done=False)
    return env.batch_size.numel() * steps / (time.perf_counter() - t)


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


_POOL_ENV = None


def _pool_init(suite: str, task: str, size: int) -> None:
    global _POOL_ENV
    torch.set_num_threads(1)
    _POOL_ENV = make_env(suite, task, image_size=size)


def _pool_measure(steps: int) -> float:
    return bench_torchrl(_POOL_ENV, steps)


class Independent:
    """``procs`` independent env processes (no lock-step parent), built once and measured on demand.

    With 2 processes, the ceiling for 2 workers; with 1, a 1-env baseline in a fresh process (the
    benchmark's own process has built several envs and renderers by then)."""

    def __init__(self, suite: str, task: str, size: int, procs: int):
        import multiprocessing as mp

        self.procs = procs
        self.pool = mp.get_context("spawn").Pool(procs, initializer=_pool_init, initargs=(suite, task, size))

    def measure(self, steps: int) -> float:
        rates = self.pool.map(_pool_measure, [steps] * self.procs, chunksize=1)
        return self.procs * min(rates)  # all steps done when the slowest process is

    def close(self) -> None:
        self.pool.close()
        self.pool.join()


PARALLEL_VARIANTS = {
    # name: (class, workers, kwargs)
    "workers_1_yielding": (YieldingParallelEnv, 1, {}),
    "workers_2_torchrl_default": (ParallelEnv, 2, {}),
    "workers_2_torchrl_use_buffers_false": (ParallelEnv, 2, {"use_buffers": False}),
    "workers_2_yielding": (YieldingParallelEnv, 2, {}),
}


def bench_parallel(suite: str, task: str, size: int, steps: int, repeats: int) -> dict:
    """1 env in this process vs 2 workers, ``repeats`` interleaved rounds (every variant once per
    round; ratios are formed within a round, so the VM's slow drift cancels out of them).

    2 workers run as TorchRL's ``ParallelEnv`` in its two waiting modes, as
    :class:`~tclewm_rl.envs.YieldingParallelEnv`, and as two independent processes (the ceiling).
    ``use_buffers=True`` (TorchRL's default) exchanges data through shared memory and the parent
    *spin-polls* shared done flags while the workers step (``ParallelEnv._wait_for_workers``): the
    parent then occupies a core of its own. ``use_buffers=False`` sends the data through the pipes
    and the parent blocks on them (``multiprocessing.connection.wait``), leaving the cores to the
    workers, but pickles every observation. ``YieldingParallelEnv`` keeps the buffers and yields
    the CPU between polls; with 1 worker it gives the scaling of the batched env itself (2 vs 1
    worker, the parent's per-step work in both).
    """
    create = functools.partial(make_env, suite, task, image_size=size)
    single = create()
    # spawn, not fork: this process already holds an EGL context, which forked workers cannot reuse
    envs = {
        name: cls(n, create, mp_start_method="spawn", **kw)
        for name, (cls, n, kw) in PARALLEL_VARIANTS.items()
    }
    indep = {"workers_1_fresh_process": Independent(suite, task, size, 1),
             "workers_2_independent_processes": Independent(suite, task, size, 2)}  # fmt: skip
    rounds = []
    try:
        # start every worker and renderer before the first round (TorchRL starts the workers lazily
        # and the pools build their envs in the background, which would slow the first round)
        for penv in envs.values():
            penv.rollout(5, break_when_any_done=False)
        for ind in indep.values():
            ind.measure(5)
        for r in range(repeats):
            row = {"workers_1": bench_torchrl(single, steps)}
            for name, penv in envs.items():
                row[name] = bench_torchrl(penv, steps)
            for name, ind in indep.items():
                row[name] = ind.measure(steps)
            rounds.append(row)
            log.info("round %d/%d: %s", r + 1, repeats, {k: round(v, 1) for k, v in row.items()})
    finally:
        single.close()
        for penv in envs.values():
            penv.close()
        for ind in indep.values():
            ind.close()
    return {"rounds": rounds}


def _stats(xs: list[float]) -> dict[str, float]:
    return {"median": statistics.median(xs), "min": min(xs), "max": max(xs)}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suite", default="spatial")
    parser.add_argument("--task", default="pick_block_between_bowl_and_plate")
    parser.add_argument("--steps", type=int, default=300, help="control steps per measurement")
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 128])
    parser.add_argument("--repeats", type=int, default=3, help="interleaved rounds of every measurement")
    parser.add_argument("--no-parallel", action="store_true", help="skip the ParallelEnv measurement")
    parser.add_argument(
        "--out", type=Path, default=Path("outputs/env_throughput"), help="writes DIR/env_throughput.json"
    )
    args = parser.parse_args(argv)
    if args.steps < 1 or args.repeats < 1:
        parser.error(f"--steps {args.steps} and --repeats {args.repeats} must both be >= 1")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    torch.set_num_threads(1)
    results = {
        "machine": f"{os.cpu_count()} CPUs; load average {os.getloadavg()[0]:.1f} at start",
        "steps": args.steps,
        "repeats": args.repeats,
        "sizes": {},
    }
    env = make_env(args.suite, args.task, image_size=64, cameras=())
    rate = bench_torchrl(env, args.steps)
    print(f"no rendering: torchrl {rate:.0f} steps/s")
    results["no_render_torchrl"] = rate
    envs = {size: make_env(args.suite, args.task, image_size=size) for size in args.sizes}
    rounds = {size: [] for size in args.sizes}
    for _ in range(args.repeats):  # interleaved: every size and path once per round
        for size, env in envs.items():
            tr, bare = bench_torchrl(env, args.steps), bench_bare(env, args.steps)
            rounds[size].append({"torchrl": tr, "bare": bare, "ratio": tr / bare})
    for size, env in envs.items():
        env.close()
        rs = rounds[size]
        summary = {k: statistics.median(r[k] for r in rs) for k in ("torchrl", "bare")}
        summary["ratio"] = _stats([r["ratio"] for r in rs])
        results["sizes"][size] = {**summary, "rounds": rs}
        ratio = summary["ratio"]
        print(
            f"{size:4d}px both cameras: torchrl {summary['torchrl']:7.1f} steps/s | bare mujoco "
            f"{summary['bare']:7.1f} | ratio median {ratio['median']:.2f} (range {ratio['min']:.2f}-"
            f"{ratio['max']:.2f} over {args.repeats} rounds)"
        )
    if not args.no_parallel:
        size = args.sizes[0]
        par = bench_parallel(args.suite, args.task, size, args.steps, args.repeats)
        rs = par["rounds"]
        one = statistics.median(r["workers_1"] for r in rs)
        fresh = statistics.median(r["workers_1_fresh_process"] for r in rs)
        print(f"{size}px, 1 env: {one:.1f} steps/s in this process, {fresh:.1f} in a fresh process (medians)")
        for name in (*PARALLEL_VARIANTS, "workers_2_independent_processes"):
            sp = _stats([r[name] / r["workers_1"] for r in rs])
            sp_fresh = _stats([r[name] / r["workers_1_fresh_process"] for r in rs])
            par[f"speedup_{name}"], par[f"speedup_vs_fresh_{name}"] = sp, sp_fresh
            print(
                f"{size}px, {name:36s}: {statistics.median(r[name] for r in rs):6.1f} steps/s | vs 1 env "
                f"{sp['median']:.2f}x ({sp['min']:.2f}-{sp['max']:.2f}) | vs the fresh-process env "
                f"{sp_fresh['median']:.2f}x"
            )
        y1 = _stats([r["workers_2_yielding"] / r["workers_1_yielding"] for r in rs])
        par["scaling_yielding_2_vs_1_worker"] = y1
        print(
            f"{size}px, YieldingParallelEnv 2 workers vs 1 worker: {y1['median']:.2f}x "
            f"({y1['min']:.2f}-{y1['max']:.2f})"
        )
        results["parallel"] = par
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "env_throughput.json").write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
