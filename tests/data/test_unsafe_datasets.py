"""A dataset someone shares is untrusted input: a storage entry whose pickle would run code is refused
by every reader and every script, before it is unpickled; a real dataset still opens. The same for the
other files a dataset import reads (LeRobot's path templates, MCAP's schema)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from crafted import plant_pickled_entry
from tensordict import TensorDict

from tclewm_rl.data import DatasetError, DemoDataset, UnsafeDatasetError, export_lerobot, export_mcap
from tclewm_rl.errors import UnsafeFileError

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def crafted(dataset, tmp_path):
    """A real dataset whose storage gained a ``NonTensorData`` entry that touches ``marker`` when
    unpickled (``storage/meta.json`` lists it; ``storage/notes/other.pickle`` holds the payload)."""
    marker = tmp_path / "marker"
    plant_pickled_entry(Path(dataset.path) / "storage", marker)
    return Path(dataset.path), marker


def test_the_crafted_dataset_really_runs_code_when_opened_as_before(crafted):
    # Guards the tests below: what DemoDataset.open called before this fix runs the payload.
    path, marker = crafted
    with pytest.warns(FutureWarning):
        TensorDict.load_memmap(path / "storage")
    assert marker.exists()


def test_demo_dataset_open_refuses_the_crafted_dataset_unread(crafted):
    path, marker = crafted
    with pytest.raises(UnsafeDatasetError, match="is refused") as info:
        DemoDataset.open(path)
    msg = str(info.value)
    assert str(path / "storage" / "meta.json") in msg and "'notes' is a NonTensorData" in msg  # which, why
    assert "re-create it" in msg  # what to do
    assert isinstance(info.value, DatasetError) and isinstance(info.value, UnsafeFileError)
    assert not marker.exists(), "the crafted dataset's code ran"


@pytest.mark.parametrize("reader", ["export_mcap", "export_lerobot", "verify=full", "writable"])
def test_every_library_reader_of_a_dataset_refuses_it(crafted, tmp_path, reader):
    path, marker = crafted
    call = {
        "export_mcap": lambda: export_mcap(path, tmp_path / "x.mcap"),
        "export_lerobot": lambda: export_lerobot(path, tmp_path / "lr", progress=False),
        "verify=full": lambda: DemoDataset.open(path, verify="full"),
        "writable": lambda: DemoDataset.open(path, writable=True),  # resuming a collection
    }[reader]
    with pytest.raises(UnsafeDatasetError, match="NonTensorData"):
        call()
    assert not marker.exists()


def test_a_real_dataset_still_opens(dataset):
    ds = DemoDataset.open(dataset.path, verify="full")
    assert ds.num_episodes == 8


def test_a_schema_that_names_no_dtype_or_leaves_the_storage_is_refused(dataset):
    mpath = Path(dataset.path) / "manifest.json"
    good = json.loads(mpath.read_text())
    for field, value, match in [
        ("dtype", "load", "'load' is not a torch dtype"),  # getattr(torch, "load") would be a function
        ("shape", "3", "expected {'shape'"),
    ]:
        m = json.loads(json.dumps(good))
        m["schema"]["action"][field] = value
        mpath.write_text(json.dumps(m))
        with pytest.raises(DatasetError, match=match):
            DemoDataset.open(dataset.path)
    m = json.loads(json.dumps(good))
    m["schema"]["../../outside"] = m["schema"].pop("action")
    mpath.write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="is not a key name"):
        DemoDataset.open(dataset.path)


def _run(script: str, *args) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    cmd = [sys.executable, str(ROOT / "examples" / script), *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)


@pytest.mark.parametrize(
    "script, args",
    [
        ("train_wm.py", ["--data", "{data}", "--out", "{tmp}/wm", "--steps", "1", "--logger", "none"]),
        ("train_bc.py", ["--encoder", "oracle", "--data", "{data}", "--out", "{tmp}/bc", "--steps", "1"]),
        ("export_mcap.py", ["{data}", "--out", "{tmp}/x.mcap"]),
        ("export_lerobot.py", ["{data}", "--out", "{tmp}/lr"]),
    ],
)
def test_the_scripts_refuse_a_crafted_dataset_end_to_end(crafted, tmp_path, script, args):
    path, marker = crafted
    res = _run(script, *(a.format(data=path, tmp=tmp_path) for a in args))
    assert res.returncode == 1, res.stderr[-3000:]
    assert f"error: dataset {path} is refused" in res.stderr, res.stderr[-3000:]
    assert str(path / "storage" / "meta.json") in res.stderr
    assert "Traceback" not in res.stderr
    assert not marker.exists(), "the crafted dataset's code ran"
