"""Shared cores: each training's slowdown beside a CPU-bound neighbour process, against itself alone.

Runs ``examples/train_wm.py`` (cpu preset, B = 32) and ``examples/train_bc.py`` (cpu head, B = 256)
on a synthetic dataset in the real on-disk format, each alone and next to a neighbour that spins
one core (``python -c "while True: pass"``), in interleaved rounds (alone, beside, alone, ...) so
that drift in the machine's load hits both alike. Steps/s come from each run's ``summary.json``
(the first step, warm-up, excluded). Prints ``slowdown = alone steps/s / beside steps/s`` per
training (goal <= 2.5x on the 2-core machine) for the library's thread policy and, with
``--compare-default``, for the behaviour before it (libgomp's default spin-wait,
``GOMP_SPINCOUNT=300000``, and threads fixed at the CPU count), all measured in this run.

    python benchmarks/shared_cores.py                               # ~4 min on the 2-core machine
    python benchmarks/shared_cores.py --compare-default --rounds 1  # and the old behaviour, ~6 min
    python benchmarks/shared_cores.py --quick            # a smoke run (used by the tests)
"""

from __future__ import annotations

# isort: off
import tclewm_rl  # noqa: F401  # first: the thread policy must be in place before torch loads

# isort: on
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
ROOT = Path(__file__).resolve().parents[1]


def _run(script: str, args: list[str], out: Path, env: dict) -> float:
    cmd = [sys.executable, str(ROOT / "examples" / script), *args, "--out", str(out), "--overwrite",
           "--no-progress", "--logger", "none", "--val-every", "0"]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=3600)
    if res.returncode:
        raise RuntimeError(f"{script} failed:\n{res.stderr[-3000:]}")
    v = json.loads((out / "summary.json").read_text())["steps_per_s"]
    return float("nan") if v is None else float(v)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--wm-steps", type=int, default=30, help="world-model steps per run")
    p.add_argument("--bc-steps", type=int, default=150, help="BC steps per run")
    p.add_argument("--rounds", type=int, default=2, help="interleaved alone/beside rounds")
    p.add_argument("--compare-default", action="store_true", help="also run with libgomp's default spin")
    p.add_argument("--threads", type=int, default=0, help="--threads of the trainings (0: the policy's)")
    p.add_argument("--quick", action="store_true", help="tiny run for smoke tests")
    args = p.parse_args(argv)
    if args.quick:
        args.wm_steps, args.bc_steps, args.rounds = 3, 3, 1
    from train_step import synthetic_dataset

    tmp = tempfile.TemporaryDirectory()
    root = Path(tmp.name)
    ds = synthetic_dataset(root / "ds")
    # The trainings choose their threads by the library's policy (OMP_NUM_THREADS unset) unless --threads.
    drop = ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY", "OMP_NUM_THREADS")
    base_env = {k: v for k, v in os.environ.items() if k not in drop}
    base_env["PYTHONPATH"] = os.pathsep.join([str(ROOT), base_env.get("PYTHONPATH", "")])
    common = ["--data", str(ds.path), "--ckpt-every", "100000", "--threads", str(args.threads)]
    wm_args = [*common, "--no-collect-if-missing"] + (
        ["--batch-size", "4", "--num-directions", "32"] if args.quick else []
    )
    # A world-model checkpoint for BC (its encoder architecture, random weights: --encoder random).
    _run("train_wm.py", [*wm_args, "--steps", "1", "--batch-size", "4"], root / "wm0", base_env)
    bc_args = [*common, "--wm-checkpoint", str(root / "wm0"), "--encoder", "random", "--eval-rollouts", "0",
               "--cache-dir", str(root / "cache"), "--batch-size", "4" if args.quick else "256"]  # fmt: skip
    _run("train_bc.py", [*bc_args, "--steps", "2"], root / "bc0", base_env)  # fills the token cache
    wm_args += ["--steps", str(args.wm_steps)]
    bc_args += ["--steps", str(args.bc_steps)]
    policies = {"policy": (base_env, [])}
    if args.compare_default:  # the behaviour before the policy: long spin, threads fixed at the CPU count
        ncpu = str(len(os.sched_getaffinity(0)))
        policies["old default"] = ({**base_env, "GOMP_SPINCOUNT": "300000"}, ["--threads", ncpu])
    jobs = {"wm": ("train_wm.py", wm_args), "bc": ("train_bc.py", bc_args)}
    sps: dict = {(pol, job, mode): [] for pol in policies for job in jobs for mode in ("alone", "beside")}
    print(f"# shared cores: {os.cpu_count()} CPUs, neighbour = 1 spinning process, {args.rounds} rounds")
    for r in range(args.rounds):
        for pol, (env, extra) in policies.items():
            for job, (script, jargs) in jobs.items():
                for mode in ("alone", "beside"):
                    nb = (
                        subprocess.Popen([sys.executable, "-c", "while True: pass"])
                        if mode == "beside"
                        else None
                    )
                    try:
                        v = _run(script, [*jargs, *extra], root / f"{job}_{mode}", env)
                    finally:
                        if nb is not None:
                            nb.kill()
                            nb.wait()
                    sps[pol, job, mode].append(v)
                    print(f"round {r}: {pol:16s} {job} {mode:6s} {v:8.2f} steps/s", flush=True)
    res: dict = {}
    for pol in policies:
        for job in jobs:
            a, b = statistics.median(sps[pol, job, "alone"]), statistics.median(sps[pol, job, "beside"])
            res[f"{pol}/{job}"] = {"alone_steps_per_s": a, "beside_steps_per_s": b, "slowdown": a / b}
            print(
                f"{pol:16s} {job}: alone {a:.2f} steps/s, beside a busy neighbour {b:.2f} steps/s -> "
                f"slowdown {a / b:.2f}x (goal <= 2.5x)"
            )
    if args.compare_default:
        for job in jobs:
            new, old = res[f"policy/{job}"], res[f"old default/{job}"]
            ratio = new["alone_steps_per_s"] / old["alone_steps_per_s"]
            print(f"{job}: alone, policy vs old default: {ratio:.2f}x steps/s (goal: ~1, no loss alone)")
    tmp.cleanup()
    return res


if __name__ == "__main__":
    main()
