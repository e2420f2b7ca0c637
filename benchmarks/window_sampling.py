"""Windowed sampling speed: windows/s and ms per batch of B = 128 (T = 4, k = 4).

    python benchmarks/window_sampling.py                      # synthetic dataset in a temp dir
    python benchmarks/window_sampling.py --dataset data/goal  # a collected dataset

Prints the WindowSampler (reads only the T kept frames' images) next to the plain
TensorDictReplayBuffer.sample() of the same SliceSampler windows (gathers all T*k rows, every key),
as a ratio. The world-model goal is sampling <= 10 % of one training step.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch
from tensordict import TensorDict

from tclewm_rl import keys as K
from tclewm_rl.data import DemoDataset, WindowConfig, WindowSampler


def synthetic_dataset(root: str, episodes: int, length: int, image_size: int) -> DemoDataset:
    ds = DemoDataset.create(f"{root}/bench", capacity=episodes * length, info={"suite": "synthetic"})
    for start in range(0, episodes, 20):
        batch = []
        for e in range(start, min(start + 20, episodes)):
            n = length
            last = torch.arange(n).eq(n - 1).unsqueeze(-1)
            pix = (
                (torch.arange(n * 3 * image_size * image_size) % 251)
                .to(torch.uint8)
                .view(n, 3, image_size, image_size)
            )
            batch.append(
                TensorDict(
                    {
                        K.PIXELS_AGENTVIEW: pix,
                        K.PIXELS_WRIST: pix.flip(-1),
                        K.ACTION: torch.randn(n, 7),
                        K.EE_POS: torch.randn(n, 3),
                        K.EE_QUAT: torch.randn(n, 4),
                        K.GRIPPER_QPOS: torch.randn(n, 2),
                        K.JOINT_POS: torch.randn(n, 7),
                        K.JOINT_VEL: torch.randn(n, 7),
                        K.TASK_ID: torch.full((n,), e % 10),
                        (K.NEXT, K.DONE): last,
                        (K.NEXT, K.SUCCESS): last,
                    },
                    [n],
                )
            )
        ds.append_episodes(batch)
    return ds


def timeit(fn, iters: int) -> float:
    fn()  # warm-up (page cache, lazy init)
    t0 = time.perf_counter()
    for _ in range(iters):
        fn()
    return (time.perf_counter() - t0) / iters


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--dataset", default=None, help="existing dataset (default: synthetic)")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--length", type=int, default=150)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--num-frames", type=int, default=4)
    parser.add_argument("--frame-skip", type=int, default=4)
    parser.add_argument("--iters", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    tmp = tempfile.TemporaryDirectory()
    ds = (
        DemoDataset.open(args.dataset)
        if args.dataset
        else synthetic_dataset(tmp.name, args.episodes, args.length, args.image_size)
    )
    B = args.batch_size
    cfg = WindowConfig(
        batch_size=B, num_frames=args.num_frames, frame_skip=args.frame_skip, split="all", seed=0
    )
    sampler = WindowSampler(ds, cfg)
    no_repl = WindowSampler(ds, WindowConfig(**{**cfg.__dict__, "replacement": False}))
    it = iter(no_repl)

    def next_no_repl():
        nonlocal it
        try:
            next(it)
        except StopIteration:
            it = iter(no_repl)

    t_with = timeit(sampler.sample, args.iters)
    t_without = timeit(next_no_repl, args.iters)
    t_full = timeit(lambda: sampler.replay_buffer.sample(), args.iters)
    print(
        f"dataset: {ds.num_episodes} episodes, {ds.num_frames} frames, {sampler.num_windows} windows, "
        f"images {ds.schema[next(iter(k for k in ds.schema if k.startswith('pixels')))]['shape']}, "
        f"threads={args.threads}"
    )
    print(f"B={B} T={cfg.num_frames} k={cfg.frame_skip}")
    for name, t in (
        ("WindowSampler, with replacement", t_with),
        ("WindowSampler, without replacement", t_without),
        ("rb.sample() of the whole slices", t_full),
    ):
        print(f"  {name + ':':37s} {t * 1e3:7.2f} ms/batch  {B / t:9.0f} windows/s")
    print(f"  ratio (rb.sample / WindowSampler):  {t_full / t_with:.2f}x")


if __name__ == "__main__":
    main()
