"""examples/mc_analysis.py end to end in a subprocess (quick budget)."""

import json
import os
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "mc_analysis.py"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _run(*args):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=120, env=env
    )


def test_help():
    out = _run("--help")
    assert out.returncode == 0 and "--out" in out.stdout and "--quick" in out.stdout


def test_quick_run_writes_json_and_figures(tmp_path):
    out = _run("--out", str(tmp_path / "mc"), "--quick", "--seed", "3", "--threads", "1")
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads((tmp_path / "mc" / "mc_analysis.json").read_text())
    # Keys fixed by docs/design.md.
    assert isinstance(res["argmin"]["var_c"], float) and isinstance(res["argmin"]["var_eps"], float)
    fb = res["fig_b"]
    assert len(fb["var_c"]) == len(fb["delta_ep_latent"]) == len(fb["delta_ep_residual"]) >= 2
    assert fb["var_c"][0] == 0.0 and fb["delta_ep_latent"][0] == 0.0
    assert max(abs(v) for v in fb["delta_ep_residual"]) < 1e-3 < fb["delta_ep_latent"][-1]
    # Grid, its minimum, timings.
    grid = res["grid"]
    loss = grid["loss"]
    assert len(loss) == len(grid["var_c"]) and len(loss[0]) == len(grid["var_eps"])
    i, j = grid["var_c"].index(res["argmin"]["var_c"]), grid["var_eps"].index(res["argmin"]["var_eps"])
    assert loss[i][j] == min(min(row) for row in loss)
    assert res["config"]["seed"] == 3 and res["wall_seconds"] > 0 and res["seconds"]["total"] > 0
    for name in ("mc_heatmap.png", "mc_delta_ep.png"):
        data = (tmp_path / "mc" / name).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 10_000
