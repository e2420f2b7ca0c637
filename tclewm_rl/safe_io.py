"""Every file the package reads from a user goes through here: plain tensors and values, never code.

Nothing executes from data (STYLE 16). A dataset, a token cache, a checkpoint or a record may come
from someone else, so each reader below refuses, *unread*, whatever could run code when it is
deserialised, and says which file and why in an :class:`~tclewm_rl.errors.UnsafeFileError`:

- :func:`load_torch`: ``torch.load(weights_only=True)`` (checkpoints).
- :func:`load_memmap`: a memory-mapped TensorDict folder (a dataset's storage, a token-cache entry)
  of tensors only. tensordict 0.15 unpickles a ``NonTensorData`` entry's ``other.pickle`` by default
  (with a FutureWarning); here every ``meta.json`` of the folder is checked first (only
  ``TensorDict`` nodes, no pickle file), and tensordict is then called with ``allow_pickle=False``.
- :func:`load_npz`: ``np.load(allow_pickle=False)`` of an ``.npz`` (evaluation init states).
- :func:`read_parquet`: a parquet table, only with a pyarrow that has CVE-2023-47248 fixed
  (>= 14.0.1; earlier releases unpickle a ``PyExtensionType`` column) (LeRobot datasets).
- :func:`torch_dtype`: a dtype named in a file (a manifest's schema, a cache entry's metadata)
  looked up among torch's dtypes, never with ``getattr(torch, name)``.
- :func:`inside`: a path that a record gives (a stage's ``outputs``), refused when it leads out of
  the folder the record belongs to.

What needs no helper: JSON (``json.loads``) builds dicts, lists, strings and numbers only. HDF5
(h5py), MCAP (its messages are JSON here), PNG/JPEG (OpenCV) and video (PyAV) decode to arrays and
strings. ``tests/test_safe_io.py`` scans the package's source and fails if any deserialising call
(``torch.load``, ``pickle``, ``np.load``, ``load_memmap``, a parquet read, ...) is made anywhere but
here.

This module sits below everything that reads files (checkpoints, data, trainers, collectors,
analysis, experiments): it imports torch, tensordict and numpy, nothing of the package but its errors.

Examples:
    >>> import tempfile, pathlib
    >>> from tensordict import NonTensorData, TensorDict
    >>> root = pathlib.Path(tempfile.mkdtemp())
    >>> _ = TensorDict({"x": torch.arange(3)}, batch_size=[3]).memmap(root / "ok")
    >>> load_memmap(root / "ok")["x"].tolist()
    [0, 1, 2]
    >>> _ = TensorDict({"x": NonTensorData({1, 2})}, batch_size=[]).memmap(root / "pickled")
    >>> try:
    ...     load_memmap(root / "pickled")
    ... except UnsafeFileError as e:
    ...     print(str(e).split(": ", 1)[1][:60])
    entry 'x' is a NonTensorData, not a tensor (a non-tensor ent
"""

from __future__ import annotations

import json
import os
import pickle
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from tclewm_rl.errors import UnreadableFileError, UnsafeFileError

__all__ = [
    "PYARROW_MIN",
    "UnreadableFileError",
    "UnsafeFileError",
    "inside",
    "load_memmap",
    "load_npz",
    "load_torch",
    "read_parquet",
    "torch_dtype",
]

# CVE-2023-47248: pyarrow 0.14.0 - 14.0.0 unpickle a PyExtensionType column of an IPC or parquet file.
PYARROW_MIN = (14, 0, 1)

_DTYPES = {
    str(d).removeprefix("torch."): d
    for d in (torch.bool, torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64, torch.uint16,
              torch.uint32, torch.uint64, torch.float16, torch.bfloat16, torch.float32, torch.float64,
              torch.complex64, torch.complex128)
}  # fmt: skip
_TD_TYPE = str(TensorDict)  # how tensordict's memmap() names the class in meta.json ("_type")
_TD_CLASS = "tensordict:TensorDict"  # and its class id ("_class", format version >= 1)


def _name(path: Path) -> str:
    return repr(str(path))


# ----------------------------------------------------------------------------------------------
# torch
# ----------------------------------------------------------------------------------------------
def load_torch(path: str | os.PathLike, *, map_location="cpu") -> Any:
    """``torch.load(path, weights_only=True)``: tensors and plain Python values only.

    Raises:
        UnsafeFileError: the file needs another Python object (a class, a function such as ``exec``)
            to load; ``weights_only`` refuses it before calling it, so none of the file's code runs.
            ``.wanted`` is the global it asked for (``"exec"``), or ``None``.
        UnreadableFileError: not a pickle at all (random bytes, another file type).
        Other exceptions of ``torch.load`` (a truncated zip, a missing file) pass through.
    """
    path = Path(path)
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        if not re.search(r"GLOBAL|add_safe_globals|Can only (build|create)", str(e)):
            raise UnreadableFileError(
                f"{_name(path)} could not be read (it is not a torch file); it may be truncated or of "
                "another kind"
            ) from None
        found = re.search(r"GLOBAL (\S+)", str(e))
        wanted = found.group(1) if found else None
        err = UnsafeFileError(
            f"{_name(path)} needs Python objects other than tensors and plain values to load"
            + (f" (it asks for {wanted})" if wanted else "")
            + ", which could run code, so it was not loaded"
        )
        err.wanted = wanted
        raise err from None


def torch_dtype(name: Any, where: str = "") -> torch.dtype:
    """The torch dtype a file names (``"float32"`` or ``"torch.float32"``).

    Examples:
        >>> torch_dtype("uint8"), torch_dtype("torch.float32")
        (torch.uint8, torch.float32)
        >>> try:
        ...     torch_dtype("load", "manifest.json schema 'action'")
        ... except UnreadableFileError as e:
        ...     print(str(e)[:60])
        manifest.json schema 'action': dtype 'load' is not a torch d
    """
    key = name.removeprefix("torch.") if isinstance(name, str) else None
    if key not in _DTYPES:
        raise UnreadableFileError(
            f"{where + ': ' if where else ''}dtype {name!r} is not a torch dtype (expected one of "
            f"{sorted(_DTYPES)}); the file is damaged or not written by tclewm-rl"
        )
    return _DTYPES[key]


# ----------------------------------------------------------------------------------------------
# Memory-mapped TensorDicts
# ----------------------------------------------------------------------------------------------
def _read_meta(path: Path) -> dict:
    try:
        meta = json.loads(path.read_bytes())
    except (OSError, ValueError) as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise UnreadableFileError(f"{_name(path)} is not readable JSON ({type(e).__name__}: {e})") from None
    if not isinstance(meta, dict):
        raise UnreadableFileError(f"{_name(path)} holds a {type(meta).__name__}, not a tensordict's metadata")
    return meta


def _check_memmap_tree(folder: Path, seen: set[str]) -> None:
    """Refuse, before anything is loaded, every node of a memmap folder that is not a TensorDict of
    tensors. tensordict keeps a nested entry in a direct child folder with its own ``meta.json``, and
    pickles only the non-tensor fields of tensorclasses (``NonTensorData``), so checking every node's
    class and the files beside it covers all that ``load_memmap`` would read."""
    real = os.path.realpath(folder)
    if real in seen:  # a symlink loop
        return
    seen.add(real)
    meta_path = folder / "meta.json"
    meta = _read_meta(meta_path)
    kind, cls = meta.get("_type"), meta.get("_class")
    if kind != _TD_TYPE or cls not in (None, _TD_CLASS):
        what = cls or re.sub(r"^<class '(.*)'>$", r"\1", str(kind))
        raise UnsafeFileError(
            f"{_name(meta_path)} describes a {what}, not a TensorDict of tensors; only tensors are "
            "read from this folder (other classes may be unpickled, which could run code), so it was not "
            "loaded"
        )
    for key, entry in meta.items():
        if isinstance(entry, dict) and "type" in entry and entry["type"] != "TensorDict":
            raise UnsafeFileError(
                f"{_name(meta_path)}: entry {key!r} is a {entry['type']}, not a tensor (a non-tensor entry "
                "may be unpickled, which could run code), so the folder was not loaded"
            )
    children = sorted(folder.iterdir())
    for p in children:
        if p.name.endswith((".pickle", ".pkl")):
            raise UnsafeFileError(
                f"{_name(p)} is a pickle (unpickling can run code); a folder of tensors holds none, so "
                f"{_name(folder)} was not loaded"
            )
    for p in children:
        if p.is_dir() and (p / "meta.json").is_file():
            _check_memmap_tree(p, seen)


def load_memmap(path: str | os.PathLike, *, mode: str | None = None) -> TensorDictBase:
    """``TensorDict.load_memmap(path, mode=mode)`` for a folder of tensors only.

    Every ``meta.json`` of the folder must describe a ``TensorDict`` and no pickle file may lie in
    it (checked before anything is read); tensordict then loads it with ``allow_pickle=False``.

    Raises:
        UnsafeFileError: a node is not a TensorDict (e.g. a ``NonTensorData`` entry), or a pickle
            file is present; nothing was unpickled.
        UnreadableFileError: no ``meta.json``, or one that is not JSON.
        Other exceptions of tensordict (a missing or truncated ``.memmap`` file) pass through.
    """
    path = Path(path)
    if not (path / "meta.json").is_file():
        raise UnreadableFileError(
            f"{_name(path)} is not a memory-mapped TensorDict folder ({_name(path / 'meta.json')} is missing)"
        )
    _check_memmap_tree(path, set())
    try:
        return TensorDict.load_memmap(path, mode=mode, allow_pickle=False)
    except RuntimeError as e:
        if "pickle" not in str(e).lower():
            raise
        msg = f"{_name(path)} holds pickled data (unpickling can run code); not loaded"
        raise UnsafeFileError(msg) from None


# ----------------------------------------------------------------------------------------------
# numpy, parquet
# ----------------------------------------------------------------------------------------------
def load_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` file, read with ``np.load(allow_pickle=False)``.

    Raises:
        UnsafeFileError: an array holds Python objects (it would be unpickled).
        UnreadableFileError: not an ``.npz`` archive.
        FileNotFoundError: no such file.

    Examples:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "a.npz"
        >>> np.savez(p, x=np.arange(3), names=np.array(["a", "b"]))
        >>> sorted(load_npz(p))
        ['names', 'x']
        >>> np.savez(p, x=np.array([{"a": 1}], dtype=object))
        >>> try:
        ...     load_npz(p)
        ... except UnsafeFileError as e:
        ...     print(str(e).split(": ", 1)[1][:52])
        array 'x' holds Python objects (dtype object), which
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{_name(path)} does not exist")
    try:
        f = np.load(path, allow_pickle=False)
    except ValueError as e:  # a bare .npy of objects is refused here
        if "allow_pickle" not in str(e):
            raise UnreadableFileError(f"{_name(path)} is not a numpy file ({e})") from None
        msg = f"{_name(path)} holds Python objects, which would be unpickled and could run code; not loaded"
        raise UnsafeFileError(msg) from None
    except (OSError, EOFError) as e:
        raise UnreadableFileError(f"{_name(path)} is not a numpy file ({type(e).__name__}: {e})") from None
    if not isinstance(f, np.lib.npyio.NpzFile):
        raise UnreadableFileError(f"{_name(path)} is a bare .npy array, not an .npz archive of named arrays")
    out = {}
    with f:
        for name in f.files:
            try:
                out[name] = f[name]
            except ValueError as e:
                if "allow_pickle" not in str(e):
                    raise UnreadableFileError(f"{_name(path)}: array {name!r} is unreadable ({e})") from None
                raise UnsafeFileError(
                    f"{_name(path)}: array {name!r} holds Python objects (dtype object), which would be "
                    "unpickled and could run code; not loaded"
                ) from None
    return out


def _version_tuple(version: str) -> tuple[int, ...]:
    return tuple(int(m) for m in re.findall(r"\d+", version)[:3])


def read_parquet(path: str | os.PathLike):
    """``pyarrow.parquet.read_table(path)``, with a pyarrow that never unpickles a column type.

    Raises:
        ImportError: pyarrow is missing, or older than :data:`PYARROW_MIN` (CVE-2023-47248), with the
            install command.
        Whatever pyarrow raises for a damaged file passes through.
    """
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as err:
        raise ImportError("reading parquet files needs pyarrow: pip install 'pyarrow>=14.0.1'") from err
    if _version_tuple(pa.__version__) < PYARROW_MIN:
        raise ImportError(
            f"pyarrow {pa.__version__} unpickles extension types found in parquet files (CVE-2023-47248), "
            f"so a crafted file could run code; upgrade it: pip install 'pyarrow>=14.0.1'"
        )
    return pq.read_table(str(path))


# ----------------------------------------------------------------------------------------------
# Paths from records
# ----------------------------------------------------------------------------------------------
_RECORD_HINT = (
    "a record may only point inside its own folder (it was edited or copied from elsewhere): delete the "
    "record to recompute it"
)


def inside(
    root: str | os.PathLike,
    rel: Any,
    *,
    what: str,
    hint: str = _RECORD_HINT,
    base: str | os.PathLike | None = None,
    absolute_ok: bool = False,
) -> Path:
    """``base / rel`` for a path that a record gives (``base`` defaults to ``root``), refused when it
    leads out of ``root``.

    ``rel`` must be a string; with ``absolute_ok`` it may be an absolute path inside ``root``, else it
    must be relative. The check is lexical (``..`` resolved, symbolic links not followed): a record
    names where to look, and a link inside ``root`` was put there by whoever owns the folder; what is
    read there still goes through this module's readers. ``what`` names the record and the field in
    the error (e.g. ``"stage record out/stages/collect-ab12/done.json: outputs.data"``), ``hint`` (what
    to do) ends it.

    Raises:
        UnsafeFileError: ``rel`` is not a string, is absolute (without ``absolute_ok``), or leads out
            of ``root``.

    Examples:
        >>> import tempfile
        >>> root = tempfile.mkdtemp()
        >>> inside(root, "data", what="done.json: outputs.data").name
        'data'
        >>> try:
        ...     inside(root, "/etc", what="done.json: outputs.data")
        ... except UnsafeFileError as e:
        ...     print(str(e)[:46])
        done.json: outputs.data is '/etc', which leads
    """
    root = Path(root)
    start = Path(base) if base is not None else root
    if not isinstance(rel, str) or not rel:
        raise UnsafeFileError(f"{what} is {rel!r}, not a path inside {str(root)!r}; {hint}")
    target = os.path.normpath(os.path.join(os.path.abspath(start), rel))
    top = os.path.normpath(os.path.abspath(root))
    if (os.path.isabs(rel) and not absolute_ok) or os.path.commonpath([top, target]) != top:
        raise UnsafeFileError(f"{what} is {rel!r}, which leads out of {str(root)!r}; {hint}")
    return Path(rel) if os.path.isabs(rel) else start / rel
