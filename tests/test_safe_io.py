"""Nothing executes from data: every deserialising call of the package goes through
``tclewm_rl.safe_io``, and each of its readers refuses a crafted file without running it."""

from __future__ import annotations

import ast
import pickle
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from crafted import RunsCode, plant_pickled_entry, write_object_npz
from tensordict import TensorDict

from tclewm_rl import safe_io
from tclewm_rl.errors import UnreadableFileError, UnsafeCheckpointError, UnsafeFileError
from tclewm_rl.safe_io import inside, load_memmap, load_npz, load_torch, read_parquet, torch_dtype

ROOT = Path(__file__).resolve().parents[1]
SAFE_IO = "tclewm_rl/safe_io.py"

# ----------------------------------------------------------------------------------------------
# The source scan
# ----------------------------------------------------------------------------------------------
# Modules whose load(s) calls deserialise Python objects (json builds plain values: it is fine).
_LOADING_MODULES = {"torch", "pickle", "np", "numpy", "marshal", "yaml", "dill", "cloudpickle", "joblib",
                    "shelve", "TensorDict", "TensorDictBase", "MemoryMappedTensor", "jit",
                    "serialization"}  # fmt: skip
# Methods that read objects whatever they are called on (tensordict, torchrl, pandas, pyarrow).
_LOADING_METHODS = {"load_memmap", "load_memmap_", "memmap_refresh_", "read_pickle", "unsafe_load", "loads",
                    "read_table", "read_parquet", "ParquetFile", "ParquetDataset", "open_file", "open_stream",
                    "read_feather", "load_state_dict_from_url"}  # fmt: skip
# Calls named load that read no file of a user's: dm_control's suite.load(domain, task) builds a task from
# the package's own model files.
_NOT_READERS = {"suite.load"}
_PICKLE_MODULES = {"pickle", "cPickle", "dill", "cloudpickle", "shelve", "marshal", "joblib", "_pickle"}


def deserialising_calls(source: str) -> list[str]:
    """Every call in ``source`` that can deserialise Python objects, and every import of a pickle
    module, as ``"line: what"``. ``json.load(s)`` and calls of the safe helpers by their bare names
    (``load_memmap(...)`` imported from ``tclewm_rl.safe_io``) are not listed."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Call):
            f = node.func
            if isinstance(f, ast.Attribute):
                owner = f.value.attr if isinstance(f.value, ast.Attribute) else getattr(f.value, "id", "")
                if f"{owner}.{f.attr}" in _NOT_READERS:
                    pass
                elif (
                    f.attr in ("load", "loads")
                    and owner != "json"
                    and (owner in _LOADING_MODULES or f.attr == "load")
                ):
                    found.append(f"{node.lineno}: {owner}.{f.attr}")
                elif f.attr in _LOADING_METHODS and owner != "json":
                    found.append(f"{node.lineno}: .{f.attr}")
            for kw in node.keywords:
                if kw.arg in ("allow_pickle", "weights_only") and not (
                    isinstance(kw.value, ast.Constant) and kw.value.value is (kw.arg == "weights_only")
                ):
                    found.append(f"{node.lineno}: {kw.arg}={ast.unparse(kw.value)}")
        elif isinstance(node, ast.Import):
            found += [
                f"{node.lineno}: import {a.name}"
                for a in node.names
                if a.name.split(".")[0] in _PICKLE_MODULES
            ]
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] in _PICKLE_MODULES:
            found.append(f"{node.lineno}: from {node.module} import ...")
    return found


def test_the_scan_finds_every_kind_of_deserialising_call():
    # Guards the test below: the scan must see what it is meant to forbid.
    bad = """
import pickle
from cloudpickle import loads
state = torch.load(path, map_location="cpu")
td = TensorDict.load_memmap(d)
td = tensordict.TensorDict.load_memmap(d, allow_pickle=True)
arr = np.load(p, allow_pickle=True)
rb.loads(path)
storage.load(path)
table = pq.read_table(str(p))
x = torch.load(p, weights_only=False)
ok = json.loads(text); ok2 = json.load(f)
ok3 = load_memmap(d); ok4 = torch.load(p, weights_only=True)
"""
    got = sorted(g.split(": ", 1)[1] for g in deserialising_calls(bad))
    assert got == sorted([
        "import pickle", "from cloudpickle import ...", "torch.load", ".load_memmap", ".load_memmap",
        "allow_pickle=True", "np.load", "allow_pickle=True", ".loads", "storage.load", ".read_table",
        "torch.load", "weights_only=False",
        "torch.load",  # weights_only=True is safe, but outside safe_io it is still listed
    ])  # fmt: skip


def test_every_deserialising_call_of_the_package_goes_through_safe_io():
    calls = {}
    for f in sorted([*(ROOT / "tclewm_rl").rglob("*.py"), *(ROOT / "examples").glob("*.py")]):
        rel = f.relative_to(ROOT).as_posix()
        if rel == SAFE_IO:
            continue
        found = deserialising_calls(f.read_text())
        if found:
            calls[rel] = found
    assert calls == {}, (
        "read these files through tclewm_rl.safe_io (load_torch, load_memmap, load_npz, read_parquet) "
        f"instead: {calls}"
    )
    # and the helpers themselves never allow a pickle
    src = (ROOT / SAFE_IO).read_text()
    assert "allow_pickle=True" not in src and "weights_only=False" not in src
    assert "allow_pickle=False" in src and "weights_only=True" in src


# ----------------------------------------------------------------------------------------------
# The readers
# ----------------------------------------------------------------------------------------------
@pytest.fixture
def folder(tmp_path):
    td = TensorDict(
        {"x": torch.arange(6.0).reshape(3, 2), "pixels": {"a": torch.zeros(3, 1, dtype=torch.uint8)}}, [3]
    )
    td.memmap(tmp_path / "td")
    return tmp_path / "td"


def test_the_planted_entry_really_runs_code_with_tensordicts_default(folder, tmp_path):
    # Guards the tests below: tensordict 0.15's own default unpickles the planted entry.
    plant_pickled_entry(folder, tmp_path / "marker")
    with pytest.warns(FutureWarning, match="pickled non-tensor"):
        TensorDict.load_memmap(folder)  # the call the package made before
    assert (tmp_path / "marker").exists()


def test_load_memmap_reads_tensors_and_refuses_a_pickled_entry_unread(folder, tmp_path):
    td = load_memmap(folder, mode="r")
    assert td["x"].sum() == 15 and td["pixels", "a"].dtype == torch.uint8
    marker = tmp_path / "marker"
    plant_pickled_entry(folder, marker)
    with pytest.raises(UnsafeFileError, match="entry 'notes' is a NonTensorData") as info:
        load_memmap(folder)
    assert str(folder / "meta.json") in str(info.value)  # names the file
    assert not marker.exists()


def test_load_memmap_refuses_a_pickle_deep_inside_and_a_class_other_than_tensordict(folder, tmp_path):
    marker = tmp_path / "marker"
    plant_pickled_entry(folder / "pixels", marker)
    with pytest.raises(UnsafeFileError, match=re.escape(str(folder / "pixels" / "meta.json"))):
        load_memmap(folder)
    # the entry's own folder, reached some other way (e.g. a cache pointed at it)
    with pytest.raises(UnsafeFileError, match="NonTensorData, not a TensorDict of tensors"):
        load_memmap(folder / "pixels" / "notes")
    # a stray pickle file, even one that meta.json does not mention
    (folder / "pixels" / "notes").rename(tmp_path / "moved")
    (folder / "stray.pkl").write_bytes(pickle.dumps(RunsCode(marker)))
    with pytest.raises(UnsafeFileError, match=r"stray.pkl' is a pickle"):
        load_memmap(folder)
    assert not marker.exists()


def test_load_memmap_errors_for_what_is_not_a_memmap_folder(tmp_path):
    with pytest.raises(UnreadableFileError, match="meta.json' is missing"):
        load_memmap(tmp_path)
    (tmp_path / "meta.json").write_text("{nope")
    with pytest.raises(UnreadableFileError, match="not readable JSON"):
        load_memmap(tmp_path)


def test_load_torch_refuses_code_and_reads_plain_values(tmp_path):
    marker = tmp_path / "marker"
    torch.save({"w": torch.ones(2), "x": RunsCode(marker)}, tmp_path / "evil.pt")
    with pytest.raises(UnsafeFileError, match=r"\(it asks for exec\)") as info:
        load_torch(tmp_path / "evil.pt")
    assert info.value.wanted == "exec" and str(tmp_path / "evil.pt") in str(info.value)
    assert not marker.exists()
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(UnreadableFileError, match="not a torch file"):
        load_torch(tmp_path / "junk.pt")
    torch.save({"w": torch.ones(2), "cfg": {"lr": 0.1}}, tmp_path / "ok.pt")
    assert load_torch(tmp_path / "ok.pt")["cfg"] == {"lr": 0.1}
    assert issubclass(UnsafeCheckpointError, UnsafeFileError)  # a refused checkpoint is one too


def test_load_npz_refuses_object_arrays_unread(tmp_path):
    marker = tmp_path / "marker"
    p = write_object_npz(tmp_path / "states.npz", marker, qpos=np.zeros((2, 3)))
    with pytest.raises(UnsafeFileError, match="array 'objects' holds Python objects") as info:
        load_npz(p)
    assert str(p) in str(info.value) and not marker.exists()
    np.savez(p, qpos=np.zeros((2, 3)), objects=np.array(["bowl", "plate"]))
    assert load_npz(p)["objects"].tolist() == ["bowl", "plate"]
    np.save(tmp_path / "bare.npy", np.zeros(2))
    with pytest.raises(UnreadableFileError, match="not an .npz"):
        load_npz(tmp_path / "bare.npy")
    with pytest.raises(FileNotFoundError):
        load_npz(tmp_path / "missing.npz")


def test_init_state_files_are_read_without_pickle(tmp_path):
    from tclewm_rl.envs.init_states import load_init_states

    marker = tmp_path / "marker"
    arrays = dict(version=np.array(1), qpos=np.zeros((1, 3)), mocap_pos=np.zeros((1, 3)),
                  mocap_quat=np.zeros((1, 4)))  # fmt: skip
    write_object_npz(tmp_path / "smoke" / "pick_place_bowl.npz", marker, **arrays)
    with pytest.raises(UnsafeFileError, match="pick_place_bowl.npz"):
        load_init_states("smoke", "pick_place_bowl", root=tmp_path)
    assert not marker.exists()
    assert len(load_init_states("smoke", "pick_place_bowl")) == 50  # the package's own files still load


def test_torch_dtype_accepts_only_dtypes():
    assert torch_dtype("float32") is torch.float32 and torch_dtype("torch.bool") is torch.bool
    for bad in ("load", "Tensor", "float", None, 3):
        with pytest.raises(UnreadableFileError, match="is not a torch dtype"):
            torch_dtype(bad, "x")


def test_inside_refuses_paths_that_leave_their_folder(tmp_path):
    root = tmp_path / "out"
    (root / "stages" / "a").mkdir(parents=True)
    assert inside(root, "stages/a", what="r") == root / "stages" / "a"
    assert inside(root, "data", what="r", base=root / "stages" / "a") == root / "stages" / "a" / "data"
    assert inside(root, str(root / "x"), what="r", absolute_ok=True) == root / "x"
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "outside").mkdir()
    bad = ["/etc", str(tmp_path / "elsewhere"), "../elsewhere", "stages/../../elsewhere", "", None, 3]
    for rel in bad:
        with pytest.raises(UnsafeFileError, match="record r is"):
            inside(root, rel, what="record r")
    for rel in (str(tmp_path / "outside"), "../../../outside", str(root) + "/../outside"):
        with pytest.raises(UnsafeFileError, match="leads out of"):
            inside(root, rel, what="r", base=root / "stages" / "a", absolute_ok=True)
    # links followed, at every component: a link out of the folder is refused, one inside it is not
    (root / "link").symlink_to(tmp_path / "elsewhere")
    (root / "near").symlink_to(root / "stages")
    for rel in ("link", "link/x.json", "stages/../link/x"):
        with pytest.raises(UnsafeFileError, match="through a symbolic link"):
            inside(root, rel, what="r")
    assert inside(root, "near/a", what="r") == root / "near" / "a"


def test_the_pyarrow_floor_has_cve_2023_47248_fixed(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    text = (ROOT / "pyproject.toml").read_text()
    floor = re.search(r'"pyarrow>=([\d.]+)"', text).group(1)
    assert safe_io._version_tuple(floor) == safe_io.PYARROW_MIN == (14, 0, 1)
    assert safe_io._version_tuple(pa.__version__) >= safe_io.PYARROW_MIN  # what is installed
    assert safe_io._version_tuple("14.0.0") < safe_io.PYARROW_MIN <= safe_io._version_tuple("14.0.1")
    pq.write_table(pa.table({"a": [1, 2]}), tmp_path / "t.parquet")
    assert read_parquet(tmp_path / "t.parquet").column("a").to_pylist() == [1, 2]
