"""Checkpoints are untrusted input: a crafted ``.pt`` whose pickle runs code is refused by every
entry point that reads one, before any of its code runs; real checkpoints still load."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tclewm_rl.analysis.report import analyze_checkpoints, load_encoder
from tclewm_rl.collectors.evaluate import EvalConfig, evaluate

# The names trainers have always exported (re-exported from tclewm_rl.checkpoints), so that these
# tests also run, and fail, on the code before the fix.
from tclewm_rl.trainers.bc import BC_CHECKPOINT_FORMAT, TrainBCConfig, load_bc_policy, train_bc
from tclewm_rl.trainers.common import load_checkpoint, save_checkpoint
from tclewm_rl.trainers.world_model import CHECKPOINT_FORMAT as WM_CHECKPOINT_FORMAT
from tclewm_rl.trainers.world_model import TrainWMConfig, load_world_model, train_world_model

ROOT = Path(__file__).resolve().parents[1]
REFUSED = "is not a safe tclewm-rl checkpoint"


class _RunsCode:
    """Unpickling this object calls ``exec``: the file it lands in would run code when opened."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return exec, (f"import pathlib; pathlib.Path({str(self.marker)!r}).touch()",)


def write_crafted(path: Path, marker: Path, fmt: str) -> Path:
    """A file shaped like a real checkpoint (right format tag) that runs code when unpickled."""
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": fmt, "step": 1, "payload": _RunsCode(marker)}, path)
    return path


@pytest.fixture(scope="module")
def real(tmp_path_factory, make_square_dataset):
    """A tiny dataset and a real world-model checkpoint trained on it (2 steps)."""
    root = tmp_path_factory.mktemp("ckpt")
    info = {"suite": "synthetic", "tasks": ["a", "b"], "env_config": {"image_size": 64}}
    make_square_dataset(root / "data", episodes=6, length=25, info=info)
    train_world_model(TrainWMConfig.from_preset(
        "cpu", data=str(root / "data"), out=str(root / "wm"), steps=2, batch_size=4, num_directions=16,
        progress=False, collect_if_missing=False, precision="fp32", val_every=0, logger="none",
    ))  # fmt: skip
    return {"root": root, "data": root / "data", "wm": root / "wm"}


def _bc_cfg(real, out, **kw) -> TrainBCConfig:
    base = dict(wm_checkpoint=str(real["wm"]), data=str(real["data"]), out=str(out), steps=2, batch_size=4,
                progress=False, precision="fp32", cache_dir=str(real["root"] / "cache"), eval_rollouts=0,
                val_every=0, logger="none")  # fmt: skip
    return TrainBCConfig.from_preset("cpu", **{**base, **kw})


def _wm_cfg(real, out, **kw) -> TrainWMConfig:
    base = dict(data=str(real["data"]), out=str(out), steps=2, batch_size=4, num_directions=16,
                progress=False, collect_if_missing=False, precision="fp32", val_every=0,
                logger="none")  # fmt: skip
    return TrainWMConfig.from_preset("cpu", **{**base, **kw})


def test_the_crafted_file_really_runs_code_when_unpickled(tmp_path):
    # Guards the tests below: they only mean something if the file is really dangerous.
    evil = write_crafted(tmp_path / "evil.pt", tmp_path / "marker", WM_CHECKPOINT_FORMAT)
    torch.load(evil, weights_only=False)
    assert (tmp_path / "marker").exists()


# Every way a checkpoint path enters the package, as the example scripts call it:
# (name, format tag of the crafted file, where it must be, call(real, crafted path, tmp_path)).
ENTRY_POINTS = {
    "load_checkpoint": (WM_CHECKPOINT_FORMAT, "evil.pt", lambda r, p, t: load_checkpoint(p)),
    "load_world_model": (WM_CHECKPOINT_FORMAT, "evil.pt", lambda r, p, t: load_world_model(p)),
    "load_bc_policy": (BC_CHECKPOINT_FORMAT, "evil.pt", lambda r, p, t: load_bc_policy(p)),
    # train_wm.py --resume
    "train_wm --resume": (
        WM_CHECKPOINT_FORMAT, "run/checkpoint.pt",
        lambda r, p, t: train_world_model(_wm_cfg(r, p.parent, resume=True)),
    ),
    # train_bc.py --wm-checkpoint (the dataset is read from the world-model checkpoint)
    "train_bc --wm-checkpoint": (
        WM_CHECKPOINT_FORMAT, "evil.pt",
        lambda r, p, t: train_bc(_bc_cfg(r, t / "bc", wm_checkpoint=str(p), data="")),
    ),
    # train_bc.py --wm-checkpoint --data (the encoder is loaded from the checkpoint)
    "train_bc --wm-checkpoint --data": (
        WM_CHECKPOINT_FORMAT, "evil.pt", lambda r, p, t: train_bc(_bc_cfg(r, t / "bc", wm_checkpoint=str(p))),
    ),
    # train_bc.py --encoder random (the architecture is read from the checkpoint)
    "train_bc --encoder random": (
        WM_CHECKPOINT_FORMAT, "evil.pt",
        lambda r, p, t: train_bc(_bc_cfg(r, t / "bc", wm_checkpoint=str(p), encoder="random")),
    ),
    # train_bc.py --resume
    "train_bc --resume": (
        BC_CHECKPOINT_FORMAT, "bc/checkpoint.pt", lambda r, p, t: train_bc(_bc_cfg(r, p.parent, resume=True)),
    ),
    # evaluate.py --policy
    "evaluate --policy": (
        BC_CHECKPOINT_FORMAT, "evil.pt",
        lambda r, p, t: evaluate(EvalConfig(policy=str(p), suite="smoke", out=str(t / "ev"), progress=False)),
    ),
    # analyze.py --checkpoint
    "analyze --checkpoint": (
        WM_CHECKPOINT_FORMAT, "evil.pt",
        lambda r, p, t: analyze_checkpoints([p], r["data"], t / "report", targets=("ee",)),
    ),
    "analysis load_encoder": (WM_CHECKPOINT_FORMAT, "evil.pt", lambda r, p, t: load_encoder(p)),
}  # fmt: skip


@pytest.mark.parametrize("entry", list(ENTRY_POINTS))
def test_every_entry_point_refuses_a_crafted_checkpoint_without_running_it(real, tmp_path, entry):
    fmt, where, call = ENTRY_POINTS[entry]
    marker = tmp_path / "marker"
    evil = write_crafted(tmp_path / where, marker, fmt)
    with pytest.raises(ValueError, match=re.escape(REFUSED)) as info:
        call(real, evil, tmp_path)
    assert type(info.value).__name__ == "UnsafeCheckpointError"
    assert str(evil) in str(info.value)  # names the file
    assert "re-created" in str(info.value)  # says what to do with an old checkpoint
    assert "(it asks for exec)" in str(info.value)  # and what it asked for
    assert not marker.exists(), "the crafted checkpoint's code ran"


def _run_example(script: str, *args) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, str(ROOT / "examples" / script), *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)


@pytest.mark.parametrize(
    "script, fmt, args",
    [
        ("evaluate.py", BC_CHECKPOINT_FORMAT, ["--suite", "smoke", "--policy"]),
        ("train_bc.py", WM_CHECKPOINT_FORMAT, ["--wm-checkpoint"]),
    ],
)
def test_examples_refuse_a_crafted_checkpoint_end_to_end(tmp_path, script, fmt, args):
    marker = tmp_path / "marker"
    evil = write_crafted(tmp_path / "shared" / "evil.pt", marker, fmt)
    res = _run_example(script, *args, evil, "--out", tmp_path / "out")
    assert res.returncode == 1, res.stderr[-3000:]
    assert f"error: {str(evil)!r} {REFUSED}" in res.stderr, res.stderr[-3000:]
    assert "Traceback" not in res.stderr
    assert not marker.exists(), "the crafted checkpoint's code ran"


def test_real_checkpoints_are_plain_and_load_with_weights_only(real):
    state = torch.load(real["wm"] / "checkpoint.pt", weights_only=True)  # no allow-list needed
    assert state["format"] == WM_CHECKPOINT_FORMAT and state["step"] == 2
    assert isinstance(state["train_config"], dict) and isinstance(state["model_config"], dict)
    assert isinstance(state["rng"]["numpy"]["key"], torch.Tensor)
    wm, meta = load_world_model(real["wm"])
    assert meta["step"] == 2 and meta["model_config"] == state["model_config"]


def test_a_checkpoint_from_before_plain_values_is_refused_with_what_to_do(real, tmp_path):
    # Checkpoints written before this change held numpy's RNG state (an ndarray).
    state = torch.load(real["wm"] / "checkpoint.pt", weights_only=True)
    state["rng"]["numpy"] = np.random.get_state()
    old = tmp_path / "old.pt"
    torch.save(state, old)
    with pytest.raises(ValueError, match="must be re-created") as info:
        load_world_model(old)
    assert str(old) in str(info.value)


def test_save_refuses_values_that_would_not_load_safely(tmp_path):
    path = tmp_path / "c.pt"
    with pytest.raises(TypeError, match="'rng/numpy' is a numpy.ndarray"):
        save_checkpoint(path, {"rng": {"numpy": np.zeros(3)}})
    with pytest.raises(TypeError, match=r"'versions/torch' is a torch.torch_version.TorchVersion"):
        save_checkpoint(path, {"versions": {"torch": torch.__version__}})
    assert list(tmp_path.iterdir()) == []  # nothing written
    save_checkpoint(path, {"format": "x/1", "w": torch.ones(2), "cfg": {"views": ("a", "b"), "lr": 0.1}})
    assert load_checkpoint(path, expect_format="x/1")["cfg"] == {"views": ("a", "b"), "lr": 0.1}
    with pytest.raises(ValueError, match="is not a 'y/1' checkpoint"):
        load_checkpoint(path, expect_format="y/1")


def test_only_the_safe_reader_calls_torch_load_and_only_with_weights_only():
    # checkpoints.load_checkpoint reads through tclewm_rl.safe_io.load_torch (tests/test_safe_io.py
    # checks every other deserialising call too)
    import ast

    calls = []
    for f in sorted((ROOT / "tclewm_rl").rglob("*.py")):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Call) and ast.unparse(node.func) == "torch.load":
                kw = {k.arg: ast.unparse(k.value) for k in node.keywords}
                calls.append((f.relative_to(ROOT).as_posix(), kw.get("weights_only")))
    assert calls == [("tclewm_rl/safe_io.py", "True")], calls
