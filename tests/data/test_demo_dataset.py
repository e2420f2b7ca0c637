"""DemoDataset: on-disk layout, manifest, split/stats, validation and crash safety."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from data_synth import make_episode, make_episodes

from tclewm_rl import keys as K
from tclewm_rl.data import MANIFEST_NAME, STORAGE_DIRNAME, DatasetError, DemoDataset, split_episodes
from tclewm_rl.data.dataset import key_to_str


def test_roundtrip_layout_and_manifest(dataset, episodes):
    ds = DemoDataset.open(dataset.path, verify="full")
    assert ds.num_episodes == 8
    assert ds.episode_lengths.tolist() == [ep.shape[0] for ep in episodes]
    assert ds.num_frames == sum(ep.shape[0] for ep in episodes)
    for e, src in enumerate(episodes):
        got = ds.episode(e)
        assert torch.equal(got[K.EPISODE], torch.full((src.shape[0],), e))
        assert torch.equal(got[K.STEP], torch.arange(src.shape[0]))
        for key in (
            K.PIXELS_AGENTVIEW,
            K.PIXELS_WRIST,
            K.ACTION,
            K.EE_QUAT,
            K.JOINT_VEL,
            (K.NEXT, K.SUCCESS),
        ):
            assert torch.equal(got[key], src[key]), key
    # collector bookkeeping and the ("next", obs) mirror are not stored
    assert ("collector", "traj_ids") not in ds.keys and (K.NEXT, K.PIXELS, K.AGENTVIEW) not in ds.keys
    m = json.loads((ds.path / MANIFEST_NAME).read_text())
    assert m["suite"] == "toy" and m["status"] == "complete" and m["episodes"]["count"] == 8
    assert {"torch", "torchrl", "tensordict", "mujoco"} <= set(m["versions"])
    assert m["schema"]["pixels/agentview"] == {"shape": [3, 16, 16], "dtype": "uint8"}
    assert (ds.path / STORAGE_DIRNAME / "meta.json").exists()


def test_split_is_deterministic_stratified_and_stats_use_train_only(dataset):
    train, val = dataset.split("train"), dataset.split("val")
    assert set(train.tolist()).isdisjoint(val.tolist())
    assert sorted(train.tolist() + val.tolist()) == list(range(8))
    # every task has validation episodes
    assert set(dataset.episode_task_ids[val].tolist()) == {0, 1}
    assert split_episodes([0, 1] * 4, val_fraction=0.25, seed=0) == dataset.manifest["split"]["assignment"]
    assert split_episodes([0, 1] * 4, val_fraction=0.25, seed=1) != split_episodes(
        [0, 1] * 4, val_fraction=0.25, seed=0
    )
    rows = torch.cat(
        [
            torch.arange(int(o), int(o + n))
            for o, n in zip(dataset.episode_offsets[train], dataset.episode_lengths[train])
        ]
    )
    for key in (K.ACTION, K.JOINT_POS):
        x = dataset.data[key][rows].double()
        stats = dataset.stats[key_to_str(key)]
        torch.testing.assert_close(stats["mean"], x.mean(0).float())
        torch.testing.assert_close(stats["std"], x.std(0, correction=0).float())
    all_mean = dataset.data[K.ACTION].double().mean(0).float()
    assert not torch.allclose(dataset.stats["action"]["mean"], all_mean)


def test_nothing_overwritten_without_overwrite(tmp_path, dataset):
    with pytest.raises(FileExistsError, match="overwrite"):
        DemoDataset.create(dataset.path, capacity=10)
    assert DemoDataset.open(dataset.path).num_episodes == 8
    other = tmp_path / "not_a_dataset"
    other.mkdir()
    (other / "precious.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not a tclewm dataset"):
        DemoDataset.create(other, capacity=10, overwrite=True)
    assert (other / "precious.txt").exists()
    ds = DemoDataset.create(dataset.path, capacity=10, overwrite=True)
    assert ds.num_episodes == 0 and DemoDataset.open(dataset.path).num_episodes == 0


def test_rejects_bad_episodes(tmp_path):
    ds = DemoDataset.create(tmp_path / "d", capacity=100)
    ep = make_episode(10)
    ep[(K.NEXT, K.DONE)][-1] = False
    with pytest.raises(DatasetError, match="incomplete"):
        ds.append_episodes([ep])
    ep = make_episode(10)
    ep[(K.NEXT, K.DONE)][4] = True
    with pytest.raises(DatasetError, match="before its last step"):
        ds.append_episodes([ep])
    ds.append_episodes([make_episode(10)])
    odd = make_episode(10)
    odd.set((K.PROPRIO, "mystery"), torch.zeros(10, 2))
    with pytest.raises(DatasetError, match=r"unknown keys \['proprio/mystery'\]"):
        ds.append_episodes([odd])
    small = make_episode(10, image_size=8)
    with pytest.raises(DatasetError, match="pixels/agentview: expected"):
        ds.append_episodes([small])
    with pytest.raises(DatasetError, match="capacity"):
        ds.append_episodes([make_episode(95)])
    assert DemoDataset.open(ds.path).num_episodes == 1


def test_empty_and_missing(tmp_path):
    with pytest.raises(DatasetError, match="no dataset"):
        DemoDataset.open(tmp_path / "nothing")
    ds = DemoDataset.create(tmp_path / "empty", capacity=10)
    ds = DemoDataset.open(tmp_path / "empty")
    assert ds.num_episodes == 0
    with pytest.raises(DatasetError, match="empty"):
        _ = ds.data


def test_corrupt_manifest_and_storage(tmp_path, dataset):
    path = dataset.path
    # unknown format version
    m = json.loads((path / MANIFEST_NAME).read_text())
    (path / MANIFEST_NAME).write_text(json.dumps({**m, "format_version": 99}))
    with pytest.raises(DatasetError, match="format_version=99"):
        DemoDataset.open(path)
    (path / MANIFEST_NAME).write_text(json.dumps(m)[:-20])
    with pytest.raises(DatasetError, match="not valid JSON"):
        DemoDataset.open(path)
    (path / MANIFEST_NAME).write_text(json.dumps(m))
    # an unknown key in the storage
    extra = dict(m, schema={**m["schema"], "proprio/extra": {"shape": [1], "dtype": "float32"}})
    (path / MANIFEST_NAME).write_text(json.dumps(extra))
    with pytest.raises(DatasetError, match="extra"):
        DemoDataset.open(path)
    (path / MANIFEST_NAME).write_text(json.dumps(m))
    # corrupted episode ids
    ep_file = path / STORAGE_DIRNAME / "episode.memmap"
    raw = bytearray(ep_file.read_bytes())
    raw[8 * 30 : 8 * 31] = (5).to_bytes(8, "little")
    ep_file.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="disagrees with its manifest"):
        DemoDataset.open(path)
    raw[8 * 30 : 8 * 31] = (1).to_bytes(8, "little")
    ep_file.write_bytes(bytes(raw))
    assert DemoDataset.open(path).num_episodes == 8
    # flipped pixel byte: only the full check (CRC32) can see it
    px = path / STORAGE_DIRNAME / "pixels" / "wrist.memmap"
    raw = bytearray(px.read_bytes())
    raw[100] ^= 0xFF
    px.write_bytes(bytes(raw))
    DemoDataset.open(path)
    with pytest.raises(DatasetError, match="episode 0 .* is corrupt: CRC32"):
        DemoDataset.open(path, verify="full")
    # truncated file
    with open(px, "r+b") as f:
        f.truncate(1000)
    with pytest.raises(DatasetError, match="truncated"):
        DemoDataset.open(path)
    os.remove(px)
    with pytest.raises(DatasetError, match="missing"):
        DemoDataset.open(path)


def test_garbage_beyond_committed_frames_is_ignored_and_overwritten(tmp_path):
    """What a run killed mid-write leaves behind: rows past num_frames that no manifest describes."""
    ds = DemoDataset.create(tmp_path / "d", capacity=200)
    eps = make_episodes(3)
    ds.append_episodes(eps[:2])
    n = ds.num_frames
    # a half-written third episode in the storage, manifest untouched
    ds.storage[n : n + 7] = ds.storage[:7].apply(lambda x: torch.zeros_like(x) + 1)
    reopened = DemoDataset.open(tmp_path / "d", writable=True, verify="full")
    assert reopened.num_episodes == 2 and reopened.num_frames == n
    reopened.append_episodes(eps[2:])
    final = DemoDataset.open(tmp_path / "d", verify="full")
    assert final.num_episodes == 3
    assert torch.equal(final.episode(2)[K.ACTION], eps[2][K.ACTION])


_WRITER_SCRIPT = textwrap.dedent(
    """
    import sys, time, torch
    sys.path.insert(0, {tests!r})
    from data_synth import make_episode
    from tclewm_rl.data import DemoDataset
    path, total = sys.argv[1], int(sys.argv[2])
    try:
        ds = DemoDataset.open(path, writable=True)
    except Exception:
        ds = DemoDataset.create(path, capacity=total * 60)
    while ds.num_episodes < total:
        e = ds.num_episodes
        ds.append_episodes([make_episode(40 + e % 7, task=e % 3, image_size=48, seed=e)])
    ds.set_status("complete")
    """
)


@pytest.mark.slow  # the same guarantee with the real env: tests/collectors (CLI killed mid-collection)
def test_sigkill_mid_write_then_resume(tmp_path):
    """SIGKILL a writer process at an arbitrary moment; the dataset stays valid and resumes."""
    script = tmp_path / "writer.py"
    script.write_text(_WRITER_SCRIPT.format(tests=str(Path(__file__).parent)))
    path, total = tmp_path / "d", 12
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, str(script), str(path), str(total)], env=env)
    deadline = time.time() + 60
    while time.time() < deadline:
        try:
            if json.loads((path / MANIFEST_NAME).read_text())["episodes"]["count"] >= 3:
                break
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            pass
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed = DemoDataset.open(path, verify="full")
    assert 3 <= killed.num_episodes < total
    assert killed.manifest["status"] == "partial"
    subprocess.run([sys.executable, str(script), str(path), str(total)], env=env, check=True, timeout=120)
    final = DemoDataset.open(path, verify="full")
    assert final.num_episodes == total and final.manifest["status"] == "complete"
    for e in range(total):
        assert torch.equal(
            final.episode(e)[K.ACTION], make_episode(40 + e % 7, task=e % 3, image_size=48, seed=e)[K.ACTION]
        )
