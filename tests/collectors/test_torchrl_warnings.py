"""A collection (and the eval-throughput benchmark's collector loop) prints none of TorchRL 0.15's
``WeightUpdaterBase`` deprecation warnings (emitted when ``torchrl.collectors`` is first imported, so
checked in a fresh interpreter)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

CODE = """
import json, sys, warnings
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    from tclewm_rl.collectors import CollectConfig, collect_demonstrations
    ds = collect_demonstrations(CollectConfig(
        suite="smoke", tasks=["press_button"], demos_per_task=1, out=sys.argv[1], image_size=64,
        progress=False))
    assert "torchrl.collectors" in sys.modules and ds.num_episodes == 1
print(json.dumps([f"{w.category.__name__}: {w.message}" for w in caught]))
"""


def test_a_tiny_collection_emits_no_weight_updater_deprecation(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-c", CODE, str(tmp_path / "demos")]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    caught = json.loads(res.stdout.splitlines()[-1])
    assert [w for w in caught if "WeightUpdaterBase" in w] == []
    assert "WeightUpdaterBase" not in res.stderr  # nor printed by a worker


BENCH = """
import functools, json, runpy, sys, warnings
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    bench = runpy.run_path(sys.argv[1])  # benchmarks/eval_throughput.py, as a module (no main)
    from tclewm_rl.collectors.evaluate import make_eval_env
    env = functools.partial(make_eval_env, "smoke", "press_button", slots=[0], num_states=1, image_size=64)
    rate, n = bench["steps_per_s"]([env], functools.partial(bench["random_actor"], "smoke", "press_button"),
                                   64, "direct")
    assert "torchrl.collectors" in sys.modules and n >= 64 and rate > 0
print(json.dumps([f"{w.category.__name__}: {w.message}" for w in caught]))
"""


def test_eval_throughput_benchmark_emits_no_weight_updater_deprecation():
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-c", BENCH, str(ROOT / "benchmarks" / "eval_throughput.py")]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    caught = json.loads(res.stdout.splitlines()[-1])
    assert [w for w in caught if "WeightUpdaterBase" in w] == []
    assert "WeightUpdaterBase" not in res.stderr
