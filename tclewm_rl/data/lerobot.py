"""LeRobot v3.0 datasets: export a :class:`DemoDataset`, import any LeRobot v3.0 dataset.

The layout follows LeRobot's own writer (``lerobot/datasets/utils.py``, ``dataset_metadata.py``,
``dataset_writer.py``, ``video_utils.py`` and ``scripts/convert_dataset_v21_to_v30.py``)::

    meta/info.json                              codebase_version "v3.0", fps, features, paths, totals
    meta/stats.json                             {feature: {min, max, mean, std, count, q01..q99}}
    meta/tasks.parquet                          task (str, the pandas index), task_index (int64)
    meta/episodes/chunk-000/file-000.parquet    one row per episode: length, tasks, data and video
                                                offsets, from/to timestamps, stats/<feature>/<stat>
    data/chunk-000/file-000.parquet             one row per frame
    videos/<video_key>/chunk-000/file-000.mp4   episodes back to back, one file per camera

What maps to what (export; import reads the same names back):

    action                        float32 [7]      action (names dx, dy, dz, dax, day, daz, gripper)
    observation.state             float32 [D]      proprio/* concatenated; names "<key>.<component>"
                                                   (ee_pos.x, ee_quat.w, joint_pos.0, ...)
    observation.images.<view>     video [H, W, 3]  pixels/<view> (uint8 [3, H, W])
    privileged.<name>             float32 [d]      privileged/<name> (ignored by LeRobot policies)
    next.done/terminated/...      bool [1]         ("next", flag); next.reward float32 [1]
    episode_index, frame_index    int64            episode, step
    index, timestamp              int64, float32   global frame index, frame_index / fps
    task_index                    int64            task_id (== the index in meta/tasks.parquet)

Import of a foreign dataset: ``observation.images.<name>`` (video or PNG/JPEG ``image`` columns)
become ``pixels/<view>`` by name (``agentview``, ``wrist``; also LIBERO's ``image``/``image2``),
or as ``camera_map`` says; ``observation.state`` is split by its ``names``: ``<key>.<i>`` entries
whose key is one of ours (``ee_pos``, ``ee_quat``, ``gripper_qpos``, ``joint_pos``, ``joint_vel``)
go to ``proprio/<key>``, other dotted groups to ``proprio/<group>``, undotted names together to
``proprio/state``; ``observation.environment_state`` goes to ``privileged/environment_state``.
``("next", "done")`` is set at each episode's last frame (the dataset's own ``next.done`` is
checked against it). Task strings go into the manifest (``tasks``, ``instructions``).

Video: PyAV (FFmpeg) encodes and decodes. ``lossless`` (libx264rgb, crf 0, RGB) round-trips
frames exactly; ``h264`` (default), ``av1`` (LeRobot's own default, libsvtav1) and ``hevc`` are
lossy YUV 4:2:0 codecs. GOP 2 (a key frame every 2 frames), as LeRobot writes for random access.

Writers never leave a folder that looks complete: the dataset is written into a temporary
sibling ``.<name>.tmp-<pid>`` and renamed into place at the end.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import shutil
import string
from collections.abc import Mapping, Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from tclewm_rl import keys as K
from tclewm_rl.data.dataset import (
    MANIFEST_NAME,
    DatasetError,
    DemoDataset,
    UnsafeDatasetError,
    _is_collected,
    key_to_str,
    task_names,
)
from tclewm_rl.errors import UnreadableFileError, UnsafeFileError
from tclewm_rl.safe_io import inside, read_json, read_parquet

logger = logging.getLogger(__name__)

CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
EPISODES_PATH = EPISODES_DIR + "/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
SIDECAR_PATH = "meta/tclewm.json"  # our provenance (suite, task names); LeRobot ignores it
# LeRobot's defaults (lerobot/datasets/utils.py)
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 200

ACTION = "action"
STATE = "observation.state"
ENV_STATE = "observation.environment_state"
IMAGES_PREFIX = "observation.images."
PRIVILEGED_PREFIX = "privileged."
ACTION_NAMES = ["dx", "dy", "dz", "dax", "day", "daz", "gripper"]
_COMPONENTS = {"ee_pos": "xyz", "ee_quat": "wxyz"}
_FLAGS = (K.DONE, K.TERMINATED, K.TRUNCATED, K.SUCCESS, K.GRASPED)
_QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's DEFAULT_QUANTILES -> q01 ... q99
# camera names of LeRobot's LIBERO releases (lerobot/envs/libero.py, docs/source/libero.mdx)
CAMERA_ALIASES = {
    "image": K.AGENTVIEW,
    "agentview_image": K.AGENTVIEW,
    "agentview_rgb": K.AGENTVIEW,
    "image2": K.WRIST,
    "wrist_image": K.WRIST,
    "eye_in_hand_rgb": K.WRIST,
    "robot0_eye_in_hand_image": K.WRIST,
}


@dataclasses.dataclass(frozen=True)
class VideoCodec:
    """One ``--video-codec`` choice: the FFmpeg encoder, its pixel format and options."""

    encoder: str
    pix_fmt: str
    crf: int
    options: Mapping[str, str] = dataclasses.field(default_factory=dict)

    @property
    def lossless(self) -> bool:
        return self.pix_fmt == "rgb24" and self.crf == 0


VIDEO_CODECS: dict[str, VideoCodec] = {
    "h264": VideoCodec("libx264", "yuv420p", 18, {"preset": "medium"}),
    "av1": VideoCodec("libsvtav1", "yuv420p", 30, {"preset": "12"}),  # LeRobot's default encoder
    "hevc": VideoCodec("libx265", "yuv420p", 28, {"preset": "medium", "x265-params": "log-level=error"}),
    "lossless": VideoCodec("libx264rgb", "rgb24", 0, {"preset": "medium", "qp": "0"}),
}


@dataclasses.dataclass
class LeRobotExportConfig:
    """How :func:`export_lerobot` writes.

    Attributes:
        repo_id: dataset name recorded in ``meta/tclewm.json`` (LeRobot keeps it outside the files).
        fps: frame rate; ``None`` = the dataset's ``env_config.control_hz`` (20 Hz by default).
        video_codec: a key of :data:`VIDEO_CODECS` (``lossless`` round-trips frames exactly).
        crf: quality override (lower = better, 0 = lossless for ``lossless``); ``None`` = codec default.
        gop: frames between key frames (LeRobot writes 2, for random access when training).
        task_text: ``"instruction"`` (the language instruction, as LeRobot policies expect) or
            ``"name"`` (the snake_case task name) as the task strings of ``meta/tasks.parquet``.
        privileged: also write ``privileged/*`` entries as ``privileged.<name>`` columns.
        data_files_size_in_mb, video_files_size_in_mb, chunks_size: LeRobot's file-size limits.
    """

    repo_id: str = "tclewm/demos"
    fps: float | None = None
    video_codec: str = "h264"
    crf: int | None = None
    gop: int = 2
    task_text: str = "instruction"
    privileged: bool = True
    robot_type: str | None = None
    data_files_size_in_mb: int = DATA_FILES_SIZE_IN_MB
    video_files_size_in_mb: int = VIDEO_FILES_SIZE_IN_MB
    chunks_size: int = CHUNKS_SIZE

    def __post_init__(self):
        if self.video_codec not in VIDEO_CODECS:
            raise ValueError(f"video_codec={self.video_codec!r} must be one of {sorted(VIDEO_CODECS)}")
        if self.fps is not None and not self.fps > 0:
            raise ValueError(f"fps={self.fps} must be > 0")
        if self.crf is not None and not 0 <= self.crf <= 63:
            raise ValueError(f"crf={self.crf} must be in [0, 63]")
        if self.gop < 1:
            raise ValueError(f"gop={self.gop} must be >= 1")
        if self.task_text not in ("instruction", "name"):
            raise ValueError(f"task_text={self.task_text!r} must be 'instruction' or 'name'")
        for name in ("data_files_size_in_mb", "video_files_size_in_mb", "chunks_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")

    @property
    def codec(self) -> VideoCodec:
        c = VIDEO_CODECS[self.video_codec]
        return c if self.crf is None else dataclasses.replace(c, crf=self.crf)


def _av():
    try:
        import av
    except ImportError as err:  # a core dependency; only missing in a broken install
        raise ImportError("LeRobot video export/import needs PyAV: pip install av") from err
    return av


def _pq():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as err:
        raise ImportError("LeRobot export/import needs pyarrow: pip install pyarrow") from err
    return pa, pq


# ---------------------------------------------------------------------------- output folders
def _prepare_output(out: Path, *, overwrite: bool, marker: str, what: str) -> Path:
    """Check ``out`` may be written and return the temporary sibling to write into."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        if not overwrite:
            raise FileExistsError(
                f"{out} already exists and is not empty; pass --overwrite (overwrite=True) to replace it, "
                "or choose another output directory."
            )
        if not (out / marker).exists():
            raise FileExistsError(
                f"{out} is not a {what} (no {marker}); refusing to delete it even with --overwrite. "
                "Remove it by hand or choose another directory."
            )
    out.parent.mkdir(parents=True, exist_ok=True)
    for stale in out.parent.glob(f".{out.name}.tmp-*"):
        pid = stale.name.rsplit("-", 1)[-1]
        if pid.isdigit() and not _pid_alive(int(pid)):
            logger.info("removing %s left by an interrupted run", stale)
            shutil.rmtree(stale, ignore_errors=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    return tmp


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _commit_output(tmp: Path, out: Path) -> None:
    """Move the finished ``tmp`` to ``out`` (replacing an old ``out``)."""
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.old-{os.getpid()}"
        os.replace(out, old)
    os.replace(tmp, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# ---------------------------------------------------------------------------- statistics
def _stats(x: np.ndarray, axis) -> dict[str, np.ndarray]:
    x = x.astype(np.float64)
    out = {
        "min": x.min(axis=axis),
        "max": x.max(axis=axis),
        "mean": x.mean(axis=axis),
        "std": x.std(axis=axis),
        "count": np.array([x.shape[0]]),
    }
    qs = np.quantile(x, _QUANTILES, axis=axis)
    for q, v in zip(_QUANTILES, qs):
        out[f"q{int(round(q * 100)):02d}"] = v
    return out


def _numeric_stats(x: np.ndarray) -> dict[str, list]:
    """Per-dimension statistics of ``x`` [N, ...] (LeRobot's ``get_feature_stats`` with axis 0)."""
    return {k: np.asarray(v).reshape(-1).tolist() for k, v in _stats(x.reshape(x.shape[0], -1), 0).items()}


def _num_image_samples(n: int) -> int:
    """How many of an episode's ``n`` frames LeRobot samples for image statistics
    (``compute_stats.estimate_num_samples``): all up to 100, then ``n ** 0.75`` (177 at 1000 frames),
    at most 10 000."""
    return max(min(n, 100), min(int(n**0.75), 10_000))


def _image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel statistics in [0, 1] of uint8 frames [N, 3, H, W], shape [3, 1, 1] (as LeRobot's
    ``compute_episode_stats``): over the frames LeRobot samples (:func:`_num_image_samples`, evenly
    spaced) and all their pixels; ``count`` is the number of sampled *images*, as LeRobot's
    ``get_feature_stats`` counts them, so that ``aggregate_stats`` weighs our episodes like its own.

    Examples:
        >>> frames = np.zeros((1000, 3, 8, 8), np.uint8)
        >>> _image_stats(frames)["count"].tolist(), _image_stats(frames[:40])["count"].tolist()
        ([177], [40])
    """
    n = frames.shape[0]
    idx = np.round(np.linspace(0, n - 1, _num_image_samples(n))).astype(int)
    s = _stats(frames[idx].transpose(1, 0, 2, 3).reshape(3, -1).T, 0)
    s["count"] = np.array([len(idx)])  # images, not pixels (images x H x W)
    return {k: v if k == "count" else (v / 255.0).reshape(3, 1, 1) for k, v in s.items()}


def _aggregate_image_stats(per_episode: list[dict[str, np.ndarray]]) -> dict[str, list]:
    """LeRobot's ``aggregate_feature_stats``: pooled mean/std, min/max, quantile envelopes."""
    counts = np.array([s["count"][0] for s in per_episode], dtype=np.float64)[:, None, None, None]
    means = np.stack([s["mean"] for s in per_episode])
    var = np.stack([s["std"] ** 2 for s in per_episode])
    mean = (means * counts).sum(0) / counts.sum()
    std = np.sqrt(((var + (means - mean) ** 2) * counts).sum(0) / counts.sum())
    out = {
        "min": np.min([s["min"] for s in per_episode], axis=0),
        "max": np.max([s["max"] for s in per_episode], axis=0),
        "mean": mean,
        "std": std,
        "count": np.array([int(counts.sum())]),
    }
    for q in _QUANTILES:
        name = f"q{int(round(q * 100)):02d}"
        values = np.stack([s[name] for s in per_episode])
        out[name] = values.min(0) if q <= 0.5 else values.max(0)
    return {k: v.tolist() for k, v in out.items()}


# ---------------------------------------------------------------------------- export
def _task_strings(manifest: Mapping, max_task_id: int, task_text: str) -> tuple[list[str], list[str]]:
    """(names, strings) indexed by task_id, covering 0..max_task_id (LeRobot looks tasks up by row)."""
    by_id = task_names(manifest)
    n = max([max_task_id, *by_id]) + 1
    names = [by_id.get(i, f"task_{i}") for i in range(n)]
    if _is_collected(manifest):
        # the suite's registry holds the instructions of collected tasks
        from tclewm_rl.envs import get_task

        suite = str(manifest.get("suite", ""))
        instructions = [get_task(suite, names[i]).language if i in by_id else "" for i in range(n)]
    else:
        # imported datasets store them by task_id beside manifest["tasks"]
        instructions = list(manifest.get("instructions") or [])
    if task_text == "name" or not any(instructions):
        return names, list(names)
    strings = [instructions[i] if i < len(instructions) and instructions[i] else names[i] for i in range(n)]
    if len(set(strings)) != len(strings):  # LeRobot keys tasks by their string: they must be unique
        strings = [f"{s} ({names[i]})" if strings.count(s) > 1 else s for i, s in enumerate(strings)]
    return names, strings


def _state_layout(ds: DemoDataset) -> tuple[list, list[str]]:
    keys = [k for k in K.PROPRIO_KEYS if k in ds.proprio_keys]
    keys += sorted((k for k in ds.proprio_keys if k not in K.PROPRIO_KEYS), key=key_to_str)
    names = []
    for key in keys:
        group = key[1]
        n = math.prod(ds.schema[key_to_str(key)]["shape"])
        comps = _COMPONENTS.get(group)
        names += [f"{group}.{comps[i] if comps and len(comps) == n else i}" for i in range(n)]
    return keys, names


class _VideoFileWriter:
    """Episodes of one camera, back to back in one MP4 file (LeRobot's v3 layout)."""

    def __init__(self, path: Path, codec: VideoCodec, fps: Fraction, gop: int, height: int, width: int):
        av = _av()
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its config banner on stderr otherwise
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.container = av.open(str(path), "w")
        options = {**codec.options, "crf": str(codec.crf), "g": str(gop)}
        self.stream = self.container.add_stream(codec.encoder, rate=fps, options=options)
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, codec.pix_fmt
        self.fps = fps
        self.num_frames = 0
        self.bytes = 0

    def write(self, frames: np.ndarray) -> None:
        """frames: uint8 [L, H, W, 3] RGB."""
        av = _av()
        for img in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = self.num_frames
            frame.time_base = 1 / self.fps
            self._mux(self.stream.encode(frame))
            self.num_frames += 1

    def _mux(self, packets) -> None:
        for p in packets:
            self.bytes += p.size
            self.container.mux(p)

    def close(self) -> None:
        self._mux(self.stream.encode())
        self.container.close()


class _ParquetFiles:
    """Rows appended episode by episode into data/chunk-*/file-*.parquet (episodes never split)."""

    def __init__(self, root: Path, template: str, limit_mb: int, chunks_size: int):
        self.root, self.template, self.limit, self.chunks_size = root, template, limit_mb * 1e6, chunks_size
        self.chunk, self.file = 0, 0
        self.writer = None
        self.bytes = 0

    def write(self, table) -> tuple[int, int]:
        _, pq = _pq()
        size = table.nbytes
        if self.writer is not None and self.bytes + size > self.limit:
            self.close()
            self.chunk, self.file = _next_file(self.chunk, self.file, self.chunks_size)
        if self.writer is None:
            path = self.root / self.template.format(chunk_index=self.chunk, file_index=self.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(str(path), table.schema, compression="snappy")
            self.bytes = 0
        self.writer.write_table(table)  # one row group per episode, as LeRobot writes
        self.bytes += size
        return self.chunk, self.file

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def _next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    return (chunk + 1, 0) if file == chunks_size - 1 else (chunk, file + 1)


def _column(pa, x: np.ndarray):
    """[N] -> scalar column, [N, d] -> fixed-size list column (datasets' Sequence(length=d))."""
    if x.ndim == 1:
        return pa.array(x)
    flat = pa.array(np.ascontiguousarray(x).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, x.shape[1])


def export_lerobot(
    dataset: DemoDataset | str | os.PathLike,
    out: str | os.PathLike,
    *,
    config: LeRobotExportConfig | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Write a dataset in the LeRobot v3.0 layout (see the module docstring for the mapping).

    Args:
        dataset: a :class:`DemoDataset` or its directory.
        out: the dataset folder to create (``meta/``, ``data/``, ``videos/``).
        config: codec, fps, task strings, file sizes (:class:`LeRobotExportConfig`).
        overwrite: replace an existing LeRobot dataset at ``out``.

    Returns:
        ``out``.
    """
    cfg = config or LeRobotExportConfig()
    pa, pq = _pq()
    av = _av()
    codec = cfg.codec
    if codec.encoder not in av.codecs_available:
        raise DatasetError(
            f"this FFmpeg build (PyAV {av.__version__}) has no {codec.encoder!r} encoder for "
            f"--video-codec {cfg.video_codec}; choose another of {sorted(VIDEO_CODECS)}"
        )
    ds = dataset if isinstance(dataset, DemoDataset) else DemoDataset.open(dataset)
    if ds.num_episodes == 0:
        raise DatasetError(f"dataset {ds.path} is empty (0 episodes); nothing to export")
    manifest = ds.manifest
    fps_value = cfg.fps or float((manifest.get("env_config") or {}).get("control_hz", 20.0))
    fps = Fraction(fps_value).limit_denominator(1001)
    views = [k[1] for k in ds.pixel_keys]
    for view in views:
        _, h, w = ds.schema[key_to_str((K.PIXELS, view))]["shape"]
        if not codec.lossless and (h % 2 or w % 2):
            raise DatasetError(
                f"pixels/{view} is {h}x{w}: {cfg.video_codec} (YUV 4:2:0) needs even sizes; "
                "use --video-codec lossless"
            )
    state_keys, state_names = _state_layout(ds)
    flags = [f for f in (*_FLAGS, K.REWARD) if key_to_str((K.NEXT, f)) in ds.schema]
    privileged = (
        [k for k in ds.keys if isinstance(k, tuple) and k[0] == K.PRIVILEGED] if cfg.privileged else []
    )
    task_ids = ds.episode_task_ids
    task_names, task_strings = _task_strings(manifest, int(task_ids.max()), cfg.task_text)
    out = Path(out)
    tmp = _prepare_output(out, overwrite=overwrite, marker=INFO_PATH, what="LeRobot dataset")
    try:
        _write_lerobot(
            ds, tmp, cfg, codec, fps, views, state_keys, state_names, flags, privileged,
            task_names, task_strings, progress,
        )  # fmt: skip
        _commit_output(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _write_lerobot(ds, root, cfg, codec, fps, views, state_keys, state_names, flags, privileged,
                   task_names, task_strings, progress):  # fmt: skip
    pa, pq = _pq()
    manifest = ds.manifest
    fps_f = float(fps)
    data_files = _ParquetFiles(root, DATA_PATH, cfg.data_files_size_in_mb, cfg.chunks_size)
    videos: dict[str, _VideoFileWriter] = {}
    video_pos: dict[str, tuple[int, int]] = {v: (0, 0) for v in views}
    video_info: dict[str, dict] = {}
    episodes: list[dict] = []
    columns_all: dict[str, list[np.ndarray]] = {}
    image_stats: dict[str, list] = {v: [] for v in views}
    first_index = 0
    bar = tqdm(total=ds.num_frames, desc="export lerobot", unit="frame", disable=not progress)
    for e in range(ds.num_episodes):
        ep = ds.episode(e).clone()  # one episode from the memory map into RAM
        n = ep.shape[0]
        task = int(ep[K.TASK_ID][0])
        cols: dict[str, np.ndarray] = {ACTION: ep[K.ACTION].numpy().astype(np.float32)}
        if state_keys:
            cols[STATE] = torch.cat([ep[k].reshape(n, -1) for k in state_keys], -1).numpy()
        for key in privileged:
            cols[PRIVILEGED_PREFIX + key[1]] = ep[key].reshape(n, -1).numpy()
        for f in flags:
            cols[f"next.{f}"] = ep[(K.NEXT, f)].reshape(n).numpy()
        cols["timestamp"] = (np.arange(n) / fps_f).astype(np.float32)
        cols["frame_index"] = np.arange(n, dtype=np.int64)
        cols["episode_index"] = np.full(n, e, dtype=np.int64)
        cols["index"] = np.arange(first_index, first_index + n, dtype=np.int64)
        cols["task_index"] = np.full(n, task, dtype=np.int64)
        table = pa.table({name: _column(pa, x) for name, x in cols.items()})
        chunk, file = data_files.write(table)
        row: dict[str, Any] = {
            "episode_index": e,
            "tasks": [task_strings[task]],
            "length": n,
            "data/chunk_index": chunk,
            "data/file_index": file,
            "dataset_from_index": first_index,
            "dataset_to_index": first_index + n,
        }
        stats = {name: _numeric_stats(x) for name, x in cols.items()}
        for view in views:
            frames = ep[(K.PIXELS, view)].numpy()  # [L, 3, H, W]
            writer = videos.get(view)
            limit = cfg.video_files_size_in_mb * 1e6
            if writer is not None and writer.bytes >= limit:
                writer.close()
                video_pos[view] = _next_file(*video_pos[view], cfg.chunks_size)
                writer = None
            if writer is None:
                c, f = video_pos[view]
                path = root / VIDEO_PATH.format(video_key=IMAGES_PREFIX + view, chunk_index=c, file_index=f)
                writer = videos[view] = _VideoFileWriter(path, codec, fps, cfg.gop, *frames.shape[2:])
            start = writer.num_frames
            writer.write(frames.transpose(0, 2, 3, 1))
            c, f = video_pos[view]
            vkey = IMAGES_PREFIX + view
            row[f"videos/{vkey}/chunk_index"] = c
            row[f"videos/{vkey}/file_index"] = f
            row[f"videos/{vkey}/from_timestamp"] = start / fps_f
            row[f"videos/{vkey}/to_timestamp"] = (start + n) / fps_f
            s = _image_stats(frames)
            image_stats[view].append(s)
            stats[vkey] = {k: v.tolist() for k, v in s.items()}
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
        for feature, st in stats.items():
            for name, value in st.items():
                row[f"stats/{feature}/{name}"] = value
        episodes.append(row)
        for name, x in cols.items():
            columns_all.setdefault(name, []).append(x)
        first_index += n
        bar.update(n)
    bar.close()
    data_files.close()
    for view, writer in videos.items():
        writer.close()
        video_info[view] = _probe_video(root / VIDEO_PATH.format(
            video_key=IMAGES_PREFIX + view, chunk_index=0, file_index=0), cfg, codec)  # fmt: skip

    # features, in LeRobot's spelling (shape tuples as lists, names or None)
    features: dict[str, dict] = {}
    for view in views:
        _, h, w = ds.schema[key_to_str((K.PIXELS, view))]["shape"]
        features[IMAGES_PREFIX + view] = {
            "dtype": "video",
            "shape": [h, w, 3],
            "names": ["height", "width", "channels"],
            "info": video_info[view],
        }
    features[ACTION] = {"dtype": "float32", "shape": [ds.schema[K.ACTION]["shape"][0]], "names": None}
    if features[ACTION]["shape"] == [len(ACTION_NAMES)]:
        features[ACTION]["names"] = list(ACTION_NAMES)
    if state_keys:
        dtype = str(columns_all[STATE][0].dtype)
        features[STATE] = {"dtype": dtype, "shape": [len(state_names)], "names": state_names}
    for key in privileged:
        d = columns_all[PRIVILEGED_PREFIX + key[1]][0]
        features[PRIVILEGED_PREFIX + key[1]] = {"dtype": str(d.dtype), "shape": [d.shape[1]], "names": None}
    for f in flags:
        features[f"next.{f}"] = {"dtype": str(columns_all[f"next.{f}"][0].dtype), "shape": [1], "names": None}
    features["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    for name in ("frame_index", "episode_index", "index", "task_index"):
        features[name] = {"dtype": "int64", "shape": [1], "names": None}

    # meta/episodes: one file (LeRobot rolls it over at 100 MB; ours are far below)
    _write_episodes(pa, pq, root / EPISODES_PATH.format(chunk_index=0, file_index=0), episodes)
    _write_tasks(pa, pq, root / TASKS_PATH, task_strings)
    stats_all = {name: _numeric_stats(np.concatenate(xs)) for name, xs in columns_all.items()}
    for view in views:
        stats_all[IMAGES_PREFIX + view] = _aggregate_image_stats(image_stats[view])
    _write_json(root / STATS_PATH, stats_all)
    source = manifest.get("source")
    robot_type = cfg.robot_type or manifest.get("robot_type")
    if robot_type is None and (
        source == "collect" or (isinstance(source, Mapping) and source.get("kind") == "collect")
    ):
        robot_type = "kinova_jaco_parallel_gripper"
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": ds.num_episodes,
        "total_frames": ds.num_frames,
        "total_tasks": len(task_strings),
        "chunks_size": cfg.chunks_size,
        "data_files_size_in_mb": cfg.data_files_size_in_mb,
        "video_files_size_in_mb": cfg.video_files_size_in_mb,
        "fps": int(fps) if fps.denominator == 1 else float(fps),
        "splits": {"train": f"0:{ds.num_episodes}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if views else None,
        "features": features,
    }
    _write_json(root / INFO_PATH, info)
    sidecar = {
        "format": "tclewm-lerobot-export",
        "repo_id": cfg.repo_id,
        "suite": manifest.get("suite", ""),
        "task_names": task_names,
        "env_config": manifest.get("env_config", {}),
        "state": {key_to_str(k): ds.schema[key_to_str(k)]["shape"] for k in state_keys},
        "privileged_shapes": {key_to_str(k): ds.schema[key_to_str(k)]["shape"] for k in privileged},
        "video_codec": cfg.video_codec,
        "source_dataset": str(ds.path),
        "split": manifest.get("split", {}).get("assignment", []),
    }
    _write_json(root / SIDECAR_PATH, sidecar)


def _probe_video(path: Path, cfg: LeRobotExportConfig, codec: VideoCodec) -> dict:
    """``features[...]["info"]`` as LeRobot's ``get_video_info`` writes it, from the file itself."""
    av = _av()
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        info = {
            "video.height": s.height,
            "video.width": s.width,
            "video.codec": s.codec_context.codec.canonical_name,
            "video.pix_fmt": s.pix_fmt,
            "video.is_depth_map": False,
            "video.fps": int(s.base_rate) if s.base_rate.denominator == 1 else float(s.base_rate),
            "video.channels": 3,
            "video.g": cfg.gop,
            "video.crf": codec.crf,
            "has_audio": False,
        }
    return info


def _write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=4))


def _write_episodes(pa, pq, path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    names = list(rows[0])
    for r in rows[1:]:
        names += [k for k in r if k not in names]
    pq.write_table(pa.table({k: [r.get(k) for r in rows] for k in names}), str(path))


def _write_tasks(pa, pq, path: Path, tasks: Sequence[str]) -> None:
    """``meta/tasks.parquet`` as ``pandas.DataFrame({"task_index": ...}, index=Index(tasks, name="task"))
    .to_parquet()`` writes it (LeRobot >= 0.5): columns task_index, task; pandas metadata makes the
    ``task`` column the index when pandas reads it back (what LeRobot's ``load_tasks`` expects)."""
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(list(tasks))})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            },
        ],  # fmt: skip
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],  # fmt: skip
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, str(path))


# ---------------------------------------------------------------------------- import
def read_lerobot_info(root: str | os.PathLike) -> dict:
    """Read and check ``root/meta/info.json`` of a LeRobot v3 dataset.

    Raises:
        DatasetError: for a v1/v2 dataset (with the conversion command), or a missing/unusable info.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"LeRobot dataset folder {root} does not exist")
    path = root / INFO_PATH
    if not path.exists():
        legacy = [
            p
            for p in ("meta/episodes.jsonl", "meta/tasks.jsonl", "meta_data/info.json")
            if (root / p).exists()
        ]
        hint = f" (it has {legacy}: a LeRobot v1/v2 layout)" if legacy else ""
        raise DatasetError(f"{root} is not a LeRobot dataset: {path} not found{hint}")
    try:
        info = read_json(path, shape={"features?": dict}, root=root, what="LeRobot info")
    except (UnreadableFileError, UnsafeFileError) as err:
        raise DatasetError(str(err)) from None
    version = str(info.get("codebase_version", "?"))
    major = version.lstrip("v").split(".")[0]
    if major != "3":
        convert = (
            " Convert it with LeRobot first: python -m lerobot.scripts.convert_dataset_v21_to_v30 "
            "--repo-id=<its repo id> (needs a v2.1 dataset)."
            if major == "2"
            else ""
        )
        raise DatasetError(
            f"{root} is a LeRobot {version} dataset; this importer reads codebase_version v3.x only.{convert}"
        )
    if version != CODEBASE_VERSION:
        logger.warning("%s has codebase_version %s; reading it as %s", root, version, CODEBASE_VERSION)
    missing = [k for k in ("fps", "features") if k not in info]
    if missing:
        raise DatasetError(f"{path} lacks {missing}; every LeRobot v3.0 info.json has them")
    return info


def _camera_features(info: Mapping) -> dict[str, str]:
    """feature key -> camera name for every image/video feature."""
    out = {}
    for key, ft in info["features"].items():
        if ft.get("dtype") in ("video", "image"):
            out[key] = key.removeprefix(IMAGES_PREFIX)
    return out


def resolve_camera_map(cameras: Sequence[str], camera_map: Mapping[str, str] | None = None) -> dict[str, str]:
    """Which dataset camera becomes which of our views.

    Args:
        cameras: the dataset's camera names (``observation.images.<name>``).
        camera_map: ``{dataset camera: our view}``, e.g. ``{"front": "agentview"}``; the other
            cameras map by name (``agentview``, ``wrist``) or by LeRobot's LIBERO names
            (:data:`CAMERA_ALIASES`).

    Returns:
        ``{dataset camera: view}`` for the cameras that map (the rest are not imported).

    Examples:
        >>> resolve_camera_map(["image", "image2"])
        {'image': 'agentview', 'image2': 'wrist'}
        >>> resolve_camera_map(["front", "wrist", "side"], {"front": "agentview"})
        {'front': 'agentview', 'wrist': 'wrist'}
    """
    camera_map = dict(camera_map or {})
    unknown = sorted(set(camera_map) - set(cameras))
    if unknown:
        raise DatasetError(
            f"--camera-map names {unknown}, which the dataset does not have; its cameras are {list(cameras)}"
        )
    bad = {k: v for k, v in camera_map.items() if v not in K.CAMERAS}
    if bad:
        raise DatasetError(f"--camera-map targets {bad} must be our views {list(K.CAMERAS)}")
    out = dict(camera_map)
    for cam in cameras:
        if cam in out:
            continue
        view = cam if cam in K.CAMERAS else CAMERA_ALIASES.get(cam)
        if view is not None and view not in out.values():
            out[cam] = view
    taken = list(out.values())
    dup = sorted({v for v in taken if taken.count(v) > 1})
    if dup:
        raise DatasetError(f"views {dup} are mapped from several cameras ({out}); map each view once")
    if not out:
        raise DatasetError(
            f"none of the dataset's cameras {list(cameras)} maps to our views {list(K.CAMERAS)}; "
            "name them with --camera-map, e.g. --camera-map "
            + " ".join(f"{c}={v}" for c, v in zip(cameras, K.CAMERAS))
        )
    return {cam: out[cam] for cam in cameras if cam in out}


def split_state_names(names: Any, dim: int) -> dict[tuple[str, str], list[int]]:
    """Split ``observation.state`` by its ``names`` into our proprio keys.

    ``"<group>.<component>"`` names go to ``("proprio", group)`` (ours: ee_pos, ee_quat,
    gripper_qpos, joint_pos, joint_vel), undotted names together to ``("proprio", "state")``.

    Examples:
        >>> split_state_names(["ee_pos.x", "ee_pos.y", "ee_pos.z", "gripper_qpos.0", "roll"], 5)
        {('proprio', 'ee_pos'): [0, 1, 2], ('proprio', 'gripper_qpos'): [3], ('proprio', 'state'): [4]}
        >>> split_state_names({"motors": ["a", "b"]}, 2)
        {('proprio', 'state'): [0, 1]}
    """
    if isinstance(names, Mapping):  # LeRobot also writes {"motors": [...]} / {"axes": [...]}
        names = [n for v in names.values() for n in (v if isinstance(v, list) else [v])]
    if not isinstance(names, list) or len(names) != dim or not all(isinstance(n, str) for n in names):
        if names is not None:
            logger.warning(
                "observation.state names %s do not match its %d entries; keeping it whole", names, dim
            )
        return {(K.PROPRIO, "state"): list(range(dim))}
    out: dict[tuple[str, str], list[int]] = {}
    for i, name in enumerate(names):
        group = name.split(".", 1)[0] if "." in name else "state"
        out.setdefault((K.PROPRIO, group), []).append(i)
    return out


def _read_table(path: Path):
    if not path.exists():
        raise DatasetError(f"{path} is missing; the LeRobot dataset is incomplete (re-download it)")
    try:
        return read_parquet(path)  # refuses a pyarrow with CVE-2023-47248 (it unpickles column types)
    except ImportError:
        raise
    except Exception as err:  # pyarrow raises ArrowInvalid, OSError, ... for a damaged file
        raise DatasetError(f"{path} is not a readable parquet file ({err})") from err


def _dataset_file(root: Path, template: str, what: str, **fields) -> Path:
    """``root / template.format(**fields)`` for a path template of ``meta/info.json`` (``data_path``,
    ``video_path``): only the named fields (no attribute or index lookups), and a path that stays in
    ``root``."""
    if not isinstance(template, str):
        raise DatasetError(f"{root / INFO_PATH}: {what} is {template!r}, not a path template")
    try:
        parsed = [(f, spec) for _, f, spec, _ in string.Formatter().parse(template) if f is not None]
    except ValueError as err:
        msg = f"{root / INFO_PATH}: {what} {template!r} is not a path template ({err})"
        raise DatasetError(msg) from None
    unknown = [f for f, spec in parsed if f not in fields or "{" in (spec or "")]
    if unknown:
        raise DatasetError(
            f"{root / INFO_PATH}: {what} {template!r} uses {unknown}; a LeRobot path template uses only "
            f"{sorted(fields)}"
        )
    try:
        return inside(
            root, template.format(**fields), what=f"{root / INFO_PATH}: {what}",
            hint="a LeRobot dataset's files lie inside its folder",
        )  # fmt: skip
    except UnsafeFileError as err:
        raise UnsafeDatasetError(str(err)) from None


def read_lerobot_tasks(root: str | os.PathLike) -> dict[int, str]:
    """``meta/tasks.parquet`` -> {task_index: task}, for every v3.0 variant.

    LeRobot writes a pandas frame indexed by the task string: 0.4.x leaves the index unnamed (the
    column is ``__index_level_0__``), 0.5+ names it ``task``.
    """
    path = Path(root) / TASKS_PATH
    if not path.exists():
        raise DatasetError(f"{path} is missing; every LeRobot v3.0 dataset has one (task strings)")
    table = _read_table(path)
    cols = table.column_names
    meta = table.schema.pandas_metadata or {}
    candidates = [
        "task",
        "__index_level_0__",
        *[c for c in meta.get("index_columns", []) if isinstance(c, str)],
    ]
    text = next((c for c in candidates if c in cols), None)
    if "task_index" not in cols or text is None:
        raise DatasetError(f"{path} has columns {cols}; expected task_index and task (or __index_level_0__)")
    rows = table.select(["task_index", text]).to_pylist()
    return {int(r["task_index"]): str(r[text]) for r in rows}


def read_lerobot_episodes(root: str | os.PathLike) -> list[dict]:
    """Rows of ``meta/episodes/*/*.parquet`` (without the ``stats/`` columns), by episode index."""
    root = Path(root)
    files = sorted((root / EPISODES_DIR).rglob("*.parquet"))
    if not files:
        raise DatasetError(
            f"{root / EPISODES_DIR} holds no parquet files; a LeRobot v3.0 dataset lists its episodes there"
        )
    rows = []
    for f in files:
        table = _read_table(f)
        table = table.select([c for c in table.column_names if not c.startswith("stats/")])
        rows += table.to_pylist()
    for need in ("episode_index", "length"):
        if any(need not in r for r in rows):
            raise DatasetError(f"{root / EPISODES_DIR}: episode rows lack the column {need!r}")
    rows.sort(key=lambda r: int(r["episode_index"]))
    return rows


def _as_array(column, n: int) -> np.ndarray:
    """An arrow column of scalars or (fixed-size) lists -> numpy [n] or [n, d]."""
    import pyarrow as pa

    col = column.combine_chunks() if hasattr(column, "combine_chunks") else column
    if (
        pa.types.is_list(col.type)
        or pa.types.is_fixed_size_list(col.type)
        or pa.types.is_large_list(col.type)
    ):
        values = col.flatten().to_numpy(zero_copy_only=False)
        return values.reshape(n, -1) if n else values.reshape(0, 0)
    return col.to_numpy(zero_copy_only=False)


class _VideoStream:
    """Sequential decoding of one MP4 with PyAV; frames are addressed by their index in the file."""

    def __init__(self, path: Path):
        if not path.exists():
            raise DatasetError(f"video {path} is missing; the LeRobot dataset is incomplete (re-download it)")
        self.path = path
        self.container = None
        self._open()

    def _open(self):
        av = _av()
        self.close()
        try:
            self.container = av.open(str(self.path))
            stream = self.container.streams.video[0]
        except (av.error.FFmpegError, IndexError) as err:
            raise DatasetError(f"video {self.path} cannot be opened ({err})") from err
        stream.thread_type = "AUTO"
        self._frames = self.container.decode(stream)
        self.next_index = 0

    def read(self, indices: np.ndarray) -> np.ndarray:
        """uint8 [len(indices), H, W, 3] RGB frames at the given (file) frame indices."""
        if len(indices) and int(indices.min()) < self.next_index:
            self._open()  # going back: LeRobot files may hold episodes out of order
        wanted = {int(i) for i in indices}
        got: dict[int, np.ndarray] = {}
        last = int(indices.max()) if len(indices) else -1
        while self.next_index <= last:
            try:
                frame = next(self._frames)
            except StopIteration:
                raise DatasetError(
                    f"video {self.path} ends after {self.next_index} frames but frame {last} is needed "
                    "(episode timestamps beyond the video); the file is truncated or the metadata wrong"
                ) from None
            if self.next_index in wanted:
                got[self.next_index] = frame.to_ndarray(format="rgb24")
            self.next_index += 1
        return np.stack([got[int(i)] for i in indices])

    def close(self):
        if self.container is not None:
            self.container.close()
            self.container = None


def _resize(frames: np.ndarray, size: int, flip: str) -> torch.Tensor:
    """uint8 [L, H, W, 3] -> uint8 [L, 3, size, size] (cv2 INTER_AREA), flipped as asked."""
    import cv2

    if flip in ("vertical", "both"):
        frames = frames[:, ::-1]
    if flip in ("horizontal", "both"):
        frames = frames[:, :, ::-1]
    if frames.shape[1:3] != (size, size):
        frames = np.stack(
            [cv2.resize(np.ascontiguousarray(f), (size, size), interpolation=cv2.INTER_AREA) for f in frames]
        )
    return torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).contiguous()


def _decode_images(column, path: Path, key: str) -> np.ndarray:
    """An ``image`` feature column (struct {bytes, path}, PNG/JPEG) -> uint8 [L, H, W, 3] RGB."""
    import cv2

    out = []
    for item in column.to_pylist():
        data = item.get("bytes") if isinstance(item, dict) else item
        img = None if data is None else cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise DatasetError(f"{path}: a frame of {key} holds no decodable PNG/JPEG bytes")
        out.append(img[..., ::-1])
    return np.stack(out)


def import_lerobot(
    src: str | os.PathLike,
    out: str | os.PathLike,
    *,
    image_size: int = 64,
    camera_map: Mapping[str, str] | None = None,
    image_flip: str = "none",
    suite: str | None = None,
    overwrite: bool = False,
    val_fraction: float = 0.1,
    split_seed: int = 0,
    progress: bool = True,
) -> DemoDataset:
    """A LeRobot v3.0 dataset on disk -> a new :class:`DemoDataset` at ``out``.

    Args:
        src: the LeRobot dataset folder (holding ``meta/info.json``), e.g. a Hugging Face snapshot.
        image_size: frames are resized to ``image_size x image_size`` (``cv2.INTER_AREA``).
        camera_map: ``{dataset camera: our view}`` (see :func:`resolve_camera_map`).
        image_flip: ``"none"``, ``"vertical"``, ``"horizontal"`` or ``"both"``. LeRobot's LIBERO
            releases are already upright (LeRobot turns the simulator's frames by 180 degrees to
            match them: ``processor/env_processor.py``), so they need ``"none"``.
        suite: suite name for the manifest (default: the exporter's, else ``"lerobot"``).

    Raises:
        DatasetError: a v1/v2 dataset, missing files or features, unmappable cameras.
    """
    if image_size < 1:
        raise ValueError(f"{image_size=} must be >= 1")
    if image_flip not in ("none", "vertical", "horizontal", "both"):
        raise ValueError(f"{image_flip=} must be 'none', 'vertical', 'horizontal' or 'both'")
    root = Path(src)
    info = read_lerobot_info(root)
    features = info["features"]
    if ACTION not in features:
        raise DatasetError(
            f"{root / INFO_PATH} has no 'action' feature (features: {sorted(features)}); "
            "a world model needs the actions"
        )
    cameras = _camera_features(info)
    if not cameras:
        raise DatasetError(
            f"{root} has no image or video feature (features: {sorted(features)}); pixels are needed"
        )
    mapping = resolve_camera_map(list(cameras.values()), camera_map)
    cam_keys = {key: mapping[name] for key, name in cameras.items() if name in mapping}
    dropped_cams = sorted(set(cameras.values()) - set(mapping))
    if dropped_cams:
        logger.warning("cameras %s map to none of our views and are not imported", dropped_cams)
    video_keys = [k for k in cam_keys if features[k]["dtype"] == "video"]
    if video_keys and not info.get("video_path"):
        raise DatasetError(f"{root / INFO_PATH} has video features {video_keys} but no video_path template")
    tasks = read_lerobot_tasks(root)
    episodes = read_lerobot_episodes(root)
    for key in video_keys:
        need = [f"videos/{key}/chunk_index", f"videos/{key}/file_index", f"videos/{key}/from_timestamp"]
        lacking = [c for c in need if any(c not in r for r in episodes)]
        if lacking:
            raise DatasetError(
                f"{root / EPISODES_DIR}: episode rows lack {lacking}, needed to find the frames"
            )
    fps = float(info["fps"])
    sidecar_path = root / SIDECAR_PATH
    try:
        sidecar = (
            read_json(sidecar_path, shape=dict, root=root, what="sidecar") if sidecar_path.exists() else {}
        )
    except (UnreadableFileError, UnsafeFileError) as err:
        raise DatasetError(str(err)) from None
    state_groups = (
        split_state_names(features[STATE].get("names"), int(math.prod(features[STATE]["shape"])))
        if STATE in features
        else {}
    )
    used = {ACTION, STATE, *cam_keys, "timestamp", "frame_index", "episode_index", "index", "task_index"}
    used |= {f"next.{f}" for f in (*_FLAGS, K.REWARD)} | {ENV_STATE}
    used |= {k for k in features if k.startswith(PRIVILEGED_PREFIX)}
    dropped = sorted(k for k in features if k not in used and k not in cameras)
    if dropped:
        logger.warning("features %s have no place in our dataset and are not imported", dropped)
    n_tasks = max(tasks) + 1 if tasks else 0
    task_strings = [tasks.get(i, f"task_{i}") for i in range(n_tasks)]
    names = sidecar.get("task_names") if len(sidecar.get("task_names") or []) == n_tasks else task_strings
    env_config = {
        **(sidecar.get("env_config") or {}),
        "image_size": image_size,
        "cameras": sorted(set(cam_keys.values())),
        "control_hz": fps,
    }
    source = {
        "kind": "lerobot",
        "path": str(root.resolve()),
        "codebase_version": info.get("codebase_version"),
        "robot_type": info.get("robot_type"),
        "camera_map": {cameras[k]: v for k, v in cam_keys.items()},
        "image_flip": image_flip,
        "state_names": features.get(STATE, {}).get("names"),
        "dropped_features": dropped + [IMAGES_PREFIX + c for c in dropped_cams],
    }
    out = Path(out)
    tmp = _prepare_output(out, overwrite=overwrite, marker=MANIFEST_NAME, what="tclewm dataset")
    total = sum(int(r["length"]) for r in episodes)
    try:
        ds = DemoDataset.create(
            tmp,
            capacity=max(total, 1),
            val_fraction=val_fraction,
            split_seed=split_seed,
            info={
                "suite": suite or sidecar.get("suite") or "lerobot",
                "tasks": list(names),
                "instructions": task_strings,
                "env_config": env_config,
                "source": source,
            },
        )
        _import_episodes(ds, root, info, episodes, cam_keys, state_groups, image_size, image_flip, progress)
        del ds  # release the memory maps before the folder moves
        _commit_output(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return DemoDataset.open(out)


def _import_episodes(ds, root, info, episodes, cam_keys, state_groups, image_size, image_flip, progress):
    features = info["features"]
    fps = float(info["fps"])
    data_template = info.get("data_path") or DATA_PATH
    by_file: dict[tuple[int, int], list[dict]] = {}
    for r in episodes:
        loc = (int(r.get("data/chunk_index", 0)), int(r.get("data/file_index", 0)))
        by_file.setdefault(loc, []).append(r)
    streams: dict[Path, _VideoStream] = {}
    batch: list[TensorDict] = []
    batch_info: list[dict] = []
    warned_done = False
    bar = tqdm(total=sum(int(r["length"]) for r in episodes), desc="import lerobot", unit="frame",
               disable=not progress)  # fmt: skip
    try:
        for (chunk, file), rows in sorted(by_file.items()):
            path = _dataset_file(root, data_template, "data_path", chunk_index=chunk, file_index=file)
            table = _read_table(path)
            lacking = [c for c in (ACTION, "episode_index") if c not in table.column_names]
            if lacking:
                raise DatasetError(f"{path} lacks the columns {lacking} (it has {table.column_names})")
            ep_col = table.column("episode_index").to_numpy()
            frame_col = (
                table.column("frame_index").to_numpy() if "frame_index" in table.column_names else None
            )
            for r in rows:
                e = int(r["episode_index"])
                sel = np.flatnonzero(ep_col == e)
                if frame_col is not None:
                    sel = sel[np.argsort(frame_col[sel], kind="stable")]
                n = len(sel)
                if n != int(r["length"]):
                    raise DatasetError(
                        f"{path} holds {n} frames of episode {e} but meta/episodes says length {r['length']}"
                    )
                t = table.take(sel)
                td = TensorDict({}, batch_size=[n])
                td.set(K.ACTION, torch.from_numpy(_as_array(t.column(ACTION), n).astype(np.float32)))
                if STATE in t.column_names:
                    state = _as_array(t.column(STATE), n).reshape(n, -1)
                    for key, idx in state_groups.items():
                        td.set(key, torch.from_numpy(np.ascontiguousarray(state[:, idx], dtype=np.float32)))
                for name in t.column_names:
                    if name.startswith(PRIVILEGED_PREFIX) or name == ENV_STATE:
                        sub = name.removeprefix(PRIVILEGED_PREFIX).removeprefix("observation.")
                        value = _as_array(t.column(name), n).reshape(n, -1).astype(np.float32)
                        td.set((K.PRIVILEGED, sub), torch.from_numpy(value))
                if "task_index" in t.column_names:
                    task = _as_array(t.column("task_index"), n).reshape(n).astype(np.int64)
                    if (task != task[0]).any():
                        raise DatasetError(
                            f"episode {e} changes task_index mid-episode ({sorted(set(task.tolist()))}); "
                            "our datasets hold one task per episode"
                        )
                else:
                    task = np.zeros(n, dtype=np.int64)
                td.set(K.TASK_ID, torch.from_numpy(task))
                last = torch.arange(n).eq(n - 1).unsqueeze(-1)
                if "next.done" in t.column_names and not warned_done:
                    theirs = torch.from_numpy(_as_array(t.column("next.done"), n).reshape(n, 1).astype(bool))
                    if not torch.equal(theirs, last):
                        logger.warning(
                            "the dataset's next.done is not True exactly at each episode's last frame "
                            "(episode %d); ('next', 'done') is set from the episode boundaries",
                            e,
                        )
                        warned_done = True
                td.set((K.NEXT, K.DONE), last)
                for f in (*_FLAGS[1:], K.REWARD):
                    if f"next.{f}" in t.column_names:
                        v = _as_array(t.column(f"next.{f}"), n).reshape(n, 1)
                        td.set((K.NEXT, f), torch.from_numpy(v.astype(np.float32 if f == K.REWARD else bool)))
                ts = (
                    _as_array(t.column("timestamp"), n).reshape(n).astype(np.float64)
                    if "timestamp" in t.column_names
                    else np.arange(n) / fps
                )
                for key, view in cam_keys.items():
                    if features[key]["dtype"] == "video":
                        vpath = _dataset_file(
                            root, info["video_path"], "video_path", video_key=key,
                            chunk_index=int(r[f"videos/{key}/chunk_index"]),
                            file_index=int(r[f"videos/{key}/file_index"]),
                        )  # fmt: skip
                        if vpath not in streams:
                            streams[vpath] = _VideoStream(vpath)
                        # LeRobot decodes frame t of an episode at from_timestamp + timestamp[t]
                        idx = np.round((float(r[f"videos/{key}/from_timestamp"]) + ts) * fps).astype(np.int64)
                        frames = streams[vpath].read(idx)
                    else:
                        if key not in t.column_names:
                            raise DatasetError(f"{path} lacks the image column {key!r}")
                        frames = _decode_images(t.column(key), path, key)
                    td.set((K.PIXELS, view), _resize(frames, image_size, image_flip))
                batch.append(td)
                batch_info.append({"lerobot_episode_index": e, "tasks": list(r.get("tasks") or [])})
                bar.update(n)
                if sum(b.shape[0] for b in batch) >= 2048:
                    ds.append_episodes(batch, episode_info=batch_info)
                    batch, batch_info = [], []
        ds.append_episodes(batch, episode_info=batch_info, status="complete")
    finally:
        bar.close()
        for s in streams.values():
            s.close()
