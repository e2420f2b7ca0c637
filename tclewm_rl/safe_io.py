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
- :func:`inside`: the one path rule (STYLE 20): a path that a file names (a stage's ``outputs``, a
  results file's stage folders, an archive's file names) is resolved with symbolic links followed and
  must lie inside the folder it belongs to; :func:`open_inside`, :func:`copy_inside` and
  :func:`write_inside` check it again at the moment of use (a descriptor walked from the folder,
  refusing a link at any component; a copy verified by the SHA-256 of what was copied).
- :func:`read_json` / :func:`parse_json`: every JSON the package reads, bounded in size and depth
  and checked against the shape the reader expects (:func:`check_shape`), with an error naming the
  file, the field and what was expected.
- :func:`check_hdf5`: an HDF5 file to import holds its own data: external links, external storage
  and virtual datasets are refused by name.

What needs no other helper: JSON builds dicts, lists, strings and numbers only (bounded here, not
made safe). HDF5 (h5py), MCAP (its messages are JSON here), PNG/JPEG (OpenCV) and video (PyAV)
decode to arrays and strings. ``tests/test_safe_io.py`` scans the package's source and fails if any
deserialising call (``torch.load``, ``pickle``, ``np.load``, ``load_memmap``, a parquet read, ...) is
made anywhere but here.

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

import errno
import hashlib
import json
import os
import pickle
import re
import stat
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
    "Each",
    "MAX_JSON_BYTES",
    "MAX_JSON_DEPTH",
    "check_hdf5",
    "check_inside",
    "check_shape",
    "copy_inside",
    "inside",
    "load_memmap",
    "load_npz",
    "load_torch",
    "open_inside",
    "parse_json",
    "read_json",
    "read_parquet",
    "sha256_file",
    "torch_dtype",
    "write_inside",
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
        value = torch.load(path, map_location=map_location, weights_only=True)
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
    except RecursionError:
        raise UnreadableFileError(f"{_name(path)} nests too deep to be read; not a checkpoint") from None
    if _depth(value) > MAX_JSON_DEPTH:  # plain values nested deeper than any checkpoint holds
        raise UnreadableFileError(
            f"{_name(path)} nests deeper than {MAX_JSON_DEPTH} levels; it is damaged or not a checkpoint"
        )
    return value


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
    if not path.is_file():
        raise UnreadableFileError(f"{_name(path)} is missing or not a file (a tensordict's metadata)")
    return read_json(path, shape=dict, what="tensordict metadata", max_bytes=16 * 2**20)


def _check_memmap_tree(folder: Path, seen: set[str], top: Path | None = None) -> None:
    """Refuse, before anything is loaded, every node of a memmap folder that is not a TensorDict of
    tensors. tensordict keeps a nested entry in a direct child folder with its own ``meta.json``, and
    pickles only the non-tensor fields of tensorclasses (``NonTensorData``), so checking every node's
    class and the files beside it covers all that ``load_memmap`` would read."""
    top = folder if top is None else top
    real = os.path.realpath(folder)
    if real in seen:  # a symlink loop
        return
    seen.add(real)
    meta_path = folder / "meta.json"
    meta = _read_meta(meta_path)
    kind, cls = meta.get("_type"), meta.get("_class")
    if kind != _TD_TYPE or cls not in (None, _TD_CLASS):
        # the class that is wrong: a foreign ``_class``, else the ``_type`` (a NonTensorStack's
        # ``_type`` beside a TensorDict ``_class`` is named as the NonTensorStack it is)
        what = cls if cls not in (None, _TD_CLASS) else re.sub(r"^<class '(.*)'>$", r"\1", str(kind))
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
        if p.is_symlink() and not _within(os.path.realpath(top), os.path.realpath(p)):
            raise UnsafeFileError(
                f"{_name(p)} is a symbolic link to {os.path.realpath(p)!r}, outside {_name(top)}; a folder "
                "of tensors holds its own files (a link out could be read or written through), so it was "
                "not loaded"
            )
        if p.name.endswith((".pickle", ".pkl")):
            raise UnsafeFileError(
                f"{_name(p)} is a pickle (unpickling can run code); a folder of tensors holds none, so "
                f"{_name(folder)} was not loaded"
            )
    for p in children:
        if p.is_dir() and (p / "meta.json").is_file():
            _check_memmap_tree(p, seen, top)


def load_memmap(path: str | os.PathLike, *, mode: str | None = "r") -> TensorDictBase:
    """``TensorDict.load_memmap(path, mode=mode)`` for a folder of tensors only.

    Every ``meta.json`` of the folder must describe a ``TensorDict``, no pickle file may lie in it
    and no symbolic link in it may lead out of it (checked before anything is read); tensordict then
    loads it with ``allow_pickle=False``, and every file it mapped is checked again to lie inside
    the folder. ``mode="r"`` (the default) maps the files copy-on-write: whatever a reader writes
    into the tensors never reaches the files; ``mode=None`` maps them writable (a collection that
    appends).

    Raises:
        UnsafeFileError: a node is not a TensorDict (e.g. a ``NonTensorData`` entry), a pickle file
            is present, or a file lies outside the folder; nothing was unpickled.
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
        td = TensorDict.load_memmap(path, mode=mode, allow_pickle=False)
    except RuntimeError as e:
        if "pickle" not in str(e).lower():
            raise
        msg = f"{_name(path)} holds pickled data (unpickling can run code); not loaded"
        raise UnsafeFileError(msg) from None
    for key, leaf in td.items(include_nested=True, leaves_only=True):  # what was mapped, checked again
        name = getattr(leaf, "filename", None)
        if name is not None:
            check_inside(path, name, what=f"{_name(path)}: the file of entry {key!r}", hint=_MEMMAP_HINT)
    return td


_MEMMAP_HINT = (
    "a folder of tensors holds its own files; re-create it rather than read one whose links lead out"
)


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
    must be relative. The rule (STYLE 20, tarfile's ``data`` filter): the path is resolved with every
    symbolic link followed, and must lie inside ``root`` (itself resolved) for every component, so
    neither ``..`` nor a link anywhere on the way (``sub/x.json`` where ``sub`` links out) leads out.
    This is the check before use; the readers below (:func:`open_inside`, :func:`copy_inside`) check
    again at the moment of use, so a path swapped for a link in between is refused too. ``what``
    names the record and the field in the error (e.g. ``"stage record out/stages/collect-ab12/done.json:
    outputs.data"``), ``hint`` (what to do) ends it.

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
    if not isinstance(rel, str) or not rel or "\x00" in rel:
        raise UnsafeFileError(f"{what} is {rel!r}, not a path inside {str(root)!r}; {hint}")
    target = os.path.normpath(os.path.join(os.path.abspath(start), rel))
    top = os.path.normpath(os.path.abspath(root))
    if (os.path.isabs(rel) and not absolute_ok) or not _within(top, target):
        raise UnsafeFileError(f"{what} is {rel!r}, which leads out of {str(root)!r}; {hint}")
    if not _within(os.path.realpath(top), os.path.realpath(target)):
        raise UnsafeFileError(
            f"{what} is {rel!r}, which leads out of {str(root)!r} through a symbolic link "
            f"(it resolves to {os.path.realpath(target)!r}); {hint}"
        )
    return Path(rel) if os.path.isabs(rel) else start / rel


def _within(top: str, target: str) -> bool:
    return os.path.commonpath([top, target]) == top


def check_inside(
    root: str | os.PathLike, path: str | os.PathLike, *, what: str, hint: str = _RECORD_HINT
) -> Path:
    """``path`` itself (absolute, or relative to the working directory), refused unless it resolves,
    symbolic links followed, inside ``root``: the rule of :func:`inside` for a path that the program
    built (``root / name``) rather than one a record gave."""
    path = Path(path)
    rel = os.path.relpath(os.path.abspath(path), os.path.abspath(root))
    inside(root, rel, what=what, hint=hint)
    return path


def _parts_below(
    root: str | os.PathLike, path: str | os.PathLike, what: str, hint: str
) -> tuple[str, list[str]]:
    """The resolved ``root`` and the components of resolved ``path`` below it (the rule checked)."""
    check_inside(root, path, what=what, hint=hint)
    top, real = os.path.realpath(root), os.path.realpath(path)
    rel = os.path.relpath(real, top)
    return top, [] if rel == "." else rel.split(os.sep)


def _unsafe_change(e: OSError, top: str, parts: list[str], what: str, hint: str) -> Exception:
    if e.errno in (errno.ELOOP, errno.ENOTDIR, errno.EMLINK):
        return UnsafeFileError(
            f"{what}: {os.path.join(top, *parts)!r} became a symbolic link or changed while it was being "
            f"opened, so it was not used; {hint}"
        )
    return e


def _dir_below(top: str, parts: list[str], what: str, hint: str, *, make_dirs: bool = False) -> int:
    """A descriptor of folder ``top/parts...``, walked one component at a time with ``O_NOFOLLOW``: a
    component that became a symbolic link since the check (a swap racing the reader) is refused."""
    flags = os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | getattr(os, "O_NOFOLLOW", 0)
    fd = os.open(top, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        for part in parts:
            if make_dirs:
                try:
                    os.mkdir(part, dir_fd=fd)
                except FileExistsError:
                    pass
            nxt = os.open(part, flags, dir_fd=fd)
            os.close(fd)
            fd = nxt
    except OSError as e:
        os.close(fd)
        raise _unsafe_change(e, top, parts, what, hint) from None
    return fd


def _open_below(
    top: str, parts: list[str], flags: int, what: str, hint: str, *, make_dirs: bool = False
) -> int:
    """A descriptor of file ``top/parts...`` (:func:`_dir_below` for its folders, no link at its name)."""
    if not parts:
        raise UnreadableFileError(f"{what}: {top!r} is a folder, not a file")
    dfd = _dir_below(top, parts[:-1], what, hint, make_dirs=make_dirs)
    try:
        return os.open(parts[-1], flags | getattr(os, "O_NOFOLLOW", 0), 0o644, dir_fd=dfd)
    except OSError as e:
        raise _unsafe_change(e, top, parts, what, hint) from None
    finally:
        os.close(dfd)


def open_inside(
    root: str | os.PathLike,
    path: str | os.PathLike,
    *,
    what: str,
    hint: str = _RECORD_HINT,
    max_bytes: int | None = None,
) -> bytes:
    """The bytes of file ``path``, read only if it lies inside ``root`` (:func:`inside`'s rule), checked
    again at the moment of use: the file is opened through a descriptor walked from ``root`` one
    component at a time, refusing a symbolic link on the way, so nothing swapped in after the check
    is read. ``max_bytes``: a larger file is refused (:class:`UnreadableFileError`)."""
    top, parts = _parts_below(root, path, what, hint)
    fd = _open_below(top, parts, os.O_RDONLY, what, hint)
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
            raise UnreadableFileError(f"{what}: {str(path)!r} is not a regular file")
        if max_bytes is None:
            return f.read()
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise UnreadableFileError(
            f"{what}: {str(path)!r} is larger than {max_bytes} bytes; it is not such a file"
        )
    return data


def write_inside(
    root: str | os.PathLike, rel: Any, data: bytes, *, what: str, hint: str = _RECORD_HINT
) -> Path:
    """Write ``data`` to ``root / rel`` (``rel`` a relative path that must stay inside ``root``, links
    followed), creating its folders, through a descriptor walked from ``root`` without following a
    link at any component; the file is written to a temporary name and moved into place."""
    target = inside(root, rel, what=what, hint=hint)
    Path(root).mkdir(parents=True, exist_ok=True)
    top = os.path.realpath(root)
    parts = os.path.normpath(str(rel)).split(os.sep)
    tmp = [*parts[:-1], f".{parts[-1]}.{os.getpid()}.tmp"]
    fd = _open_below(top, tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, what, hint, make_dirs=True)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    dfd = _dir_below(top, parts[:-1], what, hint)
    try:
        os.replace(tmp[-1], parts[-1], src_dir_fd=dfd, dst_dir_fd=dfd)
    finally:
        os.close(dfd)
    return target


def copy_inside(
    src_root: str | os.PathLike,
    src: str | os.PathLike,
    dst: str | os.PathLike,
    *,
    what: str,
    sha256: str | None = None,
    hint: str = _RECORD_HINT,
) -> str:
    """Copy file ``src`` (inside ``src_root``, :func:`open_inside`'s rule at the moment of use) to
    ``dst`` atomically, and return the SHA-256 of *what was copied* (the bytes written, read back
    from the copy). With ``sha256`` the copy must match it, else it is removed and
    :class:`UnreadableFileError` raised: a file changed between a check of its digest and the copy
    is never put in place under a digest it no longer has."""
    data = open_inside(src_root, src, what=what, hint=hint)
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.copy.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        with open(tmp, "rb") as f:
            digest = hashlib.sha256(f.read()).hexdigest()
        if sha256 is not None and digest != sha256:
            raise UnreadableFileError(
                f"{what}: the copy of {str(src)!r} has SHA-256 {digest[:12]}…, not {str(sha256)[:12]}… "
                "(the file changed while it was copied, or is damaged); nothing was put in its place"
            )
        os.replace(tmp, dst)
    finally:
        if tmp.exists():
            tmp.unlink()
    return digest


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ----------------------------------------------------------------------------------------------
# JSON: one reader, bounded, of the shape it expects
# ----------------------------------------------------------------------------------------------
MAX_JSON_BYTES = 256 * 2**20  # a records file of many pairs stays far below; a larger one is not ours
MAX_JSON_DEPTH = 64  # every file the package writes nests under 10 levels


class Each:
    """A shape for :func:`check_shape`: a JSON object of any keys whose every value has shape ``of``."""

    def __init__(self, of: Any):
        self.of = of


def _depth(value: Any) -> int:
    """The nesting depth of a parsed JSON value, without recursion (1 for a flat list or object)."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, (dict, list, tuple)):
            deepest = max(deepest, d)
            if d > MAX_JSON_DEPTH:
                return d
            stack.extend((x, d + 1) for x in (v.values() if isinstance(v, dict) else v))
    return deepest


def _describe(shape: Any) -> str:
    if isinstance(shape, type):
        return {dict: "an object", list: "a list", str: "a string", int: "an integer", float: "a number",
                bool: "true or false", type(None): "null"}.get(shape, shape.__name__)  # fmt: skip
    if isinstance(shape, tuple):
        return " or ".join(_describe(s) for s in shape)
    if isinstance(shape, dict):
        return "an object with " + ", ".join(repr(k.rstrip("?")) for k in shape)
    if isinstance(shape, list):
        return f"a list of {_describe(shape[0])}" if shape else "a list"
    if isinstance(shape, Each):
        return f"an object of {_describe(shape.of)}"
    return repr(shape)


def _matches_type(value: Any, shape: type | tuple) -> bool:
    kinds = shape if isinstance(shape, tuple) else (shape,)
    if isinstance(value, bool):  # a bool is an int to isinstance; never so in a file
        return bool in kinds
    if float in kinds and isinstance(value, int):
        return True
    return isinstance(value, tuple(k for k in kinds if isinstance(k, type)))


def check_shape(value: Any, shape: Any, where: str, field: str = "") -> Any:
    """``value`` itself, once it has ``shape``; else :class:`UnreadableFileError` naming ``where`` (the
    file), the field and what was expected.

    A shape is a type or tuple of types (``int`` does not accept a bool, ``float`` accepts an int) or
    of shapes (any of them), a
    dict ``{field: shape}`` (an object holding those fields; a field ending in ``?`` may be missing;
    other fields are allowed), a list ``[shape]`` (a list of such items), :class:`Each` (an object of
    any keys) or ``None`` (anything).

    Examples:
        >>> check_shape({"episodes": [{"length": 3}]}, {"episodes": [{"length": int}]}, "m.json")
        {'episodes': [{'length': 3}]}
        >>> try:
        ...     check_shape({"capacity": "9"}, {"capacity": int}, "m.json")
        ... except UnreadableFileError as e:
        ...     print(e)
        m.json: field 'capacity' is '9' (a str), expected an integer; the file is damaged or not of this kind
    """
    name = field or "the top level"
    if shape is None:
        return value
    bad = None
    if isinstance(shape, tuple) and not all(isinstance(k, type) for k in shape):  # any of these shapes
        for option in shape:
            try:
                return check_shape(value, option, where, field)
            except UnreadableFileError:
                continue
        bad = _describe(shape)
    elif isinstance(shape, (type, tuple)):
        if not _matches_type(value, shape):
            bad = _describe(shape)
    elif isinstance(shape, dict):
        if not isinstance(value, dict):
            bad = _describe(shape)
        else:
            for key, sub in shape.items():
                optional = key.endswith("?")
                key = key.rstrip("?")
                if key not in value:
                    if not optional:
                        raise UnreadableFileError(
                            f"{where}: field {_join(field, key)!r} is missing ({_describe(shape)} was "
                            "expected); the file is damaged or not of this kind"
                        )
                    continue
                check_shape(value[key], sub, where, _join(field, key))
    elif isinstance(shape, list):
        if not isinstance(value, list):
            bad = _describe(shape)
        elif shape:
            for i, item in enumerate(value):
                check_shape(item, shape[0], where, f"{field}[{i}]")
    elif isinstance(shape, Each):
        if not isinstance(value, dict):
            bad = _describe(shape)
        else:
            for key, item in value.items():
                check_shape(item, shape.of, where, _join(field, key))
    if bad is not None:
        shown = repr(value)
        shown = shown if len(shown) <= 60 else shown[:57] + "..."
        raise UnreadableFileError(
            f"{where}: {'field ' + repr(field) if field else name} is {shown} (a {type(value).__name__}), "
            f"expected {bad}; the file is damaged or not of this kind"
        )
    return value


def _join(field: str, key: Any) -> str:
    return f"{field}.{key}" if field else str(key)


def parse_json(
    text: str | bytes, *, where: str, shape: Any = None, max_depth: int = MAX_JSON_DEPTH, hint: str = ""
) -> Any:
    """``json.loads(text)`` of a value that must nest at most ``max_depth`` deep and have ``shape``
    (:func:`check_shape`); every failure is an :class:`UnreadableFileError` naming ``where``."""
    tail = f"; {hint}" if hint else ""
    try:
        value = json.loads(text)
    except RecursionError:
        raise UnreadableFileError(
            f"{where} nests deeper than {max_depth} levels; it is not such a file{tail}"
        ) from None
    except ValueError as e:  # JSONDecodeError, UnicodeDecodeError
        raise UnreadableFileError(
            f"{where} is not readable JSON (not valid JSON: {type(e).__name__}: {e}){tail}"
        ) from None
    if _depth(value) > max_depth:
        raise UnreadableFileError(
            f"{where} nests deeper than {max_depth} levels; it is not such a file{tail}"
        )
    try:
        return check_shape(value, shape, where)
    except UnreadableFileError as e:
        raise UnreadableFileError(f"{e}{tail}") from None


def read_json(
    path: str | os.PathLike,
    *,
    shape: Any = None,
    what: str = "",
    root: str | os.PathLike | None = None,
    max_bytes: int = MAX_JSON_BYTES,
    max_depth: int = MAX_JSON_DEPTH,
    hint: str = "",
) -> Any:
    """The JSON value of file ``path``, bounded in size (``max_bytes``) and depth (``max_depth``), of
    the ``shape`` it must have (:func:`check_shape`). With ``root``, the file must lie inside it
    (:func:`open_inside`: links followed, checked again as it is opened).

    Raises:
        FileNotFoundError: no such file.
        UnreadableFileError: too large, too deep, not JSON, or not of ``shape``; the message names
            the file (``what`` before it), the field and what was expected.
        UnsafeFileError: with ``root``, the path leads out of it.
    """
    path = Path(path)
    where = f"{what} {str(path)!r}" if what else repr(str(path))
    if root is not None:
        data = open_inside(root, path, what=where, max_bytes=max_bytes)
    else:
        try:
            with open(path, "rb") as f:
                data = f.read(max_bytes + 1)
        except IsADirectoryError:
            raise UnreadableFileError(f"{where} is a folder, not a JSON file") from None
        if len(data) > max_bytes:
            raise UnreadableFileError(f"{where} is larger than {max_bytes} bytes; it is not such a file")
    return parse_json(data, where=where, shape=shape, max_depth=max_depth, hint=hint)


# ----------------------------------------------------------------------------------------------
# HDF5
# ----------------------------------------------------------------------------------------------
MAX_HDF5_OBJECTS = 1_000_000


def check_hdf5(f: Any, where: str) -> None:
    """Refuse an open ``h5py.File`` whose data could come from outside it: an external link (to
    another file's object), a dataset with external storage (its bytes in raw files beside it) or a
    virtual dataset (its bytes mapped from other files). Each is refused by the dataset's name,
    before any of it is read; soft links stay inside the file and are allowed."""
    import h5py

    stack, seen, count = [("", f)], set(), 0
    while stack:
        prefix, group = stack.pop()
        for name in group:
            path = f"{prefix}/{name}"
            count += 1
            if count > MAX_HDF5_OBJECTS:
                raise UnreadableFileError(f"{where} holds more than {MAX_HDF5_OBJECTS} objects; not read")
            link = group.get(name, getlink=True)
            if isinstance(link, h5py.ExternalLink):
                raise UnsafeFileError(
                    f"{where}: {path!r} is an external link (to {link.filename!r}:{link.path!r}); a file "
                    "to import holds its own data, so nothing was read from it"
                )
            if isinstance(link, h5py.SoftLink):
                continue  # its target lies in this file and is visited by its own name
            obj = group.get(name)
            if isinstance(obj, h5py.Group):
                addr = h5py.h5o.get_info(obj.id).addr  # a group hard-linked twice (or a loop): once
                if addr not in seen:
                    seen.add(addr)
                    stack.append((path, obj))
            elif isinstance(obj, h5py.Dataset):
                if obj.is_virtual:
                    raise UnsafeFileError(
                        f"{where}: dataset {path!r} is a virtual dataset (its data mapped from other files); "
                        "a file to import holds its own data, so nothing was read from it"
                    )
                if obj.id.get_create_plist().get_external_count() > 0:
                    raise UnsafeFileError(
                        f"{where}: dataset {path!r} keeps its data in external files "
                        f"({obj.id.get_create_plist().get_external(0)[0]!r}, ...); a file to import holds "
                        "its own data, so nothing was read from it"
                    )
