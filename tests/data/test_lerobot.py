"""LeRobot v3.0 export and import: round trips, TorchRL's reader offline, a hand-written dataset, refusals."""

from __future__ import annotations

import json
import runpy
import shutil
import subprocess
import sys
from pathlib import Path

import av
import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from data_synth import make_episode

from tclewm_rl import keys as K
from tclewm_rl.data import DatasetError, DemoDataset, export_lerobot, import_lerobot
from tclewm_rl.data import lerobot as L

ROOT = Path(__file__).resolve().parents[2]
FLAGS = [(K.NEXT, f) for f in (K.DONE, K.TERMINATED, K.TRUNCATED, K.SUCCESS, K.REWARD)]
NON_PIXEL = [K.ACTION, *K.PROPRIO_KEYS, K.TASK_ID, K.EPISODE, K.STEP, *FLAGS, (K.PRIVILEGED, "object_pose")]


def _smooth_episode(n, task, seed, size=32):
    """An episode whose frames are smooth (a moving blob on a gradient), as a codec expects."""
    ep = make_episode(n, task, image_size=size, seed=seed)
    yy, xx = np.mgrid[0:size, 0:size]
    for view, phase in ((K.PIXELS_AGENTVIEW, 0.0), (K.PIXELS_WRIST, 1.5)):
        frames = np.empty((n, 3, size, size), np.uint8)
        for t in range(n):
            cx, cy = size / 2 + size / 4 * np.cos(0.2 * t + phase), size / 2 + size / 4 * np.sin(0.2 * t)
            blob = 200 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * (size / 8) ** 2))
            frames[t] = np.stack([blob + 30, 4 * xx + 20, 4 * yy + 20 + 0 * blob]).clip(0, 255)
        ep.set(view, torch.from_numpy(frames))
    return ep


@pytest.fixture
def smooth(tmp_path):
    ds = DemoDataset.create(
        tmp_path / "smooth",
        capacity=200,
        info={"suite": "toy", "tasks": ["reach", "push"], "instructions": ["reach the cube", "push it"],
              "env_config": {"image_size": 32, "control_hz": 20.0}},
    )  # fmt: skip
    ds.append_episodes([_smooth_episode(12 + 3 * i, i % 2, i) for i in range(3)], status="complete")
    return ds


def _assert_same(a: DemoDataset, b: DemoDataset, keys):
    assert a.episode_lengths.tolist() == b.episode_lengths.tolist()
    for key in keys:
        x, y = a.data[key], b.data[key]
        assert x.dtype == y.dtype and torch.equal(x, y), key


def test_lossless_round_trip_is_exact(tmp_path, dataset):
    # random-noise frames: the hardest case for a codec, so exactness here means the setting is lossless
    out = export_lerobot(dataset, tmp_path / "lr", config=L.LeRobotExportConfig(video_codec="lossless"))
    back = import_lerobot(out, tmp_path / "back", image_size=16)
    assert back.schema == dataset.schema
    _assert_same(dataset, back, [*NON_PIXEL, K.PIXELS_AGENTVIEW, K.PIXELS_WRIST])
    m = back.manifest
    assert m["tasks"] == ["a", "b"] and m["suite"] == "toy" and m["env_config"]["control_hz"] == 20.0
    assert m["source"]["kind"] == "lerobot" and m["status"] == "complete"
    DemoDataset.open(tmp_path / "back", verify="full")


def test_lossy_round_trip_within_codec_error(tmp_path, smooth):
    out = export_lerobot(smooth, tmp_path / "lr", progress=False)  # default: h264, yuv420p
    back = import_lerobot(out, tmp_path / "back", image_size=32, progress=False)
    _assert_same(smooth, back, NON_PIXEL)
    assert back.manifest["instructions"] == ["reach the cube", "push it"]
    for view in (K.PIXELS_AGENTVIEW, K.PIXELS_WRIST):
        err = (smooth.data[view].float() - back.data[view].float()).abs()
        assert 0 < err.mean() < 3.0 and err.max() < 60, (view, err.mean(), err.max())


def test_layout_follows_lerobot_v3(tmp_path, smooth):
    out = export_lerobot(smooth, tmp_path / "lr", progress=False)
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 45, 2)
    assert info["splits"] == {"train": "0:3"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    feats = info["features"]
    cam = feats["observation.images.wrist"]
    assert cam["dtype"] == "video" and cam["shape"] == [32, 32, 3] and cam["info"]["video.codec"] == "h264"
    assert feats["observation.state"]["names"][:4] == ["ee_pos.x", "ee_pos.y", "ee_pos.z", "ee_quat.w"]
    assert feats["observation.state"]["shape"] == [3 + 4 + 2 + 6 + 6]
    assert feats["action"]["names"] == L.ACTION_NAMES and feats["next.done"]["dtype"] == "bool"
    for f in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert feats[f]["shape"] == [1]
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert data.column("index").to_pylist() == list(range(45))
    assert data.column("timestamp").to_numpy()[:2].tolist() == [0.0, np.float32(0.05)]
    assert pa.types.is_fixed_size_list(data.schema.field("action").type)
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["length"] for e in eps] == [12, 15, 18] and eps[1]["tasks"] == ["push it"]
    assert [e["dataset_from_index"] for e in eps] == [0, 12, 27]
    key = "videos/observation.images.agentview"
    assert [e[f"{key}/from_timestamp"] for e in eps] == [0.0, 0.6, 1.35] and eps[2][
        f"{key}/to_timestamp"
    ] == 2.25
    assert np.asarray(eps[0]["stats/observation.images.agentview/mean"]).shape == (3, 1, 1)
    stats = json.loads((out / "meta/stats.json").read_text())
    assert {"min", "max", "mean", "std", "count", "q01", "q99"} <= set(stats["action"])
    assert stats["action"]["count"] == [45]
    np.testing.assert_allclose(stats["action"]["mean"], smooth.data[K.ACTION].double().mean(0), rtol=1e-6)
    # meta/tasks.parquet as LeRobot >= 0.5 reads it (lerobot.datasets.io_utils.load_tasks): a pandas frame
    # indexed by the task string, with a task_index column
    pd = pytest.importorskip("pandas")
    tasks = pd.read_parquet(out / "meta/tasks.parquet")
    assert list(tasks.index) == ["reach the cube", "push it"] and tasks.loc["push it"].task_index == 1
    # data/ as LeRobot loads it: datasets' parquet loader cast to the features of info.json
    # (lerobot.datasets.feature_utils.get_hf_features_from_features)
    hf = pytest.importorskip("datasets")
    hf_features = hf.Features(
        {
            k: hf.Value(ft["dtype"])
            if ft["shape"] == [1]
            else hf.Sequence(hf.Value(ft["dtype"]), length=ft["shape"][0])
            for k, ft in feats.items()
            if ft["dtype"] != "video"
        }
    )
    files = [str(out / "data/chunk-000/file-000.parquet")]
    frames = hf.load_dataset("parquet", data_files=files, features=hf_features, split="train",
                             cache_dir=str(tmp_path / "hf_cache"))  # fmt: skip
    assert frames.num_rows == 45 and frames[0]["action"] == smooth.data[K.ACTION][0].tolist()
    with av.open(str(out / "videos/observation.images.wrist/chunk-000/file-000.mp4")) as c:
        assert c.streams.video[0].frames in (0, 45) and sum(1 for _ in c.decode(video=0)) == 45


def _torchrl_reader(out: Path, tmp_path: Path, monkeypatch, repo_id: str):
    """TorchRL's LeRobotExperienceReplay on ``out``, through a local Hugging Face cache, offline."""
    hub = pytest.importorskip("huggingface_hub")
    datasets = pytest.importorskip("datasets")
    pytest.importorskip("torchcodec")  # frame decoding of TorchRL's VideoClipRef
    from torchrl.data.datasets import LeRobotExperienceReplay

    # the cache layout snapshot_download resolves offline: refs/main -> snapshots/<commit>/
    cache = tmp_path / "hf" / "hub"
    repo = cache / ("datasets--" + repo_id.replace("/", "--"))
    commit = "0" * 40
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(commit)
    shutil.copytree(out, repo / "snapshots" / commit)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(hub.constants, "HF_HUB_OFFLINE", True)  # read at import time
    monkeypatch.setattr(hub.constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(datasets.config, "HF_DATASETS_CACHE", tmp_path / "hf" / "datasets")
    monkeypatch.setattr(datasets.config, "HF_HUB_OFFLINE", True)
    return LeRobotExperienceReplay(repo_id, root=tmp_path / "torchrl", download=True, batch_size=4)


def test_torchrl_reader_opens_the_export_offline(tmp_path, monkeypatch, dataset):
    """An independent reader: TorchRL's LeRobotExperienceReplay gets our actions, boundaries, frames."""
    out = export_lerobot(dataset, tmp_path / "lr", config=L.LeRobotExportConfig(video_codec="lossless"))
    rb = _torchrl_reader(out, tmp_path, monkeypatch, "local/toy")
    data = rb.storage._storage
    assert len(rb) == dataset.num_frames
    assert torch.equal(data["action"], dataset.data[K.ACTION])
    assert torch.equal(data["episode"], dataset.data[K.EPISODE])  # same episode boundaries
    assert torch.equal(data["frame"], dataset.data[K.STEP])
    assert torch.equal(data["next", "done"], dataset.data[K.NEXT, K.DONE])
    state = torch.cat([dataset.data[k] for k in K.PROPRIO_KEYS], -1)
    assert torch.equal(data["observation", "state"], state)
    for view in K.CAMERAS:
        frames = data["observation", "image", view].decode()  # torchcodec, uint8 [N, 3, H, W]
        assert torch.equal(frames, dataset.data[K.PIXELS, view])
    assert data.get("language_instruction").tolist()[:1] == ["a"]  # task strings joined on task_index
    assert rb.sample()["action"].shape == (4, 7)


def test_files_roll_over_at_their_size_limits(tmp_path, monkeypatch, dataset):
    cfg = L.LeRobotExportConfig(video_codec="lossless", chunks_size=2)
    cfg.data_files_size_in_mb = cfg.video_files_size_in_mb = 1e-6  # a new file for every episode
    out = export_lerobot(dataset, tmp_path / "lr", config=cfg, progress=False)
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    locs = [(e["data/chunk_index"], e["data/file_index"]) for e in eps]
    assert locs == [(i // 2, i % 2) for i in range(dataset.num_episodes)]  # chunks of chunks_size files
    assert all(e["videos/observation.images.wrist/from_timestamp"] == 0.0 for e in eps)
    assert len(list((out / "videos/observation.images.wrist").rglob("*.mp4"))) == dataset.num_episodes
    back = import_lerobot(out, tmp_path / "back", image_size=16, progress=False)
    _assert_same(dataset, back, [*NON_PIXEL, K.PIXELS_AGENTVIEW, K.PIXELS_WRIST])
    data = _torchrl_reader(out, tmp_path, monkeypatch, "local/rolled").storage._storage
    assert torch.equal(data["action"], dataset.data[K.ACTION])
    assert torch.equal(data["observation", "image", "wrist"].decode(), dataset.data[K.PIXELS_WRIST])


# ---------------------------------------------------------------------------- a dataset in LeRobot's layout
def _write_video(path: Path, frames: np.ndarray, fps: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264rgb", rate=fps, options={"crf": "0", "g": "2"})
        s.width, s.height, s.pix_fmt = frames.shape[2], frames.shape[1], "rgb24"
        for img in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def write_lerobot_dataset(root: Path, *, task_column="task", storage="video", version="v3.0"):
    """One task, two episodes (5 and 7 frames), cameras front/wrist, a named 10-D state: written by
    hand from LeRobot's format definition (lerobot/datasets/utils.py, dataset_writer.py)."""
    fps, lengths, h, w = 10, [5, 7], 24, 32
    g = np.random.default_rng(0)
    n = sum(lengths)
    frames = {cam: g.integers(0, 256, (n, h, w, 3), dtype=np.uint8) for cam in ("front", "wrist")}
    state = g.standard_normal((n, 10)).astype(np.float32)
    action = g.uniform(-1, 1, (n, 7)).astype(np.float32)
    names = [
        "ee_pos.x",
        "ee_pos.y",
        "ee_pos.z",
        "gripper_qpos.0",
        "gripper_qpos.1",
        "x",
        "y",
        "z",
        "roll",
        "yaw",
    ]
    cam_ft = {"dtype": storage, "shape": [h, w, 3], "names": ["height", "width", "channel"]}
    if storage == "video":
        cam_ft["info"] = {
            "video.fps": fps,
            "video.codec": "h264",
            "video.pix_fmt": "rgb24",
            "has_audio": False,
        }
    features = {
        "observation.images.front": cam_ft,
        "observation.images.wrist": cam_ft,
        "observation.state": {"dtype": "float32", "shape": [10], "names": names},
        "action": {"dtype": "float32", "shape": [7], "names": None},
        "next.success": {"dtype": "bool", "shape": [1], "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": [3], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    info = {
        "codebase_version": version, "robot_type": "panda", "total_episodes": 2, "total_frames": n,
        "total_tasks": 1, "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200,
        "fps": fps, "splits": {"train": "0:2"}, "data_path": L.DATA_PATH,
        "video_path": L.VIDEO_PATH if storage == "video" else None, "features": features,
    }  # fmt: skip
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info))
    ep_index = np.repeat([0, 1], lengths)
    frame_index = np.concatenate([np.arange(k) for k in lengths])
    cols = {
        "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(state.reshape(-1)), 10),
        "action": pa.array(list(action)),  # a variable-length list column, as older writers made
        "next.success": pa.array(frame_index == np.repeat(np.array(lengths) - 1, lengths)),
        "observation.environment_state": pa.array(list(state[:, :3] * 2)),
        "timestamp": pa.array((frame_index / fps).astype(np.float32)),
        "frame_index": pa.array(frame_index),
        "episode_index": pa.array(ep_index),
        "index": pa.array(np.arange(n)),
        "task_index": pa.array(np.zeros(n, np.int64)),
    }
    if storage == "image":
        for cam, f in frames.items():
            pngs = [{"bytes": cv2.imencode(".png", img[..., ::-1])[1].tobytes(), "path": None} for img in f]
            cols[f"observation.images.{cam}"] = pa.array(pngs)
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(pa.table(cols), root / "data/chunk-000/file-000.parquet")
    episodes = {
        "episode_index": [0, 1], "tasks": [["stack the cups"]] * 2, "length": lengths,
        "data/chunk_index": [0, 0], "data/file_index": [0, 0],
        "dataset_from_index": [0, 5], "dataset_to_index": [5, n],
        "meta/episodes/chunk_index": [0, 0], "meta/episodes/file_index": [0, 0],
        "stats/action/mean": [action[:5].mean(0).tolist(), action[5:].mean(0).tolist()],
    }  # fmt: skip
    if storage == "video":
        for cam, f in frames.items():
            _write_video(root / L.VIDEO_PATH.format(video_key=f"observation.images.{cam}", chunk_index=0,
                                                     file_index=0), f, fps)  # fmt: skip
            key = f"videos/observation.images.{cam}"
            episodes |= {f"{key}/chunk_index": [0, 0], f"{key}/file_index": [0, 0],
                         f"{key}/from_timestamp": [0.0, 0.5], f"{key}/to_timestamp": [0.5, 1.2]}  # fmt: skip
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    pq.write_table(pa.table(episodes), root / "meta/episodes/chunk-000/file-000.parquet")
    # LeRobot writes tasks with pandas: 0.4.x leaves the index unnamed (__index_level_0__), 0.5+ names it
    tasks = pa.table({"task_index": [0], task_column: ["stack the cups"]})
    pq.write_table(tasks, root / "meta/tasks.parquet")
    return {"frames": frames, "state": state, "action": action, "lengths": lengths}


@pytest.mark.parametrize(
    "task_column,storage", [("task", "video"), ("__index_level_0__", "video"), ("task", "image")]
)
def test_import_handwritten_lerobot_dataset(tmp_path, task_column, storage):
    src = write_lerobot_dataset(tmp_path / "theirs", task_column=task_column, storage=storage)
    ds = import_lerobot(
        tmp_path / "theirs",
        tmp_path / "ours",
        image_size=24,
        camera_map={"front": "agentview"},
        progress=False,
    )
    assert ds.episode_lengths.tolist() == [5, 7] and ds.episode_task_ids.tolist() == [0, 0]
    assert ds.manifest["instructions"] == ["stack the cups"] and ds.manifest["tasks"] == ["stack the cups"]
    assert ds.manifest["source"]["camera_map"] == {"front": "agentview", "wrist": "wrist"}
    assert torch.equal(ds.data[K.ACTION], torch.from_numpy(src["action"]))
    state = torch.from_numpy(src["state"])
    assert torch.equal(ds.data[K.EE_POS], state[:, :3]) and torch.equal(
        ds.data[K.GRIPPER_QPOS], state[:, 3:5]
    )
    assert torch.equal(ds.data[K.PROPRIO, "state"], state[:, 5:])  # unmatched names: kept under their own key
    assert torch.equal(
        ds.data[K.PRIVILEGED, "environment_state"], state[:, :3] * 2
    )  # sim state: not an input
    done = ds.data[K.NEXT, K.DONE].flatten().tolist()
    assert done == [False] * 4 + [True] + [False] * 6 + [True]
    assert ds.data[K.NEXT, K.SUCCESS].flatten().tolist() == done
    for cam, view in (("front", K.AGENTVIEW), ("wrist", K.WRIST)):
        expected = torch.stack([torch.from_numpy(cv2.resize(f, (24, 24), interpolation=cv2.INTER_AREA))
                                for f in src["frames"][cam]]).permute(0, 3, 1, 2)  # fmt: skip
        assert torch.equal(ds.data[K.PIXELS, view], expected), cam


def test_refusals_say_what_is_missing(tmp_path):
    write_lerobot_dataset(tmp_path / "v21", version="v2.1")
    with pytest.raises(DatasetError, match=r"v2\.1 dataset.*convert_dataset_v21_to_v30"):
        import_lerobot(tmp_path / "v21", tmp_path / "o1")
    write_lerobot_dataset(tmp_path / "theirs")
    with pytest.raises(DatasetError, match=r"its cameras are \['front', 'wrist'\]"):
        import_lerobot(tmp_path / "theirs", tmp_path / "o2", camera_map={"side": "agentview"})
    # 'wrist' maps by name, 'front' does not: only wrist is imported
    ds = import_lerobot(tmp_path / "theirs", tmp_path / "o3", image_size=8, progress=False)
    assert (
        ds.pixel_keys == [K.PIXELS_WRIST]
        and "observation.images.front" in ds.manifest["source"]["dropped_features"]
    )
    with pytest.raises(DatasetError, match="none of the dataset's cameras"):
        L.resolve_camera_map(["front", "side"])
    info = json.loads((tmp_path / "theirs/meta/info.json").read_text())
    del info["features"]["action"]
    (tmp_path / "theirs/meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="no 'action' feature"):
        import_lerobot(tmp_path / "theirs", tmp_path / "o4")
    (tmp_path / "theirs/meta/tasks.parquet").unlink()
    info["features"]["action"] = {"dtype": "float32", "shape": [7], "names": None}
    (tmp_path / "theirs/meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="tasks.parquet is missing"):
        import_lerobot(tmp_path / "theirs", tmp_path / "o5")
    assert not any(p.name.startswith(".o") for p in tmp_path.iterdir())  # no temp folders left behind


def test_existing_output_and_interruption(tmp_path, monkeypatch, smooth):
    out = export_lerobot(smooth, tmp_path / "lr", progress=False)
    with pytest.raises(FileExistsError, match="--overwrite"):
        export_lerobot(smooth, out, progress=False)
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "x.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not a LeRobot dataset"):
        export_lerobot(smooth, tmp_path / "notes", overwrite=True, progress=False)
    import_lerobot(out, tmp_path / "back", image_size=32, progress=False)
    with pytest.raises(FileExistsError, match="--overwrite"):
        import_lerobot(out, tmp_path / "back", progress=False)

    # an export killed half-way (here: on the second episode's video) leaves the old output untouched
    calls = {"n": 0}
    write = L._VideoFileWriter.write

    def failing_write(self, frames):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        write(self, frames)

    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    monkeypatch.setattr(L._VideoFileWriter, "write", failing_write)
    with pytest.raises(KeyboardInterrupt):
        export_lerobot(smooth, out, overwrite=True, config=L.LeRobotExportConfig(video_codec="lossless"))
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    assert (
        json.loads((out / "meta/info.json").read_text())["features"]["observation.images.wrist"]["info"][
            "video.codec"
        ]
        == "h264"
    )
    calls["n"] = 0
    with pytest.raises(KeyboardInterrupt):
        export_lerobot(smooth, tmp_path / "fresh", config=L.LeRobotExportConfig(video_codec="lossless"))
    assert not (tmp_path / "fresh").exists()
    monkeypatch.undo()

    # an import killed half-way leaves no dataset at --out
    def failing_read(self, indices):
        raise KeyboardInterrupt

    monkeypatch.setattr(L._VideoStream, "read", failing_read)
    with pytest.raises(KeyboardInterrupt):
        import_lerobot(out, tmp_path / "back2", progress=False)
    assert not (tmp_path / "back2").exists()
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_cli_export_then_import(tmp_path, monkeypatch, capsys, smooth):
    def run(script, *args):
        cmd = [sys.executable, str(ROOT / "examples" / script), *map(str, args)]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=300)

    res = run(
        "export_lerobot.py",
        smooth.path,
        "--out",
        tmp_path / "lr",
        "--video-codec",
        "lossless",
        "--no-progress",
    )
    assert res.returncode == 0, res.stderr
    res = run(
        "import_demos.py", "--lerobot", tmp_path / "lr", "--out", tmp_path / "back", "--image-size", "32"
    )
    assert res.returncode == 0, res.stderr
    back = DemoDataset.open(tmp_path / "back")
    _assert_same(smooth, back, [*NON_PIXEL, K.PIXELS_AGENTVIEW, K.PIXELS_WRIST])
    # bad input ends in "error: ..." and a non-zero exit (in-process: a third interpreter start is slow)
    monkeypatch.setattr(sys, "argv", ["export_lerobot.py", str(smooth.path), "--out", str(tmp_path / "lr")])
    with pytest.raises(SystemExit) as exc:
        runpy.run_path(str(ROOT / "examples" / "export_lerobot.py"), run_name="__main__")
    err = capsys.readouterr().err
    assert exc.value.code == 1 and err.startswith("error:") and "--overwrite" in err, err
    monkeypatch.setattr(sys, "argv", ["export_lerobot.py", "--help"])
    with pytest.raises(SystemExit) as exc:
        runpy.run_path(str(ROOT / "examples" / "export_lerobot.py"), run_name="__main__")
    assert exc.value.code == 0


def test_helpers_and_config_validation():
    assert L.split_state_names(None, 3) == {(K.PROPRIO, "state"): [0, 1, 2]}
    assert L.split_state_names(["a"], 2) == {(K.PROPRIO, "state"): [0, 1]}  # wrong length: kept whole
    with pytest.raises(ValueError, match="video_codec"):
        L.LeRobotExportConfig(video_codec="mjpeg")
    with pytest.raises(ValueError, match="gop=0"):
        L.LeRobotExportConfig(gop=0)
    with pytest.raises(DatasetError, match="mapped from several cameras"):
        L.resolve_camera_map(["a", "b"], {"a": "wrist", "b": "wrist"})


def test_collected_subset_exports_its_task_names(tmp_path, collected_subset):
    # collected task ids index the suite's registry (close_drawer 2, pick_place_bowl 0); the same ids
    # come back from an MCAP round trip, whose dataset is no longer "collected"
    from tclewm_rl.data import export_mcap, import_mcap
    from tclewm_rl.envs import get_task

    (mcap,) = export_mcap(collected_subset, tmp_path / "subset.mcap", progress=False)
    via_mcap = import_mcap(mcap, tmp_path / "via_mcap")
    cfg = L.LeRobotExportConfig(video_codec="lossless", task_text="name")
    for ds in (collected_subset, via_mcap):
        out = export_lerobot(ds, tmp_path / f"lr_{ds.path.name}", config=cfg, progress=False)
        tasks = L.read_lerobot_tasks(out)
        assert tasks[2] == "close_drawer" and tasks[0] == "pick_place_bowl", (ds.path.name, tasks)
        sidecar = json.loads((out / L.SIDECAR_PATH).read_text())
        assert [sidecar["task_names"][i] for i in (0, 2)] == ["pick_place_bowl", "close_drawer"]
        back = import_lerobot(out, tmp_path / f"back_{ds.path.name}", image_size=64)
        assert back.episode_task_ids.tolist() == collected_subset.episode_task_ids.tolist()
        assert [back.task_names[i] for i in (0, 2)] == ["pick_place_bowl", "close_drawer"]
    # instructions: the registry's, by task id
    out = export_lerobot(
        collected_subset,
        tmp_path / "lr_text",
        config=L.LeRobotExportConfig(video_codec="lossless"),
        progress=False,
    )
    tasks = L.read_lerobot_tasks(out)
    assert tasks[2] == get_task("smoke", "close_drawer").language
    assert tasks[0] == get_task("smoke", "pick_place_bowl").language


def test_image_stats_count_the_sampled_images_as_lerobot_does(tmp_path, smooth):
    # LeRobot's get_feature_stats counts images (len of the sampled array), not pixels; its
    # estimate_num_samples keeps every frame up to 100, then n ** 0.75
    for n, sampled in [(5, 5), (100, 100), (400, 100), (1000, 177), (2000, 299)]:
        frames = np.zeros((n, 3, 4, 4), np.uint8)
        assert L._image_stats(frames)["count"].tolist() == [sampled], n
    out = export_lerobot(smooth, tmp_path / "lr", progress=False)
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    for view in ("agentview", "wrist"):
        key = f"observation.images.{view}"
        assert [e[f"stats/{key}/count"] for e in eps] == [[12], [15], [18]]
        stats = json.loads((out / "meta/stats.json").read_text())[key]
        assert stats["count"] == [45]  # 3 episodes, every frame sampled; was 45 x 32 x 32
        # the pooled mean is still the mean over every pixel of the sampled images
        pix = smooth.data[(K.PIXELS, view)].double() / 255
        np.testing.assert_allclose(np.ravel(stats["mean"]), pix.mean((0, 2, 3)), rtol=1e-9)


@pytest.mark.parametrize(
    "field, template, match",
    [
        ("data_path", "../elsewhere/file-{file_index:03d}.parquet", "leads out of"),
        ("data_path", "/tmp/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "leads out of"),
        ("data_path", "data/{chunk_index.__class__}/file-{file_index:03d}.parquet", "uses"),
        ("video_path", "../../{video_key}/file-{file_index:03d}.mp4", "leads out of"),
        ("video_path", "videos/{video_key:{chunk_index}}/x.mp4", "uses"),
    ],
)
def test_path_templates_of_info_json_stay_inside_the_dataset(tmp_path, smooth, field, template, match):
    out = export_lerobot(smooth, tmp_path / "lr", progress=False)
    info = json.loads((out / L.INFO_PATH).read_text())
    info[field] = template
    (out / L.INFO_PATH).write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=match) as err:
        import_lerobot(out, tmp_path / "back", progress=False)
    assert field in str(err.value) and str(out / L.INFO_PATH) in str(err.value)
    assert not (tmp_path / "back").exists()
