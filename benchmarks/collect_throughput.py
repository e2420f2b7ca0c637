"""Demonstration collection throughput: collectors against the bare env, 1 vs 2 workers.

    python benchmarks/collect_throughput.py --suite goal --episodes 4 --repeats 3

Measured in one run, in interleaved chunks of ``--episodes`` expert episodes (median over
``--repeats``; interleaving spreads the load of a shared machine evenly over the contenders):
  env-only             a plain loop env.step(expert(td)) rendering both cameras: the work a
                       collector wraps (the suite benchmark's loop);
  Collector            TorchRL's Collector running the same expert in this process; its frames/s
                       ratio to env-only (goal >= 0.8: collectors add little);
  MultiSyncCollector   2 env worker processes; episodes/s ratio to the 1-worker Collector.
Then the whole pipeline, collect_demonstrations (collector + success filter + memmap writes +
manifest commits), with 1 and 2 workers, start-up included.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

import argparse  # noqa: E402
import functools  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402


def env_episodes(suite, task, image_size, seed):
    """Endless (frames, 1) per finished expert episode of a plain env loop."""
    from tclewm_rl import keys as K
    from tclewm_rl.envs import make_env, make_expert

    env = make_env(suite, task, image_size=image_size, seed=seed)
    expert = make_expert(env, seed=seed)
    td, frames = env.reset(), 0
    while True:
        td = env.step(expert(td))
        frames += 1
        if bool(td[K.NEXT, K.DONE]):
            yield frames, 1
            td, frames = env.reset(), 0
        else:
            td = td[K.NEXT].clone()


def collector_episodes(suite, task, image_size, seed, frames_per_batch, workers):
    """Endless (frames, episodes) per batch of a Collector (1 worker) or MultiSyncCollector."""
    from tclewm_rl.collectors.demos import make_collector, make_expert_env, make_expert_policy, split_rollout

    env_fns = [
        functools.partial(make_expert_env, suite, task, image_size, seed + w, {}) for w in range(workers)
    ]
    policy = [functools.partial(make_expert_policy, suite, task, seed + w, {}) for w in range(workers)]
    backend = "direct" if workers == 1 else "process"
    collector = make_collector(
        env_fns, policy, backend=backend, frames_per_batch=frames_per_batch, trajs_per_batch=workers
    )
    try:
        for batch in collector:
            yield batch.numel(), len(split_rollout(batch))
    finally:
        collector.shutdown()


def chunk(source, episodes):
    """Time ``episodes`` episodes from a source: (frames/s, episodes/s)."""
    t0, frames, eps = time.perf_counter(), 0, 0
    while eps < episodes:
        f, e = next(source)
        frames, eps = frames + f, eps + e
    dt = time.perf_counter() - t0
    return frames / dt, eps / dt


def pipeline(suite, task, image_size, demos, workers, root, seed):
    from tclewm_rl.collectors import CollectConfig, collect_demonstrations

    t0 = time.perf_counter()
    ds = collect_demonstrations(
        CollectConfig(
            suite=suite,
            tasks=[task],
            out=f"{root}/w{workers}",
            demos_per_task=demos,
            workers=workers,
            image_size=image_size,
            seed=seed,
            overwrite=True,
            progress=False,
        )  # fmt: skip
    )
    dt = time.perf_counter() - t0
    return ds.num_episodes / dt, ds.num_frames / dt, dt, ds.manifest["collection"]["expert_success_rate"]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--suite", default="goal")
    parser.add_argument("--task", default=None, help="default: the suite's first task")
    parser.add_argument("--episodes", type=int, default=4, help="episodes per timed chunk")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved chunks per contender")
    parser.add_argument("--pipeline-demos", type=int, default=8, help="demos for the whole-pipeline runs")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--frames-per-batch", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    import torch

    from tclewm_rl.envs import list_tasks

    torch.set_num_threads(1)
    task = args.task or list_tasks(args.suite)[0]
    print(
        f"suite={args.suite} task={task} image_size={args.image_size} chunk={args.episodes} episodes "
        f"x {args.repeats} repeats, cpus={os.cpu_count()} (shared machine: contention included)"
    )
    sources = {
        "env-only loop": env_episodes(args.suite, task, args.image_size, args.seed),
        "Collector (1 worker)": collector_episodes(
            args.suite, task, args.image_size, args.seed, args.frames_per_batch, 1
        ),
        "MultiSyncCollector (2 workers)": collector_episodes(
            args.suite, task, args.image_size, args.seed, args.frames_per_batch, 2
        ),
    }
    for source in sources.values():  # warm-up: construction, worker start, renderer start
        chunk(source, 1)
    runs = {name: [] for name in sources}
    for _ in range(args.repeats):
        for name, source in sources.items():
            runs[name].append(chunk(source, args.episodes))
    med = {
        name: (statistics.median(r[0] for r in rs), statistics.median(r[1] for r in rs))
        for name, rs in runs.items()
    }
    for name, (fps, eps) in med.items():
        print(f"  {name:32s} {fps:8.1f} frames/s  {eps:6.3f} episodes/s")
    env_fps = med["env-only loop"][0]
    (c1_fps, c1_eps), (_, c2_eps) = med["Collector (1 worker)"], med["MultiSyncCollector (2 workers)"]
    print(f"Collector / env-only frames/s: {c1_fps / env_fps:.2f} (goal >= 0.8)")
    print(f"2 workers / 1 worker episodes/s: {c2_eps / c1_eps:.2f}")
    for source in sources.values():
        source.close()
    with tempfile.TemporaryDirectory() as root:
        res = {
            w: pipeline(args.suite, task, args.image_size, args.pipeline_demos, w, root, args.seed)
            for w in (1, 2)
        }
    for w, (dps, fps, dt, sr) in res.items():
        print(
            f"collect_demonstrations, {w} worker(s): {dps:6.3f} demos/s  {fps:7.1f} frames/s  "
            f"({args.pipeline_demos} demos in {dt:.1f}s incl. start-up, expert success {sr:.2f})"
        )
    print(f"2 workers / 1 worker demos/s (whole pipeline incl. start-up): {res[2][0] / res[1][0]:.2f}")


if __name__ == "__main__":
    main()
