"""examples/export_mcap.py and examples/import_demos.py end to end, in subprocesses."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import torch
from test_hdf5_import import write_libero_file

from tclewm_rl import keys as K
from tclewm_rl.data import DemoDataset

ROOT = Path(__file__).resolve().parents[2]


def _run(script, *args):
    return subprocess.run([sys.executable, str(ROOT / "examples" / script), *map(str, args)],
                          capture_output=True, text=True, timeout=300)  # fmt: skip


def test_help():
    for script in ("export_mcap.py", "import_demos.py", "collect_demos.py"):
        res = _run(script, "--help")
        assert res.returncode == 0 and "--out" in res.stdout, res.stderr


def test_export_then_import_mcap_cli(tmp_path, dataset):
    out = tmp_path / "x.mcap"
    res = _run("export_mcap.py", dataset.path, "--out", out)
    assert res.returncode == 0, res.stderr
    assert "/camera/wrist/image" in res.stdout and "foxglove.CompressedImage" in res.stdout
    res = _run("import_demos.py", "--mcap", out, "--out", tmp_path / "back")
    assert res.returncode == 0, res.stderr
    back = DemoDataset.open(tmp_path / "back", verify="full")
    assert torch.equal(back.data[K.PIXELS_AGENTVIEW], dataset.data[K.PIXELS_AGENTVIEW])
    assert "\x1b[" not in res.stdout  # torchrl's coloured log lines go to stderr, not among the results
    # one episode of the two tasks: the closing block counts the tasks the episodes hold
    res = _run("export_mcap.py", "--data", dataset.path, "--episodes", 0, "--out", tmp_path / "one.mcap")
    assert res.returncode == 0, res.stderr
    res = _run("import_demos.py", "--mcap", tmp_path / "one.mcap", "--out", tmp_path / "one")
    assert res.returncode == 0, res.stderr
    assert "done: imported 1 episodes of 1 task(s)" in res.stdout, res.stdout


def test_import_hdf5_cli(tmp_path):
    path = write_libero_file(tmp_path / "t.hdf5")
    res = _run("import_demos.py", "--hdf5", path, "--out", tmp_path / "ds", "--image-size", 16)
    assert res.returncode == 0, res.stderr
    ds = DemoDataset.open(tmp_path / "ds")
    assert ds.num_episodes == 2 and ds.schema["pixels/agentview"]["shape"] == [3, 16, 16]


def test_import_hdf5_cli_task_order(tmp_path):
    bad = _run(
        "import_demos.py", "--mcap", tmp_path / "x.mcap", "--out", tmp_path / "ds", "--task-order", "files"
    )
    assert bad.returncode != 0 and "--task-order applies to --hdf5 only" in bad.stderr
    path = write_libero_file(tmp_path / "t.hdf5", bddl="x/MY_TASK.bddl")
    res = _run(
        "import_demos.py",
        "--hdf5",
        path,
        "--out",
        tmp_path / "ds",
        "--image-size",
        8,
        "--task-order",
        "libero",
    )
    assert res.returncode != 0 and "not LIBERO tasks" in res.stderr and not (tmp_path / "ds").exists()
