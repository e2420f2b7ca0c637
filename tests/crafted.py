"""Crafted files for the tests that check nothing executes from data: each would run code (touch a
marker file) if the package unpickled it. Shared by tests/test_safe_io.py, tests/data/ and
tests/trainers/ (``tests/`` is on ``sys.path`` through its conftest)."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np


class RunsCode:
    """Unpickling this object calls ``exec``, which creates ``marker``."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return exec, (f"import pathlib; pathlib.Path({str(self.marker)!r}).touch()",)


def plant_pickled_entry(folder: Path, marker: Path, key: str = "notes") -> Path:
    """Add to the memory-mapped TensorDict ``folder`` a ``NonTensorData`` entry ``key`` whose
    ``other.pickle`` runs code, exactly as tensordict writes a non-tensor entry it cannot store as
    JSON (``{"type": "NonTensorData"}`` in ``meta.json``, and the pickled fields beside the entry's
    own ``meta.json``). Returns the pickle file."""
    folder = Path(folder)
    meta_path = folder / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta[key] = {"type": "NonTensorData"}
    meta_path.write_text(json.dumps(meta))
    entry = folder / key
    entry.mkdir()
    (entry / "meta.json").write_text(
        json.dumps({"_type": "<class 'tensordict.tensorclass.NonTensorData'>", "_metadata": None,
                    "_is_non_tensor": True})
    )  # fmt: skip
    pkl = entry / "other.pickle"
    pkl.write_bytes(pickle.dumps({"data": RunsCode(marker)}))
    return pkl


def write_object_npz(path: Path, marker: Path, **arrays) -> Path:
    """An ``.npz`` with ``arrays`` plus an object array ``objects`` whose pickle runs code."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays, objects=np.array([RunsCode(marker)], dtype=object))
    return path
