"""``benchmarks/gpu_check.py`` (run by ``scripts/gpu_check.sh``) on this CPU machine, piece by piece:
the dependency report imports no simulator, check 6 steps the real simulator where it is installed,
a bad ``--out`` is refused, and the summary files say what ran and what was skipped. The whole
script from a bundle in a venv is ``tests/test_gpu_bundle.py``'s slow test; the planning check is
``tests/planning/test_gpu_check_planning.py``."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "gpu_check.py"


def _gpu_check():
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_dependency_check_reports_the_simulator_without_importing_dm_control():
    code = (
        "import json, sys; sys.path.insert(0, 'benchmarks'); import gpu_check; "
        "rec = gpu_check.check_dependencies(); "
        "print(json.dumps([rec, 'dm_control' in sys.modules]))"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-3000:]
    rec, imported_dm_control = json.loads(res.stdout.strip().splitlines()[-1])
    assert rec["status"] == "ok" and not imported_dm_control
    assert set(rec["versions"]) == {
        "torch",
        "tensordict",
        "torchrl",
        "pyvers",
        "hoptorch",
        "cloudpickle",
        "packaging",
    }
    assert rec["versions"]["torchrl"] == {"version": "0.15.0", "from": "machine"}
    assert rec["simulator"]["dm-control"] == "1.0.52"  # found, not imported
    assert rec["cuda"]["devices"] == []  # this machine has no GPU
    assert "no CUDA device" in res.stdout


def test_the_simulator_check_steps_the_real_env_where_mujoco_is_installed(capsys):
    rec = _gpu_check().check_simulator(image_size=64, steps=3)
    assert rec["status"] == "ok" and rec["steps"] == 3 and rec["steps_per_s"] > 0
    assert rec["views"] == ["agentview", "wrist"] and rec["image_size"] == 64
    assert "steps/s (3 random steps)" in capsys.readouterr().out


def test_an_out_that_is_a_file_is_refused_before_anything_runs(tmp_path):
    (tmp_path / "f").write_text("x")
    res = subprocess.run(
        [sys.executable, str(SCRIPT), "--out", str(tmp_path / "f")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert (
        res.returncode == 2 and res.stderr.startswith("error: --out") and "1. dependencies" not in res.stdout
    )
    assert (tmp_path / "f").read_text() == "x"


def test_the_summary_says_what_ran_what_was_skipped_and_why(tmp_path):
    gc = _gpu_check()
    summary = {
        "started_utc": "2026-12-25 13:00 UTC",
        "host": "h",
        "argv": [],
        "total_s": 301.0,
        "exit_code": 1,
        "verdict": "FAILED: speed",
        "within_budget": True,
        "checks": {
            "dependencies": {
                "status": "ok",
                "python": "3.12.3",
                "seconds": 2.0,
                "versions": {
                    "torch": {"version": "2.11.0+cu130", "from": "machine"},
                    "torchrl": {"version": "0.15.0", "from": "bundle"},
                },
                "simulator": {"mujoco": None, "dm-control": None},
                "cuda": {"devices": [{"name": "NVIDIA H100", "gib": 79.2, "capability": "9.0"}]},
            },
            "cpu_equals_cuda": {
                "status": "ok",
                "seconds": 9.0,
                "cpu": {},
                "cuda_tf32_off": {"max_rel": 3e-6, "rtol": 1e-4},
                "cuda_tf32_on": {"max_rel": 4e-3, "rtol": 2e-2},
            },
            "speed": {
                "status": "FAILED",
                "why": "paper_scale.py exited 0; points missing: [('wm', 128, 'fp32')]",
                "seconds": 120.0,
                "points": [
                    {
                        "kind": "wm",
                        "batch": 128,
                        "precision": "bf16",
                        "steps_per_s": 4.5,
                        "peak_cuda_gib": 30.25,
                    }
                ],
            },
            "global_batchnorm": {
                "status": "skipped",
                "why": "needs 2 GPUs, this machine has 1",
                "seconds": 20.0,
            },
            "planning": {
                "status": "ok",
                "seconds": 30.0,
                "device": "cuda",
                "plan_diff": 0.0,
                "call_shape": [300, 30, 5],
                "call_s": {"fp32": 0.21, "bf16": 0.25},
            },
            "simulator": {"status": "skipped", "why": "mujoco and dm-control not installed", "seconds": 0.0},
        },
    }
    gc.write_summary(tmp_path / "out", summary)
    assert json.loads((tmp_path / "out" / "gpu_check.json").read_text()) == summary
    md = (tmp_path / "out" / "gpu_check.md").read_text().splitlines()
    assert md[0] == "# GPU check, 2026-12-25 13:00 UTC"
    assert (
        md[2].startswith("NVIDIA H100 (79 GiB); Python 3.12.3")
        and "verdict: **FAILED: speed** (exit 1)" in md[2]
    )
    rows = {
        line.split(" | ")[0].lstrip("| "): line for line in md if line.startswith("| ") and "---" not in line
    }
    assert (
        "torch 2.11.0+cu130 (machine); torchrl 0.15.0 (bundle); simulator: mujoco absent"
        in rows["1. dependencies"]
    )
    assert "TF32 off: max rel 3.0e-06 (tolerance 0.0001)" in rows[gc.CHECKS["cpu_equals_cuda"]]
    speed = rows[gc.CHECKS["speed"]]
    assert "| FAILED | 120.0 |" in speed and "wm B=128 bf16 4.50 steps/s, peak 30.2 GiB" in speed
    assert "points missing" in speed
    assert "| skipped | 20.0 | needs 2 GPUs" in rows[gc.CHECKS["global_batchnorm"]]
    assert "300 x 30 x 5: fp32 0.210 s, bf16 0.250 s" in rows[gc.CHECKS["planning"]]
    assert os.path.getsize(tmp_path / "out" / "gpu_check.md") < 4000
