import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_planning_benchmark_quick(tmp_path):
    out = tmp_path / "bench.json"
    res = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "planning.py"),
            "--quick",
            "--threads",
            "1",
            "2",
            "--bf16",
            "yes",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert "TorchRL/bare calls/s ratio" in res.stdout and "2048^2 fp32 matmul" in res.stdout
    r = json.loads(out.read_text())
    assert r["gflop_per_call"]["naive"] > 1.5 * r["gflop_per_call"]["incremental"]
    assert r["torchrl_over_bare_calls_per_s"] > 0 and r["load_before"]
    # one measurement per thread count, each with its load; the CPU kind; the shared context's FLOPs
    assert [x["threads"] for x in r["by_threads"]] == [1, 2] and all(x["load_after"] for x in r["by_threads"])
    assert r["machine"] and "2 thread(s), load average before" in res.stdout
    assert r["gflop_per_call"]["per_row"] > r["gflop_per_call"]["incremental"]
    assert set(r["by_threads"][1]["shared_over_per_row_calls_per_s"]) == {"torchrl", "bare"}
    # the compiled planning path, also with the candidates split over worker threads
    assert "compiled planning path" in res.stdout
    for x in r["by_threads"]:
        assert set(x["compiled_over_eager_calls_per_s"]) == {"torchrl", "torchrl_workers", "bare"}
        assert all(v > 0 for v in x["compiled_over_eager_calls_per_s"].values())
    # the bf16 rows (asked for: this CPU may lack bf16 units, then they are emulated and say so)
    assert "bf16 autocast: TorchRL planner" in res.stdout and r["settings"]["bf16"] is True
    for x in r["by_threads"]:
        assert set(x["bf16_over_fp32_calls_per_s"]) == {"torchrl", "bare"}
        assert x["seconds_per_call"]["torchrl_bf16_compiled"] > 0
