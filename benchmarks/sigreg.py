"""Forward+backward time and peak memory of SIGRegLoss against the direct formula.

The reference is the straightforward LeWM-style code path of the same formula, in torch ops:
``proj = z.transpose(0, 1) @ A``; ``x_t = proj.unsqueeze(-1) * t``; ``err = (cos(x_t).mean - phi)^2 +
sin(x_t).mean^2``; ``(err @ w * N).mean()``, which materialises [T, N, J, K] tensors. Each
implementation draws its own J directions per call (as in training). Repeats are interleaved
(every repeat runs each implementation once, in a fresh random order) so that load changes hit
all alike; the medians, their ratios and the medians of the per-repeat ratios are printed.
Peak memory is the extra memory one forward+backward needs on top of its inputs: CUDA's
allocator peak on GPU; on CPU the peak RSS (VmHWM, reset through /proc/self/clear_refs) of a fresh
subprocess whose glibc mmap threshold is pinned, so that freed buffers go back to the OS.

    python benchmarks/sigreg.py                  # B=128, T=4, D=192, J=1024, 1 thread
    python benchmarks/sigreg.py --threads 2 --repeats 30
    python benchmarks/sigreg.py --quick          # tiny sizes, a few repeats (smoke test)

Goals (issue #4): SIGRegLoss <= 1.0x the reference's time; TC (residual) <= 1.05x Raw (latent).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import random
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

import torch

from tclewm_rl.losses import LeWMLoss, SIGRegLoss, ep_knots_and_weights, sample_directions, sigreg_statistic


# -- the reference: the direct formula --------------------------------------------------------
class ReferenceSIGReg:
    """LeWM-style SIGReg: fresh torch.randn directions per call, the [T, N, J, K] path."""

    def __init__(self, num_directions: int, residual: bool, window: int = 4, knots: int = 17):
        self.j, self.residual, self.window = num_directions, residual, window
        t, w = ep_knots_and_weights(knots, 3.0)
        self.t, self.w, self.phi = t, w, torch.exp(-0.5 * t**2)

    def __call__(self, z: torch.Tensor, a: torch.Tensor | None = None) -> torch.Tensor:
        b, t, d = z.shape
        if self.residual:
            zw = z.reshape(b, t // self.window, self.window, d)
            z = (zw - zw.mean(2, keepdim=True)).reshape(b, t, d)
        if a is None:
            a = torch.randn(d, self.j, device=z.device)
            a = a / a.norm(p=2, dim=0)
        tk, w, phi = (x.to(z.device) for x in (self.t, self.w, self.phi))
        x_t = (z.transpose(0, 1).float() @ a).unsqueeze(-1) * tk  # [T, N, J, K]
        err = (x_t.cos().mean(-3) - phi).square() + x_t.sin().mean(-3).square()
        return ((err @ w) * b).mean()


# -- measurement helpers ----------------------------------------------------------------------
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _step(fn: Callable[[torch.Tensor], torch.Tensor], z: torch.Tensor) -> None:
    z.grad = None
    fn(z).backward()


def _time_once(fn, z, device) -> float:
    _sync(device)
    t0 = time.perf_counter()
    _step(fn, z)
    _sync(device)
    return time.perf_counter() - t0


def _cpu_peak_bytes(fn, z) -> float | None:
    """Peak extra RSS of one call: VmHWM after (reset through clear_refs) minus VmRSS before."""
    if not os.path.exists("/proc/self/clear_refs"):
        return None
    gc.collect()
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # resets the peak RSS (VmHWM) to the current RSS
    except OSError:
        return None

    def status(key: str) -> int:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) * 1024 for line in f if line.startswith(key))

    base = status("VmRSS")
    _step(fn, z)
    return float(status("VmHWM") - base)


def _peak_bytes(fn, z, device) -> float | None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        gc.collect()
        torch.cuda.empty_cache()
        base = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        _step(fn, z)
        torch.cuda.synchronize(device)
        return float(torch.cuda.max_memory_allocated(device) - base)
    return _cpu_peak_bytes(fn, z)


def _build(B: int, T: int, D: int, J: int, device: torch.device):
    """The latent batch and the implementations, each ``fn(z) -> scalar loss``."""
    torch.manual_seed(0)
    z = torch.randn(B, T, D, device=device).requires_grad_()
    pred = torch.randn(B, T, D, device=device)

    def sig(loss):
        return lambda x: loss(latent=x)[0]

    def lewm(loss):
        keys_ = loss.out_keys
        return lambda x: sum(
            v for k, v in zip(keys_, loss(latent=x, pred_latent=pred)) if k.startswith("loss_")
        )

    impls: dict[str, Callable] = {
        "ref_raw": ReferenceSIGReg(J, residual=False),
        "ours_raw": sig(SIGRegLoss("latent", num_directions=J, seed=0)),
        "ref_tc": ReferenceSIGReg(J, residual=True, window=T),
        "ours_tc": sig(SIGRegLoss("residual", window=T, num_directions=J, seed=0)),
        "lewm_raw": lewm(LeWMLoss(method="raw", num_directions=J, window=T, seed=0)),
        "lewm_tc": lewm(LeWMLoss(method="tc", num_directions=J, window=T, seed=0)),
    }
    return z, impls


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], epilog="Goals: ours <= 1.0x ref, TC <= 1.05x Raw."
    )
    p.add_argument("--batch", "-B", type=int, default=128, help="samples per time step (N = B)")
    p.add_argument("--frames", "-T", type=int, default=4, help="frames per clip (= centering window)")
    p.add_argument("--dim", "-D", type=int, default=192, help="latent dimension")
    p.add_argument("--directions", "-J", type=int, default=1024, help="SIGReg directions")
    p.add_argument("--repeats", type=int, default=15, help="timed repeats per implementation")
    p.add_argument("--warmup", type=int, default=2, help="untimed calls per implementation")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (CPU)")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--quick", action="store_true", help="tiny sizes and 3 repeats (smoke test)")
    p.add_argument("--no-memory", action="store_true", help="skip the peak-memory measurement")
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    p.add_argument("--memory-probe", action="store_true", help=argparse.SUPPRESS)  # internal
    return p


def _memory_in_subprocess(args) -> dict[str, float | None]:
    """CPU peaks from a fresh process whose glibc mmap threshold is pinned from the start.

    Timing runs with the default allocator; pinning the threshold in the timed process would
    make every buffer a fresh mmap (slow) and, set late, lets heap chunks freed earlier absorb the
    measured buffers (undercount). A fresh process measures cleanly.
    """
    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536", "MALLOC_TRIM_THRESHOLD_": "65536"}
    cmd = [sys.executable, os.path.abspath(__file__), "--memory-probe"]
    cmd += ["-B", str(args.batch), "-T", str(args.frames), "-D", str(args.dim), "-J", str(args.directions)]
    cmd += ["--threads", str(args.threads)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    if proc.returncode != 0:
        raise RuntimeError(f"memory probe failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> dict:
    p = _parser()
    args = p.parse_args(argv)
    if args.quick:
        args.batch, args.dim, args.directions, args.repeats, args.warmup = 32, 32, 64, 3, 1
    if args.device not in ("cpu", "cuda") or (args.device == "cuda" and not torch.cuda.is_available()):
        p.error(f"--device {args.device!r}: expected 'cpu' or 'cuda' (with CUDA available)")
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    B, T, D, J = args.batch, args.frames, args.dim, args.directions
    z, impls = _build(B, T, D, J, device)

    if args.memory_probe:
        for fn in impls.values():
            _step(fn, z)  # lazy initialisations out of the way
        print(json.dumps({name: _peak_bytes(fn, z, device) for name, fn in impls.items()}))
        return {}

    # Same directions -> same value and gradient (the benchmark compares like with like)
    a = sample_directions(D, J, seed=1, step=0, device=device)
    zz = z.detach().clone().requires_grad_()
    ref_v = ReferenceSIGReg(J, residual=False)(z, a)
    ref_v.backward()
    g_ref, z.grad = z.grad.clone(), None
    ours_v = sigreg_statistic(zz.transpose(0, 1), a)
    ours_v.backward()
    rel_val = abs(ours_v.item() - ref_v.item()) / abs(ref_v.item())
    rel_grad = ((zz.grad - g_ref).abs().max() / g_ref.abs().max()).item()

    load0 = os.getloadavg()[0]
    for fn in impls.values():
        for _ in range(args.warmup):
            _step(fn, z)
    times: dict[str, list[float]] = {k: [] for k in impls}
    order = list(impls)
    rng = random.Random(0)
    for _ in range(args.repeats):
        rng.shuffle(order)  # a fixed order lets one implementation always follow the same other one
        for name in order:
            times[name].append(_time_once(impls[name], z, device))
    load1 = os.getloadavg()[0]
    if args.no_memory:
        peaks = dict.fromkeys(impls)
    elif device.type == "cuda":
        peaks = {name: _peak_bytes(fn, z, device) for name, fn in impls.items()}
    else:
        peaks = _memory_in_subprocess(args)
    med = {k: statistics.median(v) for k, v in times.items()}
    pairs = {
        "ours_raw / ref_raw": ("ours_raw", "ref_raw"),
        "ours_tc / ref_tc": ("ours_tc", "ref_tc"),
        "ours_tc / ours_raw (TC overhead)": ("ours_tc", "ours_raw"),
        "ref_tc / ref_raw": ("ref_tc", "ref_raw"),
        "lewm_tc / lewm_raw (TC overhead, full loss + diagnostics)": ("lewm_tc", "lewm_raw"),
    }
    # ratio of the medians, and the median of the per-repeat ratios (runs of one repeat are
    # adjacent in time, so this one is less sensitive to load that comes and goes)
    ratios = {k: med[a] / med[b] for k, (a, b) in pairs.items()}
    paired = {
        k: statistics.median(x / y for x, y in zip(times[a], times[b], strict=True))
        for k, (a, b) in pairs.items()
    }

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    dev_name = torch.cuda.get_device_name(device) if device.type == "cuda" else cpu
    print(f"SIGReg forward+backward  B={B} T={T} D={D} J={J} K=17  device={dev_name}  threads={args.threads}")
    print(f"torch {torch.__version__}; load average {load0:.2f} -> {load1:.2f} ({os.cpu_count()} CPUs)")
    print(f"same directions: |ours - ref| / ref = {rel_val:.1e} (value), {rel_grad:.1e} (max grad)")
    print(
        f"{'impl':<10} {'median ms':>10} {'min ms':>8} {'peak MiB':>9}   ({args.repeats} interleaved repeats)"
    )
    for name in impls:
        pk = "n/a" if peaks[name] is None else f"{peaks[name] / 2**20:.1f}"
        print(f"{name:<10} {med[name] * 1e3:>10.2f} {min(times[name]) * 1e3:>8.2f} {pk:>9}")
    print(f"ratios, same run: {'ratio of medians':>16} {'median of paired':>17}")
    for k, v in ratios.items():
        print(f"  {k:<58} {v:>7.3f}x {paired[k]:>8.3f}x")
    if peaks["ref_raw"] and peaks["ours_raw"]:
        print(f"  {'peak memory ours_raw / ref_raw':<58} {peaks['ours_raw'] / peaks['ref_raw']:.3f}x")
    result = {
        "config": {"B": B, "T": T, "D": D, "J": J, "threads": args.threads, "device": dev_name},
        "median_s": med,
        "peak_bytes": peaks,
        "ratios": ratios,
        "paired_ratios": paired,
        "check": {"rel_value": rel_val, "rel_grad": rel_grad},
        "load_average": [load0, load1],
        "torch": torch.__version__,
    }
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    main()
