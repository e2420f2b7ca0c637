"""On-disk cache of frozen-encoder outputs, so BC training does not re-run the encoder every step.

An entry is keyed by a dict of identifying parts — typically the dataset (path + manifest hash) and
the encoder checkpoint hash — and holds a memory-mapped tensor (or a TensorDict of them). Changing
any part gives a different key: the old entry of the same ``name`` is evicted and the value is
recomputed. Writes are atomic (a temporary folder renamed into place), so a crash mid-write never
leaves an entry that looks valid.

An entry is read through :func:`tclewm_rl.safe_io.load_memmap`: tensors only. A crafted entry (e.g. a
pickled ``NonTensorData`` in its ``data`` folder) is never unpickled: it is discarded with a warning
and recomputed.

Several processes may share one cache (two comparisons, the ranks of a data-parallel run). Reading an
entry, and publishing one together with evicting the other entries of its ``name`` and reading it back,
happen under one lock per ``name`` (``fcntl.flock`` on ``<cache_dir>/.lock-<name>``), so a miss in one
process never deletes an entry that another has just written before that one has read it back. Once
read, an entry's tensors are memory-mapped: a later eviction unlinks the files but the mapping stays
valid (POSIX), so the reader is unaffected. The encoding itself runs outside the lock.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import MemoryMappedTensor, TensorDictBase

from tclewm_rl.checkpoints import file_digest  # moved below the trainers; re-exported here
from tclewm_rl.errors import UnsafeFileError
from tclewm_rl.safe_io import load_memmap, read_json, torch_dtype

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: no advisory locks (share a cache with one process only)
    fcntl = None

log = logging.getLogger(__name__)

__all__ = ["TokenCache", "encode_frames", "file_digest", "key_digest"]

_META = "meta.json"
_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


def key_digest(key_parts: Mapping[str, Any]) -> str:
    """SHA-256 of the canonical JSON of ``key_parts`` (sorted keys; values must be JSON-able:
    str, int, float, bool, None, lists/dicts of those).

    Examples:
        >>> key_digest({"a": 1, "b": "x"}) == key_digest({"b": "x", "a": 1})
        True
    """
    if not isinstance(key_parts, Mapping) or not key_parts:
        raise ValueError(f"key_parts must be a non-empty mapping, got {key_parts!r}")
    try:
        blob = json.dumps(dict(key_parts), sort_keys=True, separators=(",", ":"))
    except TypeError as e:
        raise TypeError(
            f"key_parts values must be JSON-serialisable (hash tensors/files first, e.g. file_digest): {e}"
        ) from e
    return hashlib.sha256(blob.encode()).hexdigest()


class TokenCache:
    """A folder of cached tensors, each keyed by identifying parts.

    Layout: ``<cache_dir>/<name>-<digest[:16]>/`` with ``meta.json`` (the key parts, shapes and
    dtypes) and the memmapped data (``data.memmap`` for a tensor, a TensorDict memmap folder for a
    TensorDict). ``get_or_compute`` returns memory-mapped data: pages are read lazily, so indexing a
    batch of frames out of a large cache is cheap.

    Args:
        cache_dir: root folder (created if needed).

    Examples:
        >>> import tempfile
        >>> cache = TokenCache(tempfile.mkdtemp())
        >>> calls = []
        >>> def compute():
        ...     calls.append(1)
        ...     return torch.arange(6.0).reshape(3, 2)
        >>> parts = {"dataset": "/data/spatial", "manifest": "ab12", "encoder": "cd34"}
        >>> a = cache.get_or_compute(parts, compute, name="spatial")
        >>> b = cache.get_or_compute(parts, compute, name="spatial")  # hit: not recomputed
        >>> len(calls), torch.equal(a, b)
        (1, True)
        >>> _ = cache.get_or_compute({**parts, "encoder": "ef56"}, compute, name="spatial")  # new encoder
        >>> len(calls), len(cache.entries("spatial"))  # recomputed; the stale entry was evicted
        (2, 1)
    """

    def __init__(self, cache_dir: str | os.PathLike):
        self.cache_dir = Path(cache_dir)
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        self.hits = 0
        self.misses = 0

    # -- paths -------------------------------------------------------------------------------
    def entry_dir(self, key_parts: Mapping[str, Any], *, name: str = "tokens") -> Path:
        if not _NAME_RE.match(name):
            raise ValueError(f"{name=} must match {_NAME_RE.pattern} (it becomes a folder name)")
        return self.cache_dir / f"{name}-{key_digest(key_parts)[:16]}"

    def entries(self, name: str | None = None) -> list[Path]:
        """Complete entries (those with a ``meta.json``), optionally only those of ``name``."""
        out = []
        for d in sorted(self.cache_dir.iterdir()):
            if not d.is_dir() or d.name.startswith(".") or not (d / _META).is_file():
                continue
            if name is None or d.name.rsplit("-", 1)[0] == name:
                out.append(d)
        return out

    @contextlib.contextmanager
    def _locked(self, name: str) -> Iterator[None]:
        """Hold the lock of ``name`` across processes (not re-entrant: never nest two)."""
        if fcntl is None:  # pragma: no cover
            yield
            return
        with open(self.cache_dir / f".lock-{name}", "a") as f:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    # -- lookups -----------------------------------------------------------------------------
    def get(
        self, key_parts: Mapping[str, Any], *, name: str = "tokens"
    ) -> torch.Tensor | TensorDictBase | None:
        """The cached value, or ``None`` when absent, unreadable or unsafe (then it is removed)."""
        d = self.entry_dir(key_parts, name=name)
        with self._locked(name):
            return self._read(d, key_parts)

    def _read(self, d: Path, key_parts: Mapping[str, Any]) -> torch.Tensor | TensorDictBase | None:
        meta_path = d / _META
        if not meta_path.is_file():
            return None
        try:
            meta = read_json(meta_path, shape={"kind": str}, what="token cache entry")
            if meta.get("key_parts") != json.loads(json.dumps(dict(key_parts))):
                raise ValueError("key parts differ (digest prefix collision)")
            if meta["kind"] == "tensor":
                value = MemoryMappedTensor.from_filename(
                    d / "data.memmap",
                    dtype=torch_dtype(meta["dtype"], str(meta_path)),
                    shape=torch.Size(meta["shape"]),
                    mode="r",  # copy-on-write: in-place edits by a caller never reach the cache file
                )
            else:
                value = load_memmap(d / "data", mode="r")  # tensors only: a pickle is refused unread
        except UnsafeFileError as e:
            log.warning("token cache entry %s is refused (%s); discarding it and recomputing", d, e)
            shutil.rmtree(d, ignore_errors=True)
            return None
        except Exception as e:  # noqa: BLE001 - a broken entry is a miss, not a crash
            log.warning("token cache entry %s is unreadable (%s: %s); recomputing", d, type(e).__name__, e)
            shutil.rmtree(d, ignore_errors=True)
            return None
        return value

    def get_or_compute(
        self,
        key_parts: Mapping[str, Any],
        compute_fn: Callable[[], torch.Tensor | TensorDictBase],
        *,
        name: str = "tokens",
        evict_stale: bool = True,
    ) -> torch.Tensor | TensorDictBase:
        """Return the entry for ``key_parts``; on a miss call ``compute_fn()`` (a tensor or a
        TensorDict), store it and return the stored (memory-mapped) copy.

        ``name`` groups the versions of one cache (e.g. one per dataset): on a miss, with
        ``evict_stale`` (default), other entries of the same ``name`` — made with an older
        dataset or encoder, or by another process with another encoder — are deleted. Another
        process that is reading one of them either has it mapped already (unaffected) or reads it
        after the eviction (a miss: it recomputes); see the module's docstring.
        """
        d = self.entry_dir(key_parts, name=name)
        value = self.get(key_parts, name=name)
        if value is not None:
            self.hits += 1
            log.info("token cache hit: %s", d.name)
            return value
        self.misses += 1
        t0 = time.perf_counter()
        result = compute_fn()  # outside the lock: other processes keep reading meanwhile
        if not isinstance(result, (torch.Tensor, TensorDictBase)):
            raise TypeError(f"compute_fn must return a Tensor or a TensorDict, got {type(result).__name__}")
        tmp = self._stage(d, key_parts, result)  # the files, outside the lock too
        try:
            with self._locked(name):  # publish, evict and read back as one step
                self._publish(tmp, d)
                log.info("token cache miss: computed %s in %.1fs", d.name, time.perf_counter() - t0)
                if evict_stale:
                    for other in self.entries(name):
                        if other != d:
                            log.info("token cache: evicting stale entry %s", other.name)
                            shutil.rmtree(other, ignore_errors=True)
                value = self._read(d, key_parts)
        finally:
            with contextlib.suppress(FileNotFoundError):
                shutil.rmtree(tmp)
        if value is None:  # pragma: no cover - only if the file system lost the write
            raise RuntimeError(f"token cache entry {d} could not be read back after writing")
        return value

    def invalidate(self, key_parts: Mapping[str, Any] | None = None, *, name: str | None = None) -> int:
        """Delete the entry of ``key_parts`` (with ``name``, default ``"tokens"``), or every entry of
        ``name``, or everything (both ``None``). Returns the number of entries removed."""
        if key_parts is not None:
            targets = [self.entry_dir(key_parts, name=name or "tokens")]
        else:
            targets = self.entries(name)
        n = 0
        for d in targets:
            with self._locked(d.name.rsplit("-", 1)[0]):
                if d.exists():
                    shutil.rmtree(d, ignore_errors=True)
                    n += 1
        return n

    # -- writing -----------------------------------------------------------------------------
    def _stage(self, d: Path, key_parts: Mapping[str, Any], value: torch.Tensor | TensorDictBase) -> Path:
        """Write an entry into a temporary folder of the cache (``meta.json`` last) and return it."""
        tmp = Path(tempfile.mkdtemp(prefix=f".{d.name}.", dir=self.cache_dir))
        try:
            if isinstance(value, torch.Tensor):
                value = value.detach().cpu().contiguous()
                MemoryMappedTensor.from_tensor(value, filename=tmp / "data.memmap")
                meta = {
                    "kind": "tensor",
                    "dtype": str(value.dtype).removeprefix("torch."),
                    "shape": list(value.shape),
                }
            else:
                value.detach().cpu().memmap(tmp / "data")
                meta = {
                    "kind": "tensordict",
                    "batch_size": list(value.batch_size),
                    "entries": {
                        str(k): [str(v.dtype).removeprefix("torch."), list(v.shape)]
                        for k, v in value.items(True, True)
                    },
                }
            meta["key_parts"] = dict(key_parts)
            meta["created"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
            # meta.json last: an entry without it is incomplete and ignored.
            with open(tmp / _META, "w") as f:
                json.dump(meta, f, indent=1, sort_keys=True)
                f.flush()
                os.fsync(f.fileno())
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return tmp

    @staticmethod
    def _publish(tmp: Path, d: Path) -> None:
        """Rename the staged entry ``tmp`` into place (under the name's lock)."""
        if d.exists():  # a broken or concurrent entry: replace it
            shutil.rmtree(d, ignore_errors=True)
        try:
            os.replace(tmp, d)
        except OSError:
            # Another process (e.g. another rank) published the same entry first: keep theirs.
            if not (d / _META).is_file():
                raise


def encode_frames(
    encode_fn: Callable[[Mapping[str, torch.Tensor]], torch.Tensor],
    pixels: Mapping[str, torch.Tensor] | TensorDictBase,
    *,
    batch_size: int = 256,
    device: str | torch.device = "cpu",
    out_dtype: torch.dtype = torch.float32,
    progress: bool = True,
) -> torch.Tensor:
    """Run ``encode_fn`` over every frame in batches: the usual ``compute_fn`` of a token cache.

    Args:
        encode_fn: ``{camera: uint8 [n, 3, H, W]} -> tokens [n, ...]``, e.g.
            ``FlowMatchingPolicy.encode_pixels`` (frozen encoder + pooling, no gradients).
        pixels: ``{camera: [N, 3, H, W]}`` for all N frames (memory-mapped storage is fine: only one
            batch is read at a time), e.g. the ``("pixels",)`` sub-TensorDict of a replay-buffer
            storage.

    Keyword Args:
        batch_size: frames per call; device: where ``encode_fn`` runs; out_dtype: dtype of the
        result (``torch.float16`` halves the cache size); progress: show a tqdm bar.

    Returns:
        ``[N, ...]`` on the CPU.

    Examples:
        >>> pix = {"agentview": torch.zeros(5, 3, 4, 4, dtype=torch.uint8)}
        >>> mean_rgb = lambda p: p["agentview"].float().mean((-1, -2))  # a toy "encoder": [n, 3]
        >>> encode_frames(mean_rgb, pix, batch_size=2, progress=False).shape
        torch.Size([5, 3])
    """
    if batch_size < 1:
        raise ValueError(f"{batch_size=} must be >= 1")
    cams = list(pixels.keys())
    if not cams:
        raise ValueError("pixels is empty; expected {camera: [N, 3, H, W]}")
    n = pixels[cams[0]].shape[0]
    if any(pixels[c].shape[0] != n for c in cams):
        raise ValueError(f"cameras have different frame counts: { {c: pixels[c].shape[0] for c in cams} }")
    from tclewm_rl.progress import progress_bar

    out = []
    # the bar counts frames (it said "frames" and counted batches)
    with (
        torch.no_grad(),
        progress_bar(total=n, desc="encoding frames", unit="frame", disable=not progress) as bar,
    ):
        for start in range(0, n, batch_size):
            chunk = {c: torch.as_tensor(pixels[c][start : start + batch_size]).to(device) for c in cams}
            out.append(encode_fn(chunk).to("cpu", out_dtype))
            bar.update(min(batch_size, n - start))
    if not out:
        raise ValueError("pixels holds 0 frames; nothing to encode")
    return torch.cat(out)
