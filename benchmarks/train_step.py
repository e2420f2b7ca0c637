"""World-model training step: pipeline overhead, sampling share, bf16 vs fp32, achieved FLOP/s.

Prints, all measured in this run on this machine:

1. steps/s of the full pipeline (replay-buffer window sampling -> LeWMLoss -> AdamW step) against
   the same model driven in a bare loop over preloaded tensors (plain nn.Modules, no
   TensorDict, no sampling), as a ratio (goal >= 0.9);
2. the share of a step spent sampling windows (goal <= 10 %);
3. bf16-autocast vs fp32 steps/s, and the loss both reach after the same short run from the same
   initial weights and batches, next to the fp32 seed-to-seed spread (the noise to compare with);
4. achieved FLOP/s of a training step as a fraction of a large matmul's FLOP/s;
5. the fast training step (``fast=True``, the default) against the plain eager one
   (``--no-fast``) for the world model (cpu preset, B = 32, bf16 in both) and BC (cpu head,
   B = 256; eager fp32, fast bf16 on AMX CPUs): steps/s of each in interleaved steps and their
   ratio, achieved FLOP/s as a fraction of a 2048^2 matmul of each path's dtype measured in this
   run, the first-step (warm-up / compile) time, and the loss after N steps of each path from the
   same weights and batches next to the eager path's seed-to-seed spread.

    python benchmarks/train_step.py                # default cpu preset, synthetic dataset
    python benchmarks/train_step.py --only-fast    # only section 5 (~2 min on an idle 2-core CPU)
    python benchmarks/train_step.py --data data/spatial-wm --steps 40
    python benchmarks/train_step.py --quick        # a smoke run (used by the tests)
"""

from __future__ import annotations

# isort: off
import tclewm_rl  # noqa: F401  # first: the thread policy must be in place before torch loads

# isort: on
import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torch.utils.flop_counter import FlopCounterMode

from tclewm_rl import keys
from tclewm_rl.data import DemoDataset
from tclewm_rl.losses import PredictionLoss, SIGRegLoss
from tclewm_rl.threads import configure_threads
from tclewm_rl.trainers.common import autocast, cpu_supports_bf16
from tclewm_rl.trainers.world_model import TrainWMConfig, WorldModelTrainer


def synthetic_dataset(path: Path, size: int = 64, episodes: int = 12, length: int = 60) -> DemoDataset:
    """A small dataset in the real on-disk format: a square moving with the actions."""
    gen = torch.Generator().manual_seed(0)
    ds = DemoDataset.create(path, capacity=episodes * length, info={"suite": "synthetic"})
    eps = []
    for i in range(episodes):
        act = torch.rand(length, 7, generator=gen) * 2 - 1
        pos = torch.cumsum(act[:, :2] * 2, 0).round().long().clamp(0, size - 8) + 0
        px = torch.zeros(length, 3, size, size, dtype=torch.uint8)
        for t in range(length):
            px[t, :, pos[t, 0] : pos[t, 0] + 8, pos[t, 1] : pos[t, 1] + 8] = 255
        eps.append(
            TensorDict(
                {
                    keys.ACTION: act,
                    keys.TASK_ID: torch.full((length,), i % 3),
                    keys.PIXELS_AGENTVIEW: px,
                    keys.PIXELS_WRIST: px.flip(-1),
                    keys.EE_POS: torch.rand(length, 3, generator=gen),
                    (keys.NEXT, keys.DONE): torch.arange(length).eq(length - 1).unsqueeze(-1),
                },
                [length],
            )
        )
    ds.append_episodes(eps)
    return DemoDataset.open(path)


def make_trainer(ds, args, precision: str, seed: int = 0, fast: bool = True, steps: int = 10_000):
    cfg = TrainWMConfig.from_preset(
        args.preset, data=str(ds.path), batch_size=args.batch_size, steps=steps, precision=precision,
        seed=seed, progress=False, collect_if_missing=False, method=args.method, fast=fast,
        compile=args.compile,
    )  # fmt: skip
    return WorldModelTrainer(cfg, ds)


def make_bc_trainer(
    ds, wm_ckpt: Path, cache: Path, args, seed: int = 0, fast: bool = True, steps: int = 10_000
):
    from tclewm_rl.trainers.bc import BCTrainer, TrainBCConfig

    cfg = TrainBCConfig.from_preset(
        "cpu", wm_checkpoint=str(wm_ckpt), encoder="random", data=str(ds.path), batch_size=args.bc_batch_size,
        steps=steps, seed=seed, progress=False, cache_dir=str(cache), fast=fast, compile=args.compile,
        eval_rollouts=0,
    )  # fmt: skip
    return BCTrainer(cfg, ds)


def fast_vs_eager(name: str, make, sample, args, log_every: int) -> dict:
    """Section 5 for one trainer kind: ``make(seed, fast, steps)`` builds a trainer, ``sample(tr)`` a batch.

    The timed trainers have a 10k-step schedule; the loss runs one of ``--train-steps`` steps (so
    they leave the warm-up and train at the full learning rate)."""
    import inspect

    eager, fast = make(0, False, 10_000), make(0, True, 10_000)
    takes_diag = "diagnostics" in inspect.signature(fast.update).parameters
    batches = [sample(eager) for _ in range(4)]
    eager.update(batches[0])
    fast.update(batches[0])  # first steps: warm-up (and compilation with --compile)
    te, tf = [], []
    for i in range(args.steps):  # interleaved, so load drift hits both paths alike
        b = batches[i % len(batches)]
        t0 = time.perf_counter()
        eager.update(b)
        t1 = time.perf_counter()
        if takes_diag:
            fast.update(b, diagnostics=(i + 1) % log_every == 0)
        else:
            fast.update(b)
        tf.append(time.perf_counter() - t1)
        te.append(t1 - t0)
    me, mf = statistics.median(te), statistics.median(tf)
    fc = FlopCounterMode(display=False)
    with fc:
        fast.update(batches[1], **({"diagnostics": False} if takes_diag else {}))
    flops = fc.get_total_flops()
    dtypes = {
        tr.precision: torch.bfloat16 if tr.precision == "bf16" else torch.float32 for tr in (eager, fast)
    }
    peaks = {k: matmul_flops(v) for k, v in dtypes.items()}  # a 2048^2 matmul of each path's dtype

    def final_loss(seed: int, use_fast: bool) -> float:
        tr = make(seed, use_fast, args.train_steps)
        torch.manual_seed(123)  # the same batch stream for every run
        losses = []
        for _ in range(args.train_steps):
            kw = {"diagnostics": False} if takes_diag and use_fast else {}
            out = tr.update(sample(tr), **kw)
            losses.append(float(out["loss"] if "loss" in out.keys() else out["loss_bc"]))
        tail = losses[-max(1, len(losses) // 5) :]
        return sum(tail) / len(tail)

    le, lf, le1 = final_loss(0, False), final_loss(0, True), final_loss(1, False)
    row = {
        "eager_steps_per_s": 1 / me, "fast_steps_per_s": 1 / mf, "fast_vs_eager": me / mf,
        "precision": {"eager": eager.precision, "fast": fast.precision},
        "step_gflop": flops / 1e9, "fast_gflops": flops / mf / 1e9,
        "matmul_gflops": {k: v / 1e9 for k, v in peaks.items()},
        "fast_fraction_of_matmul": flops / mf / peaks[fast.precision],
        "eager_fraction_of_matmul": flops / me / peaks[eager.precision],
        "warmup_s": {"eager": eager.warmup_s, "fast": fast.warmup_s},
        "loss": {"eager_seed0": le, "fast_seed0": lf, "eager_seed1": le1},
    }  # fmt: skip
    r = row
    mm = ", ".join(f"{k} {v:.0f}" for k, v in r["matmul_gflops"].items())
    print(
        f"{name}: eager ({eager.precision}) {r['eager_steps_per_s']:.2f} steps/s, fast ({fast.precision}) "
        f"{r['fast_steps_per_s']:.2f} steps/s -> fast/eager {r['fast_vs_eager']:.2f}x (goal >= 2x); "
        f"{r['step_gflop']:.2f} GFLOP/step -> fast {100 * r['fast_fraction_of_matmul']:.1f}% (eager "
        f"{100 * r['eager_fraction_of_matmul']:.1f}%) of a 2048^2 matmul of its dtype ({mm} GFLOP/s); "
        f"first step (warm-up/compile) eager {eager.warmup_s:.2f} s, fast {fast.warmup_s:.2f} s"
    )
    print(
        f"{name}: loss after {args.train_steps} steps (mean of the last 20%), same start and batches: "
        f"eager {le:.4f}, fast {lf:.4f} (|diff| {abs(lf - le):.4f}); eager with another init seed {le1:.4f} "
        f"(seed-to-seed |diff| {abs(le1 - le):.4f})"
    )
    return row


def section_fast(ds, root: Path, args) -> dict:
    from tclewm_rl.trainers.world_model import train_world_model

    prec = "bf16" if cpu_supports_bf16() else "fp32"
    print(f"# fast vs eager step (threads={torch.get_num_threads()}, compile={args.compile})")
    res = {}
    res["wm"] = fast_vs_eager(
        f"WM {args.preset} B={args.batch_size}",
        lambda seed, fast, steps: make_trainer(ds, args, prec, seed=seed, fast=fast, steps=steps),
        lambda tr: tr.train_sampler.sample(),
        args, log_every=10,
    )  # fmt: skip
    # BC reads the tokens of a (here: randomly initialised) cpu-preset encoder, as --encoder random does.
    wm_cfg = TrainWMConfig.from_preset(
        args.preset, data=str(ds.path), out=str(root / "wm0"), steps=1, batch_size=4, progress=False,
        collect_if_missing=False, logger="none", val_every=0,
    )  # fmt: skip
    train_world_model(wm_cfg)
    res["bc"] = fast_vs_eager(
        f"BC cpu B={args.bc_batch_size}",
        lambda seed, fast, steps: make_bc_trainer(
            ds, root / "wm0", root / "cache", args, seed=seed, fast=fast, steps=steps
        ),
        lambda tr: tr.data.sample(args.bc_batch_size),
        args, log_every=25,
    )  # fmt: skip
    return res


def time_steps(fn, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def bare_step_fn(trainer: WorldModelTrainer, batches: list[TensorDict], precision: str):
    """The same model and maths on preloaded plain tensors: no TensorDict, no sampler."""
    wm = trainer.world_model
    norm, enc, pred = wm["action_norm"].module, wm["encoder"].module, wm["predictor"].module
    views = trainer.model_cfg.encoder.views
    tensors = [([b[keys.PIXELS, v] for v in views], b[keys.ACTION]) for b in batches]
    pred_loss = PredictionLoss()
    sig = SIGRegLoss(
        "residual" if trainer.cfg.method == "tc" else "latent",
        window=trainer.cfg.window,
        num_directions=trainer.cfg.num_directions,
        seed=0,
        weight=trainer.cfg.sigreg_weight,
    )
    opt = trainer.optimizer
    i = [0]

    def step():
        px, act = tensors[i[0] % len(tensors)]
        i[0] += 1
        with autocast(trainer.device, precision):
            z = enc(*px, return_tokens=False)
            z = z[0] if isinstance(z, tuple) else z
            z_hat = pred(z, norm(act), targets_only=True)
        loss = _first(pred_loss(latent=z, pred_latent=z_hat)) + _first(sig(latent=z))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(wm.parameters(), 1.0)
        opt.step()

    return step


def _first(out):
    return out[0] if isinstance(out, tuple) else out


def matmul_flops(dtype: torch.dtype, n: int = 2048, reps: int = 5) -> float:
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    t0 = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - t0)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", help="dataset directory (default: a synthetic one in the real format)")
    p.add_argument("--preset", default="cpu", choices=["cpu", "paper"])
    p.add_argument("--method", default="tc", choices=["raw", "tc"])
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--steps", type=int, default=20, help="timed steps per measurement")
    p.add_argument("--train-steps", type=int, default=60, help="steps of the bf16-vs-fp32 loss comparison")
    p.add_argument("--bc-batch-size", type=int, default=256, help="BC batch of section 5")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: the library's thread policy)")
    p.add_argument("--compile", action="store_true", help="section 5's fast path also uses torch.compile")
    p.add_argument("--only-fast", action="store_true", help="run only section 5 (fast vs eager)")
    p.add_argument("--quick", action="store_true", help="tiny run for smoke tests")
    args = p.parse_args(argv)
    if args.quick:
        args.steps, args.train_steps, args.batch_size, args.bc_batch_size = 2, 3, 4, 8
    configure_threads(args.threads)
    tmp = tempfile.TemporaryDirectory()
    ds = DemoDataset.open(args.data) if args.data else synthetic_dataset(Path(tmp.name) / "ds")
    if args.only_fast:
        res = {"fast": section_fast(ds, Path(tmp.name), args)}
        tmp.cleanup()
        return res
    precisions = ["fp32"] + (["bf16"] if cpu_supports_bf16() or args.quick else [])
    res: dict = {"threads": torch.get_num_threads(), "batch_size": args.batch_size, "preset": args.preset}

    print(f"# train step, preset={args.preset}, B={args.batch_size}, T=4, threads={torch.get_num_threads()}")
    step_s = {}
    for prec in precisions:
        tr = make_trainer(ds, args, prec)
        batches = [tr.train_sampler.sample() for _ in range(4)]
        # warm-up, then interleave pipeline and bare steps so drift hits both alike
        tr.update(batches[0])
        bare = bare_step_fn(tr, batches, prec)
        bare()
        pipe, bare_t, samp = [], [], []
        for _ in range(args.steps):
            t0 = time.perf_counter()
            b = tr.train_sampler.sample()
            t1 = time.perf_counter()
            tr.update(b)
            t2 = time.perf_counter()
            bare()
            t3 = time.perf_counter()
            pipe.append(t2 - t0)
            samp.append(t1 - t0)
            bare_t.append(t3 - t2)
        mp, mb, ms = statistics.median(pipe), statistics.median(bare_t), statistics.median(samp)
        step_s[prec] = mp
        # FLOPs of one step (forward + backward), counted by torch's FLOP counter
        fc = FlopCounterMode(display=False)
        with fc:
            tr.update(batches[1])
        flops = fc.get_total_flops()
        peak = matmul_flops(torch.bfloat16 if prec == "bf16" else torch.float32)
        row = {
            "pipeline_step_ms": mp * 1e3,
            "bare_step_ms": mb * 1e3,
            "pipeline_vs_bare_steps_per_s": mb / mp,
            "sample_ms": ms * 1e3,
            "sample_share_of_step": ms / mp,
            "step_gflop": flops / 1e9,
            "achieved_gflops": flops / mp / 1e9,
            "matmul_gflops": peak / 1e9,
            "fraction_of_matmul": flops / mp / peak,
        }
        res[prec] = row
        print(
            f"{prec}: pipeline {row['pipeline_step_ms']:.1f} ms/step, bare {row['bare_step_ms']:.1f} ms/step "
            f"-> pipeline/bare steps/s ratio {row['pipeline_vs_bare_steps_per_s']:.3f} (goal >= 0.9); "
            f"sampling {row['sample_ms']:.2f} ms = {100 * row['sample_share_of_step']:.1f}% of a step "
            f"(goal <= 10%); {row['step_gflop']:.1f} GFLOP/step -> {row['achieved_gflops']:.0f} GFLOP/s = "
            f"{100 * row['fraction_of_matmul']:.1f}% of a 2048^2 {prec} matmul "
            f"({row['matmul_gflops']:.0f} GFLOP/s)"
        )
    if "bf16" in step_s:
        res["bf16_vs_fp32_steps_per_s"] = step_s["fp32"] / step_s["bf16"]
        print(f"bf16 autocast vs fp32: {res['bf16_vs_fp32_steps_per_s']:.2f}x steps/s")

        # Same init, same batches: fp32 seed 0, bf16 seed 0, and fp32 seed 1 for the noise level.
        def final_loss(prec: str, seed: int) -> float:
            tr = make_trainer(ds, args, prec, seed=seed)
            torch.manual_seed(123)  # same window stream for every run
            losses = []
            for _ in range(args.train_steps):
                out = tr.update(tr.train_sampler.sample())
                losses.append(float(out["loss"]))
            tail = losses[-max(1, len(losses) // 5) :]
            return sum(tail) / len(tail)

        l32, l16, l32b = final_loss("fp32", 0), final_loss("bf16", 0), final_loss("fp32", 1)
        res["loss_after_short_run"] = {"fp32_seed0": l32, "bf16_seed0": l16, "fp32_seed1": l32b}
        print(
            f"loss after {args.train_steps} steps (mean of the last 20%): fp32 {l32:.4f}, bf16 {l16:.4f} "
            f"(|diff| {abs(l16 - l32):.4f}); fp32 with another init seed {l32b:.4f} "
            f"(seed-to-seed |diff| {abs(l32b - l32):.4f})"
        )
    res["fast"] = section_fast(ds, Path(tmp.name), args)
    tmp.cleanup()
    return res


if __name__ == "__main__":
    main()
