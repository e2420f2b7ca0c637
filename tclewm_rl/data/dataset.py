"""Demonstration datasets on disk: a TensorDictReplayBuffer over LazyMemmapStorage plus a JSON manifest.

Layout of a dataset directory ``DIR``::

    DIR/manifest.json      what is in the storage (the source of truth, committed atomically)
    DIR/storage/           LazyMemmapStorage scratch dir: one memory-mapped file per key + meta.json

The storage holds frames (one row per control step) of complete episodes, back to back, episode
``e`` occupying rows ``offsets[e] : offsets[e] + lengths[e]``. The manifest lists the episodes
(lengths, task ids, per-key CRC32s), the key schema, the env config, the collection record, the
package versions, a deterministic train/val split by episode and normalization statistics
computed from the training split.

Crash safety: rows are written to the memory map first, flushed (``fsync``), and only then the
manifest is replaced (write to a temp file + ``os.replace``, which is atomic on POSIX). A process
killed at any point leaves a manifest that describes only fully written episodes; rows beyond
``num_frames`` are ignored on load and overwritten by the next append.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import platform
import shutil
import time
import zlib
from collections.abc import Iterator, Mapping, Sequence
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

from tclewm_rl import keys as K
from tclewm_rl.errors import TclewmError, UnreadableFileError, UnsafeFileError
from tclewm_rl.safe_io import Each, check_inside, check_shape, load_memmap, read_json, torch_dtype

logger = logging.getLogger(__name__)

MANIFEST_NAME = "manifest.json"
STORAGE_DIRNAME = "storage"
FORMAT_NAME = "tclewm-demos"
FORMAT_VERSION = 1

# Per-step entries kept from a collector rollout. Everything else (("collector", ...), step_count,
# the ("next", obs) mirror of the following row, ...) is dropped: the next observation of step t
# is the observation stored at row t + 1 of the same episode.
_NEXT_FLAGS = (K.DONE, K.TERMINATED, K.TRUNCATED, K.SUCCESS, K.GRASPED, K.REWARD)
_OBS_GROUPS = (K.PIXELS, K.PROPRIO, K.PRIVILEGED)
REQUIRED_KEYS: tuple = (K.ACTION, K.TASK_ID, K.EPISODE, K.STEP, (K.NEXT, K.DONE))
# Keys whose statistics go into the manifest (action + every proprio entry).
_VERSIONED_PACKAGES = ("tclewm-rl", "torch", "torchrl", "tensordict", "numpy", "mujoco", "dm-control")


class DatasetError(TclewmError, RuntimeError):
    """A dataset on disk is missing, inconsistent with its manifest, or cannot be written."""


_LINK_HINT = (
    "a dataset's files lie inside its folder; re-create it (examples/collect_demos.py or import_demos.py) "
    "rather than open a copy whose links lead elsewhere"
)


class UnsafeDatasetError(DatasetError, UnsafeFileError):
    """A dataset whose storage holds something other than tensors (e.g. a pickled ``NonTensorData``
    entry, which would run code when loaded): refused before anything of it is unpickled."""


def key_to_str(key) -> str:
    """``("pixels", "agentview")`` -> ``"pixels/agentview"`` (the manifest's spelling of a key)."""
    return "/".join(key) if isinstance(key, tuple) else str(key)


def str_to_key(name: str):
    """Inverse of :func:`key_to_str`."""
    parts = tuple(name.split("/"))
    return parts if len(parts) > 1 else parts[0]


def _is_collected(manifest: Mapping) -> bool:
    source = manifest.get("source")
    return source == "collect" or (isinstance(source, Mapping) and source.get("kind") == "collect")


def task_names(manifest: Mapping) -> dict[int, str]:
    """``task_id -> task name`` of a dataset, whatever its source.

    The stored ``task_id`` is what the policy's task embedding is indexed by, and it is not always
    the position in ``manifest["tasks"]``:

    - an explicit ``manifest["task_ids"]`` (``{name: task_id}``, written by the MCAP import) wins;
    - collected datasets (``source`` ``"collect"``) number their tasks by the suite's registry
      (``list_tasks(suite).index(task)``), so a ``--tasks`` subset does not start at 0;
    - imported datasets (HDF5, LeRobot, MCAP without ``task_ids``) number ``manifest["tasks"]``
      from 0;
    - an id none of these names takes the ``"task"`` its episodes' info records, if any.

    Args:
        manifest: a dataset manifest (:attr:`DemoDataset.manifest`, :func:`read_manifest`).

    Raises:
        DatasetError: a collected dataset whose suite or tasks the env registry does not know.

    Examples:
        >>> task_names({"suite": "smoke", "tasks": ["close_drawer", "open_drawer"], "source": "collect"})
        {2: 'close_drawer', 1: 'open_drawer'}
        >>> task_names({"tasks": ["a", "b"], "source": {"kind": "hdf5"}})
        {0: 'a', 1: 'b'}
        >>> task_names({"tasks": ["close_drawer"], "task_ids": {"close_drawer": 2}})
        {2: 'close_drawer'}
    """
    names = _manifest_task_names(manifest)
    # ids the manifest does not name: the name their episodes' info records (``{"task": ...}``)
    eps = manifest.get("episodes") or {}
    for t, rec in zip(eps.get("task_ids") or [], eps.get("info") or []):
        if isinstance(rec, Mapping) and rec.get("task"):
            names.setdefault(int(t), str(rec["task"]))
    return names


def _manifest_task_names(manifest: Mapping) -> dict[int, str]:
    tasks = [str(t) for t in manifest.get("tasks") or []]
    explicit = manifest.get("task_ids")
    if explicit:
        return {int(i): str(t) for t, i in explicit.items()}
    if not _is_collected(manifest):
        return dict(enumerate(tasks))
    from tclewm_rl.envs import list_tasks

    suite = manifest.get("suite")
    try:
        registry = list_tasks(suite)
    except LookupError as err:
        raise DatasetError(
            f"the dataset was collected on suite {suite!r}, which the env registry does not know ({err}); "
            "its task ids are registry indices: install the tclewm_rl version that collected it"
        ) from err
    unknown = [t for t in tasks if t not in registry]
    if unknown:
        raise DatasetError(
            f"the dataset was collected on tasks {unknown} that suite {suite!r} no longer has "
            f"(it has {registry}); its task ids are registry indices: install the tclewm_rl version "
            "that collected it"
        )
    return {registry.index(t): t for t in tasks}


def package_versions() -> dict[str, str]:
    """Versions of the packages whose behaviour defines the stored data."""
    return dict(_package_versions())


@functools.lru_cache(maxsize=1)
def _package_versions() -> dict[str, str]:
    # importlib.metadata parses every package's METADATA file: ~10 ms per package, once per process
    out = {"python": platform.python_version()}
    for name in _VERSIONED_PACKAGES:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def select_step_keys(rollout: TensorDictBase) -> TensorDict:
    """Keep the per-step entries a dataset stores (observations, action, task id, end flags).

    Args:
        rollout: a TensorDict of batch shape [L] as produced by an env rollout / collector.

    Returns:
        a new TensorDict [L] with ``pixels/*``, ``proprio/*``, ``privileged/*``, ``action``,
        ``task_id`` and ``("next", done/terminated/truncated/success/grasped/reward)`` when present.
    """
    out = TensorDict({}, batch_size=rollout.batch_size)
    for group in _OBS_GROUPS:
        sub = rollout.get(group, None)
        if sub is not None:
            out.set(group, sub.clone(False) if isinstance(sub, TensorDictBase) else sub)
    for key in (K.ACTION, K.TASK_ID):
        value = rollout.get(key, None)
        if value is not None:
            out.set(key, value)
    for flag in _NEXT_FLAGS:
        value = rollout.get((K.NEXT, flag), None)
        if value is not None:
            out.set((K.NEXT, flag), value)
    return out


def _leaf_items(td: TensorDictBase) -> Iterator[tuple[Any, torch.Tensor]]:
    yield from sorted(td.items(include_nested=True, leaves_only=True), key=lambda kv: key_to_str(kv[0]))


def _schema_of(td: TensorDictBase) -> dict[str, dict]:
    return {
        key_to_str(k): {"shape": list(v.shape[td.batch_dims :]), "dtype": str(v.dtype).removeprefix("torch.")}
        for k, v in _leaf_items(td)
    }


def _episode_crc(td: TensorDictBase, names: Sequence[str]) -> int:
    """CRC32 over the raw bytes of the given keys (in the given order)."""
    crc = 0
    for name in names:
        value = td.get(str_to_key(name)).contiguous()
        crc = zlib.crc32(value.view(torch.uint8).numpy() if value.dtype != torch.bool else value.numpy(), crc)
    return crc


def _atomic_write_json(path: Path, obj: Mapping) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    # fsync the directory so that the rename itself survives a power loss
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def _fsync_tree(root: Path) -> None:
    for dirpath, _, filenames in os.walk(root):
        for name in filenames:
            fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)


def _splitmix64(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & 0xFFFFFFFFFFFFFFFF
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    return x ^ (x >> 31)


def split_episodes(task_ids: Sequence[int], *, val_fraction: float, seed: int) -> list[str]:
    """Deterministic train/val assignment by episode, stratified by task.

    Within each task, episodes are ranked by a hash of ``(seed, episode id)`` and the lowest
    ``round(val_fraction * n)`` go to validation (at least one when the task has >= 2 episodes and
    ``val_fraction > 0``). The assignment of an episode only depends on the seed, its id and its
    task's episode count, so it is reproducible on any machine.

    Returns:
        ``["train" | "val"]`` per episode.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"{val_fraction=} must be in [0, 1)")
    out = ["train"] * len(task_ids)
    by_task: dict[int, list[int]] = {}
    for ep, task in enumerate(task_ids):
        by_task.setdefault(int(task), []).append(ep)
    for eps in by_task.values():
        n_val = round(val_fraction * len(eps))
        if val_fraction > 0 and len(eps) >= 2:
            n_val = max(n_val, 1)
        n_val = min(n_val, len(eps) - 1) if len(eps) > 1 else 0
        ranked = sorted(eps, key=lambda e: _splitmix64((seed << 32) ^ e))
        for e in ranked[:n_val]:
            out[e] = "val"
    return out


class DemoDataset:
    """Demonstrations on disk: a ``TensorDictReplayBuffer`` over ``LazyMemmapStorage`` + a manifest.

    Create one with :meth:`create` (or let :func:`tclewm_rl.collectors.collect_demonstrations`,
    the HDF5 or MCAP importers do it), append complete episodes with :meth:`append_episodes`, open
    it later with :meth:`open`. Rows are frames; ``"episode"`` holds the episode id (0..N-1) and
    ``"step"`` the step within the episode.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from tclewm_rl.data import DemoDataset
        >>> def episode(n):
        ...     return TensorDict({"action": torch.rand(n, 7), "task_id": torch.zeros(n, dtype=torch.long),
        ...         ("proprio", "ee_pos"): torch.rand(n, 3),
        ...         ("next", "done"): torch.arange(n).eq(n - 1).unsqueeze(-1)}, [n])
        >>> root = tempfile.mkdtemp()
        >>> ds = DemoDataset.create(root + "/demo", capacity=100, info={"suite": "toy"})
        >>> ds.append_episodes([episode(10), episode(12)])
        >>> ds = DemoDataset.open(root + "/demo")
        >>> ds.num_episodes, ds.num_frames, ds.episode(1).batch_size
        (2, 22, torch.Size([12]))
        >>> sorted(ds.stats)
        ['action', 'proprio/ee_pos']
    """

    def __init__(self, path: Path, manifest: dict, rb: TensorDictReplayBuffer, *, writable: bool):
        self.path = Path(path)
        self._manifest = manifest
        self.replay_buffer = rb
        self.writable = writable
        self._refresh_index()

    # ------------------------------------------------------------------ creation / opening
    @classmethod
    def create(
        cls,
        path: str | os.PathLike,
        *,
        capacity: int,
        info: Mapping[str, Any] | None = None,
        overwrite: bool = False,
        val_fraction: float = 0.1,
        split_seed: int = 0,
    ) -> DemoDataset:
        """Create an empty dataset at ``path`` holding up to ``capacity`` frames.

        Args:
            path: dataset directory. It must not exist (or be empty) unless ``overwrite=True``, in
                which case an existing *dataset* there is deleted first.
            capacity: maximum number of frames (rows); memory-mapped files are allocated sparse.
            info: free-form provenance merged into the manifest (``suite``, ``tasks``,
                ``env_config``, ``collection``, ``source``, ...).
            overwrite: delete an existing dataset at ``path``.
            val_fraction: fraction of each task's episodes in the validation split.
            split_seed: seed of the deterministic split.
        """
        path = Path(path)
        if capacity < 1:
            raise ValueError(f"{capacity=} must be >= 1")
        split_episodes([], val_fraction=val_fraction, seed=split_seed)  # validates val_fraction
        if path.exists() and any(path.iterdir()):
            if not overwrite:
                raise FileExistsError(
                    f"{path} already exists and is not empty; pass overwrite=True (--overwrite) to replace "
                    "it, or choose another output directory."
                )
            if not (path / MANIFEST_NAME).exists() and not (path / STORAGE_DIRNAME).exists():
                raise FileExistsError(
                    f"{path} is not a tclewm dataset (no {MANIFEST_NAME}); refusing to delete it even with "
                    "overwrite=True. Remove it by hand or choose another directory."
                )
            shutil.rmtree(path)
        path.mkdir(parents=True, exist_ok=True)
        manifest = {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "status": "empty",
            "capacity": int(capacity),
            "num_frames": 0,
            "schema": None,
            "episodes": {"count": 0, "lengths": [], "task_ids": [], "crc32": [], "info": []},
            "split": {"val_fraction": val_fraction, "seed": split_seed, "assignment": []},
            "stats": {},
            "versions": package_versions(),
        }
        for k, v in (info or {}).items():
            if k in manifest and k not in ("versions",):
                raise ValueError(f"info key {k!r} is reserved by the manifest; rename it")
            manifest[k] = v
        # The manifest goes first: a crash before the first episode leaves a valid empty dataset.
        _atomic_write_json(path / MANIFEST_NAME, manifest)
        rb = cls._make_rb(path, capacity)
        return cls(path, manifest, rb, writable=True)

    @staticmethod
    def _make_rb(path: Path, capacity: int) -> TensorDictReplayBuffer:
        storage = LazyMemmapStorage(capacity, scratch_dir=path / STORAGE_DIRNAME, existsok=True)
        return TensorDictReplayBuffer(storage=storage, batch_size=None)

    @classmethod
    def open(cls, path: str | os.PathLike, *, writable: bool = False, verify: str = "fast") -> DemoDataset:
        """Open and validate a dataset.

        Args:
            path: dataset directory (the one holding ``manifest.json``).
            writable: open for appending (resuming a collection).
            verify: ``"fast"`` checks manifest, key schema, shapes, dtypes, file sizes and the stored
                episode ids; ``"full"`` also recomputes every episode's CRC32 (reads all data).

        Raises:
            DatasetError: with a message saying what is wrong and what to do.
        """
        if verify not in ("fast", "full"):
            raise ValueError(f"{verify=} must be 'fast' or 'full'")
        path = Path(path)
        manifest = read_manifest(path)
        n = manifest["num_frames"]
        rb = cls._make_rb(path, manifest["capacity"])
        if n > 0:
            _attach(rb, _load_storage(path, manifest, writable=writable), n)
        elif writable and (path / STORAGE_DIRNAME).exists():
            # nothing was committed: whatever a killed first write left there is garbage
            shutil.rmtree(path / STORAGE_DIRNAME)
        ds = cls(path, manifest, rb, writable=writable)
        if n > 0:
            ds._check_index()
            if verify == "full":
                ds.verify()
        return ds

    # ------------------------------------------------------------------ properties
    @property
    def manifest(self) -> dict:
        """A copy of the committed manifest."""
        return json.loads(json.dumps(self._manifest))

    @property
    def num_episodes(self) -> int:
        return self._manifest["episodes"]["count"]

    @property
    def num_frames(self) -> int:
        return self._manifest["num_frames"]

    @property
    def capacity(self) -> int:
        return self._manifest["capacity"]

    @property
    def storage(self):
        return self.replay_buffer.storage

    @property
    def schema(self) -> dict[str, dict] | None:
        return self._manifest["schema"]

    @property
    def keys(self) -> list:
        """Stored keys (nested tuples for nested entries)."""
        return [str_to_key(k) for k in (self.schema or {})]

    @property
    def pixel_keys(self) -> list[tuple[str, str]]:
        return [k for k in self.keys if isinstance(k, tuple) and k[0] == K.PIXELS]

    @property
    def proprio_keys(self) -> list[tuple[str, str]]:
        return [k for k in self.keys if isinstance(k, tuple) and k[0] == K.PROPRIO]

    @property
    def episode_lengths(self) -> torch.Tensor:
        return self._lengths.clone()

    @property
    def episode_offsets(self) -> torch.Tensor:
        return self._offsets.clone()

    @property
    def episode_task_ids(self) -> torch.Tensor:
        return self._task_ids.clone()

    @property
    def task_names(self) -> dict[int, str]:
        """``task_id -> task name`` (see :func:`task_names`: not always ``manifest["tasks"][task_id]``)."""
        return task_names(self._manifest)

    @property
    def data(self) -> TensorDictBase:
        """The stored rows ``[num_frames]`` (memory-mapped, no copy)."""
        if self.num_frames == 0:
            raise DatasetError(f"dataset {self.path} is empty (0 episodes); collect or import episodes first")
        return self.storage[: self.num_frames]

    @property
    def stats(self) -> dict[str, dict[str, torch.Tensor]]:
        """Normalization statistics from the training split: ``{key: {"mean", "std"}}`` (float32)."""
        return {
            k: {s: torch.tensor(v, dtype=torch.float32) for s, v in d.items()}
            for k, d in self._manifest["stats"].items()
        }

    def split(self, name: str) -> torch.Tensor:
        """Episode ids (int64) of the ``"train"``, ``"val"`` or ``"all"`` split."""
        if name == "all":
            return torch.arange(self.num_episodes)
        if name not in ("train", "val"):
            raise ValueError(f"split {name=} must be 'train', 'val' or 'all'")
        assignment = self._manifest["split"]["assignment"]
        return torch.tensor([i for i, s in enumerate(assignment) if s == name], dtype=torch.long)

    def episode(self, index: int) -> TensorDictBase:
        """The rows of one episode ``[L]`` (memory-mapped view)."""
        if not 0 <= index < self.num_episodes:
            raise IndexError(f"episode {index} out of range: the dataset has {self.num_episodes} episodes")
        start = int(self._offsets[index])
        return self.storage[start : start + int(self._lengths[index])]

    def __len__(self) -> int:
        return self.num_frames

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(path={str(self.path)!r}, episodes={self.num_episodes}, "
            f"frames={self.num_frames}, status={self._manifest['status']!r})"
        )

    # ------------------------------------------------------------------ writing
    def append_episodes(
        self,
        episodes: Sequence[TensorDictBase],
        *,
        episode_info: Sequence[Mapping[str, Any]] | None = None,
        update: Mapping[str, Any] | None = None,
        status: str = "partial",
    ) -> None:
        """Append complete episodes and commit the manifest atomically.

        Args:
            episodes: TensorDicts of batch shape [L_i] (one complete episode each, ending with
                ``("next", "done")``). Extra entries are dropped (see :func:`select_step_keys`);
                ``"episode"`` and ``"step"`` are (re)assigned here.
            episode_info: optional JSON-serialisable record per episode (seed, source file, ...).
            update: top-level manifest fields to update in the same commit (e.g. the collection
                record with attempt and failure counts).
            status: manifest status after the commit (``"partial"`` while collecting,
                ``"complete"`` when done).
        """
        if not self.writable:
            raise DatasetError(
                f"dataset {self.path} was opened read-only; use DemoDataset.open(..., writable=True)"
            )
        if episode_info is not None and len(episode_info) != len(episodes):
            raise ValueError(f"got {len(episode_info)} episode_info records for {len(episodes)} episodes")
        prepared = []
        first_id = self.num_episodes
        for i, ep in enumerate(episodes):
            prepared.append(self._prepare_episode(ep, first_id + i))
        new_frames = sum(ep.shape[0] for ep in prepared)
        if self.num_frames + new_frames > self.capacity:
            raise DatasetError(
                f"dataset {self.path} holds {self.num_frames} of {self.capacity} frames; appending "
                f"{new_frames} more would exceed its capacity. Collect into a new directory (or pass "
                "--overwrite) with a larger capacity."
            )
        if prepared:
            schema = _schema_of(prepared[0])
            if self.schema is None:
                self._manifest["schema"] = schema
            for ep in prepared:
                got = _schema_of(ep)
                if got != self.schema:
                    raise DatasetError(_schema_mismatch("episode to append", self.schema, got))
            # Continue writing exactly after the last committed frame: anything a killed run left
            # beyond it is garbage and gets overwritten.
            self.replay_buffer.writer.load_state_dict(
                {"_cursor": self.num_frames, "_write_count": self.num_frames}
            )
            self.replay_buffer.extend(torch.cat(prepared, 0))
            _fsync_tree(self.path / STORAGE_DIRNAME)
        eps = self._manifest["episodes"]
        for i, ep in enumerate(prepared):
            eps["lengths"].append(int(ep.shape[0]))
            eps["task_ids"].append(int(ep[K.TASK_ID][0]))
            eps["crc32"].append(_episode_crc(ep, list(self.schema)))
            eps["info"].append(dict(episode_info[i]) if episode_info is not None else {})
        eps["count"] = len(eps["lengths"])
        self._manifest["num_frames"] += new_frames
        for k, v in (update or {}).items():
            self._manifest[k] = v
        self._manifest["status"] = status if (self.num_episodes or status != "partial") else "empty"
        self._commit()

    def set_status(self, status: str, *, update: Mapping[str, Any] | None = None) -> None:
        """Commit a new status (and optional manifest fields) without adding episodes."""
        self.append_episodes([], update=update, status=status)

    def _prepare_episode(self, ep: TensorDictBase, episode_id: int) -> TensorDict:
        if ep.batch_dims != 1 or ep.shape[0] < 1:
            raise DatasetError(
                f"an episode must be a TensorDict of batch shape [L >= 1], got {ep.batch_size}"
            )
        n = ep.shape[0]
        td = select_step_keys(ep)
        if td.get(K.ACTION, None) is None:
            raise DatasetError(
                f"episode {episode_id} has no {K.ACTION!r} entry; got keys {list(ep.keys(True, True))}"
            )
        if td.get((K.NEXT, K.DONE), None) is None:
            raise DatasetError(
                f"episode {episode_id} has no ('next', 'done') entry; cannot tell where it ends"
            )
        if td.get(K.PIXELS, None) is None and td.get(K.PROPRIO, None) is None:
            raise DatasetError(f"episode {episode_id} has neither pixels nor proprio observations")
        done = td[(K.NEXT, K.DONE)].reshape(n, -1).any(-1)
        if not bool(done[-1]):
            raise DatasetError(
                f"episode {episode_id} is incomplete: its last step has ('next', 'done') = False"
            )
        if bool(done[:-1].any()):
            raise DatasetError(
                f"episode {episode_id} has ('next', 'done') = True before its last step "
                f"(at {done[:-1].nonzero().flatten().tolist()}); split trajectories before appending"
            )
        task = td.get(K.TASK_ID, None)
        if task is None:
            raise DatasetError(f"episode {episode_id} has no {K.TASK_ID!r} entry")
        task = task.reshape(n, -1)[:, 0].to(torch.long)
        if not bool((task == task[0]).all()):
            raise DatasetError(f"episode {episode_id} changes task_id mid-episode: {task.unique().tolist()}")
        td.set(K.TASK_ID, task)
        td.set(K.EPISODE, torch.full((n,), episode_id, dtype=torch.long))
        td.set(K.STEP, torch.arange(n, dtype=torch.long))
        for flag in _NEXT_FLAGS:
            v = td.get((K.NEXT, flag), None)
            if v is not None and flag != K.REWARD:
                td.set((K.NEXT, flag), v.reshape(n, 1).to(torch.bool))
        return td.contiguous()

    def _commit(self) -> None:
        task_ids = self._manifest["episodes"]["task_ids"]
        split = self._manifest["split"]
        split["assignment"] = split_episodes(task_ids, val_fraction=split["val_fraction"], seed=split["seed"])
        self._refresh_index()
        self._manifest["stats"] = self._compute_stats() if self.num_frames else {}
        self._manifest["versions"] = package_versions()
        _atomic_write_json(self.path / MANIFEST_NAME, self._manifest)

    def _compute_stats(self) -> dict[str, dict[str, list[float]]]:
        train = self.split("train")
        if train.numel() == 0:
            train = self.split("all")
        rows = torch.cat(
            [torch.arange(int(self._offsets[e]), int(self._offsets[e] + self._lengths[e])) for e in train]
        )
        data = self.storage[: self.num_frames]
        out = {}
        for key in [K.ACTION, *self.proprio_keys]:
            x = data.get(key, None)
            if x is None:
                continue
            x = x[rows].to(torch.float64).reshape(rows.numel(), -1)
            out[key_to_str(key)] = {
                "mean": x.mean(0).tolist(),
                "std": x.std(0, correction=0).tolist(),
                "min": x.min(0).values.tolist(),
                "max": x.max(0).values.tolist(),
            }
        return out

    # ------------------------------------------------------------------ checks
    def _refresh_index(self) -> None:
        eps = self._manifest["episodes"]
        self._lengths = torch.tensor(eps["lengths"], dtype=torch.long)
        self._task_ids = torch.tensor(eps["task_ids"], dtype=torch.long)
        self._offsets = torch.cumsum(self._lengths, 0) - self._lengths

    def _check_index(self) -> None:
        """Stored episode/step ids agree with the manifest's episode table."""
        data = self.storage[: self.num_frames]
        expected_ep = torch.repeat_interleave(torch.arange(self.num_episodes), self._lengths)
        got_ep = data[K.EPISODE]
        if not torch.equal(got_ep, expected_ep):
            bad = int((got_ep != expected_ep).nonzero()[0, 0])
            raise DatasetError(
                f"storage of {self.path} disagrees with its manifest: row {bad} holds episode "
                f"{int(got_ep[bad])} but the manifest's episode table puts episode {int(expected_ep[bad])} "
                "there. "
                "The storage files are corrupt or belong to another manifest; re-collect with --overwrite."
            )
        task_rows = data[K.TASK_ID][self._offsets]
        if not torch.equal(task_rows, self._task_ids):
            raise DatasetError(
                f"storage of {self.path} disagrees with its manifest on task ids "
                f"(stored {task_rows.tolist()[:10]}..., manifest {self._task_ids.tolist()[:10]}...)"
            )

    def verify(self) -> None:
        """Recompute every episode's CRC32 and compare with the manifest (reads all data)."""
        for e, crc in enumerate(self._manifest["episodes"]["crc32"]):
            got = _episode_crc(self.episode(e), list(self.schema))
            if got != crc:
                raise DatasetError(
                    f"episode {e} of {self.path} is corrupt: CRC32 {got:#010x} != manifest {crc:#010x}. "
                    "Re-collect the dataset (--overwrite) or restore the storage files."
                )


def _schema_mismatch(what: str, expected: Mapping | None, got: Mapping) -> str:
    expected = expected or {}
    missing = sorted(set(expected) - set(got))
    unknown = sorted(set(got) - set(expected))
    changed = sorted(k for k in set(expected) & set(got) if expected[k] != got[k])
    parts = []
    if missing:
        parts.append(f"missing keys {missing}")
    if unknown:
        parts.append(f"unknown keys {unknown}")
    for k in changed:
        parts.append(f"{k}: expected {expected[k]}, got {got[k]}")
    return f"{what} does not match the dataset's key schema: " + "; ".join(parts)


def _check_schema(schema, mpath: Path) -> None:
    """A manifest's key schema names keys (file names in the storage) and torch dtypes only."""
    if schema is None:
        return
    if not isinstance(schema, dict):
        raise DatasetError(
            f"manifest {mpath}: schema is a {type(schema).__name__}, not a dict; it is corrupt"
        )
    for name, spec in schema.items():
        parts = name.split("/")
        if any(p in ("", ".", "..") or "\\" in p for p in parts):
            raise DatasetError(
                f"manifest {mpath}: schema key {name!r} is not a key name; the manifest is corrupt"
            )
        shape = spec.get("shape") if isinstance(spec, dict) else None
        if not isinstance(shape, list) or not all(type(d) is int and d >= 0 for d in shape):
            raise DatasetError(
                f"manifest {mpath}: schema entry {name!r} is {spec!r}, expected "
                "{'shape': [ints], 'dtype': str}; the manifest is corrupt"
            )
        try:
            torch_dtype(spec.get("dtype"), f"manifest {mpath}, schema entry {name!r}")
        except UnreadableFileError as err:
            raise DatasetError(str(err)) from None


# what every reader of a manifest relies on (read_manifest checks it, naming the field that is wrong)
_STAT = Each([(int, float)])
_MANIFEST_SHAPE = {
    "format_version": int, "capacity": int, "num_frames": int, "schema": (dict, type(None)),
    "episodes": {"count": int, "lengths": [int], "task_ids?": [int], "crc32?": [int], "info?": [dict]},
    "split": {"val_fraction?": (int, float), "seed?": int, "assignment?": [str]},
    "stats": Each(_STAT), "suite?": str, "tasks?": [str], "env_config?": dict, "versions?": Each(str),
}  # fmt: skip


def read_manifest(path: str | os.PathLike) -> dict:
    """Read and sanity-check ``path/manifest.json``.

    Raises:
        DatasetError: when the manifest is missing, unreadable or of another format/version.
    """
    path = Path(path)
    mpath = path / MANIFEST_NAME
    if not mpath.exists():
        hint = (
            " (it exists but has no manifest: not a dataset, or creation was interrupted)"
            if path.exists()
            else ""
        )
        raise DatasetError(f"no dataset at {path}: {mpath} not found{hint}")
    try:  # bounded (size, depth) and of the shape below: a damaged manifest is a DatasetError
        manifest = read_json(mpath, shape=dict, what="manifest")
    except UnreadableFileError as err:
        raise DatasetError(f"{err}; the dataset is corrupt") from None
    if manifest.get("format") != FORMAT_NAME:
        raise DatasetError(f"{mpath} is not a {FORMAT_NAME} manifest (format={manifest.get('format')!r})")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise DatasetError(
            f"{mpath} has format_version={manifest.get('format_version')!r}; this tclewm_rl reads version "
            f"{FORMAT_VERSION}. Re-create the dataset with this version."
        )
    for field in ("capacity", "num_frames", "episodes", "schema", "split", "stats"):
        if field not in manifest:
            raise DatasetError(f"manifest {mpath} lacks the field {field!r}; the dataset is corrupt")
    try:
        check_shape(manifest, _MANIFEST_SHAPE, f"manifest {mpath}")
    except UnreadableFileError as err:
        raise DatasetError(f"{err}; the dataset is corrupt") from None
    _check_schema(manifest["schema"], mpath)
    eps = manifest["episodes"]
    bad = [f for f in ("task_ids", "crc32", "info") if f in eps and len(eps[f]) != eps["count"]]
    bad += ["split.assignment"] if len(manifest["split"].get("assignment", [None] * eps["count"])) != eps[
        "count"] else []  # fmt: skip
    if manifest["capacity"] < 0 or manifest["num_frames"] < 0 or any(n < 1 for n in eps["lengths"]) or bad:
        raise DatasetError(
            f"manifest {mpath} is inconsistent: capacity {manifest['capacity']}, num_frames "
            f"{manifest['num_frames']}, episode lengths >= 1 each"
            + (f", and {bad} must have one entry per episode ({eps['count']})" if bad else "")
            + "; the dataset is corrupt"
        )
    eps = manifest["episodes"]
    if eps["count"] != len(eps["lengths"]) or sum(eps["lengths"]) != manifest["num_frames"]:
        raise DatasetError(
            f"manifest {mpath} is inconsistent: count={eps['count']}, {len(eps['lengths'])} lengths "
            f"summing to {sum(eps['lengths'])}, num_frames={manifest['num_frames']}"
        )
    if manifest["num_frames"] > manifest["capacity"]:
        raise DatasetError(
            f"manifest {mpath} lists {manifest['num_frames']} frames > capacity {manifest['capacity']}"
        )
    mine, theirs = package_versions(), manifest.get("versions", {})
    for pkg in ("torchrl", "tensordict"):
        a, b = mine.get(pkg, "?"), theirs.get(pkg, "?")
        if a.split(".")[:2] != b.split(".")[:2]:
            logger.warning("dataset %s was written with %s %s, this process has %s %s", path, pkg, b, pkg, a)
    return manifest


def _load_storage(path: Path, manifest: dict, *, writable: bool = False) -> TensorDictBase:
    storage_dir = path / STORAGE_DIRNAME
    try:  # the storage and every file in it stay inside the dataset (links followed)
        check_inside(path, storage_dir, what=f"dataset {path}: {STORAGE_DIRNAME}", hint=_LINK_HINT)
    except UnsafeFileError as err:
        raise UnsafeDatasetError(str(err)) from None
    schema = manifest["schema"] or {}
    if not (storage_dir / "meta.json").exists():
        raise DatasetError(
            f"dataset {path}: {storage_dir}/meta.json is missing although the manifest lists "
            f"{manifest['num_frames']} frames; the storage was deleted or never written. "
            "Re-collect with --overwrite."
        )
    # File sizes first: a truncated memmap file otherwise surfaces as an obscure mmap error.
    capacity = manifest["capacity"]
    for name, spec in schema.items():
        fname = storage_dir / (name + ".memmap")
        try:
            check_inside(
                storage_dir, fname, what=f"dataset {path}: storage file for {name!r}", hint=_LINK_HINT
            )
        except UnsafeFileError as err:
            raise UnsafeDatasetError(str(err)) from None
        if not fname.exists():
            raise DatasetError(f"dataset {path}: storage file {fname} for key {name!r} is missing")
        itemsize = torch.empty((), dtype=torch_dtype(spec["dtype"])).element_size()
        needed = capacity * math.prod(spec["shape"]) * itemsize
        size = fname.stat().st_size
        if size < needed:
            raise DatasetError(
                f"dataset {path}: storage file {fname} is truncated ({size} bytes, expected {needed} for "
                f"{capacity} x {spec['shape']} {spec['dtype']}). "
                "Re-collect with --overwrite or restore the file."
            )
    try:
        # tensors only: a pickled entry is refused unread. Read-only ("r": a private map) unless the
        # caller appends, so nothing a reader does can reach the files
        td = load_memmap(storage_dir, mode=None if writable else "r")
    except UnsafeFileError as err:
        raise UnsafeDatasetError(
            f"dataset {path} is refused: {err}. A tclewm-rl dataset's storage holds tensors only; this "
            "one was made or edited by something else: re-create it (examples/collect_demos.py or "
            "import_demos.py) rather than open a copy you cannot trust"
        ) from None
    except Exception as err:  # tensordict raises several types for a damaged meta.json
        raise DatasetError(
            f"dataset {path}: cannot load the memory-mapped storage in {storage_dir}: {err}"
        ) from err
    if td.batch_size != torch.Size([capacity]):
        raise DatasetError(
            f"dataset {path}: storage has {td.batch_size} rows, the manifest says capacity {capacity}"
        )
    # every column one row per slot: a meta.json that gives a column fewer rows is a damaged storage
    short = [k for k, v in td.items(include_nested=True, leaves_only=True) if v.shape[:1] != (capacity,)]
    if short:
        raise DatasetError(
            f"dataset {path}: storage columns {short} do not have {capacity} rows (the capacity); its "
            "meta.json is damaged. Re-collect with --overwrite."
        )
    got = {k: v for k, v in _schema_of(td).items() if k != "index"}  # "index" is the buffer's own column
    if got != schema:
        raise DatasetError(_schema_mismatch(f"storage of {path}", schema, got))
    return td


def _attach(rb: TensorDictReplayBuffer, td: TensorDictBase, num_frames: int) -> None:
    # LazyMemmapStorage has no public "open this directory" call; TorchRL's own checkpointer
    # (TensorStorageCheckpointer.loads with scratch_dir == path) does exactly this zero-copy attach.
    storage = rb.storage
    storage._storage = td
    storage.initialized = True
    storage._len = num_frames
    rb.writer.load_state_dict({"_cursor": num_frames, "_write_count": num_frames})
