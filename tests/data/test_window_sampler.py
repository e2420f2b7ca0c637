"""WindowSampler: [B, T] windows with frame skip on SliceSampler."""

from __future__ import annotations

import pytest
import torch

from tclewm_rl import keys as K
from tclewm_rl.data import DatasetError, DemoDataset, WindowConfig, WindowSampler, window_table


@pytest.mark.parametrize(("T", "k"), [(4, 4), (3, 2), (1, 1)])
def test_windows_match_raw_rows(dataset, T, k):
    sampler = WindowSampler(
        dataset, WindowConfig(batch_size=32, num_frames=T, frame_skip=k, split="all", seed=0)
    )
    batch = sampler.sample()
    assert batch.batch_size == torch.Size([32, T])
    assert (
        batch[K.PIXELS_AGENTVIEW].shape == (32, T, 3, 16, 16)
        and batch[K.PIXELS_AGENTVIEW].dtype == torch.uint8
    )
    assert batch[K.PIXELS_WRIST].shape == (32, T, 3, 16, 16)
    assert batch[K.ACTION].shape == (32, T, k * K.ACTION_DIM)
    assert batch[K.JOINT_POS].shape == (32, T, 6) and batch[K.TASK_ID].shape == (32, T)
    data, offsets, lengths = dataset.data, dataset.episode_offsets, dataset.episode_lengths
    for b in range(32):
        ep = int(batch[K.EPISODE][b, 0])
        assert (batch[K.EPISODE][b] == ep).all(), "a window crosses an episode boundary"
        s0 = int(batch[K.STEP][b, 0])
        assert batch[K.STEP][b].tolist() == [s0 + t * k for t in range(T)]
        assert s0 + T * k <= int(lengths[ep]), "the last frame's actions run past the episode end"
        row0 = int(offsets[ep]) + s0
        frames = torch.arange(T) * k + row0
        assert torch.equal(batch[K.PIXELS_WRIST][b], data[K.PIXELS_WRIST][frames])
        assert torch.equal(batch[K.EE_POS][b], data[K.EE_POS][frames])
        raw = data[K.ACTION][row0 : row0 + T * k]  # [T*k, 7]
        assert torch.equal(batch[K.ACTION][b], raw.reshape(T, k * K.ACTION_DIM))
        if k > 1:  # the second action block entry of frame 0 is the raw action of step s0 + 1
            assert torch.equal(batch[K.ACTION][b, 0, K.ACTION_DIM : 2 * K.ACTION_DIM], raw[1])


def test_action_stats_match_the_stacked_layout(dataset):
    sampler = WindowSampler(dataset, WindowConfig(batch_size=8, frame_skip=3, num_frames=2, split="all"))
    mean, std = sampler.action_stats()
    assert mean.shape == std.shape == (3 * K.ACTION_DIM,)
    torch.testing.assert_close(mean[K.ACTION_DIM : 2 * K.ACTION_DIM], dataset.stats["action"]["mean"])


def test_split_separation(dataset):
    val = set(dataset.split("val").tolist())
    train_sampler = WindowSampler(dataset, WindowConfig(batch_size=64, split="train", seed=1))
    val_sampler = WindowSampler(dataset, WindowConfig(batch_size=64, split="val", seed=1))
    for _ in range(5):
        assert val.isdisjoint(train_sampler.sample()[K.EPISODE].unique().tolist())
        assert set(val_sampler.sample()[K.EPISODE].unique().tolist()) <= val


def test_without_replacement_visits_every_window_once(dataset):
    cfg = WindowConfig(batch_size=10, split="train", replacement=False, seed=0)
    sampler = WindowSampler(dataset, cfg)
    starts = window_table(
        dataset.episode_lengths, dataset.episode_offsets, dataset.split("train"), cfg.raw_len
    )
    assert sampler.num_windows == starts.numel()
    seen = []
    batches = list(sampler)
    assert len(batches) == len(sampler) == -(-starts.numel() // 10)
    for b in batches:
        rows = dataset.episode_offsets[b[K.EPISODE][:, 0]] + b[K.STEP][:, 0]
        seen += rows.tolist()
    assert sorted(seen) == starts.tolist()
    drop = WindowSampler(
        dataset, WindowConfig(batch_size=10, split="train", replacement=False, drop_last=True)
    )
    assert all(b.shape[0] == 10 for b in drop) and len(drop) == starts.numel() // 10


def test_with_replacement_is_uniform_over_windows_and_seeded(dataset):
    cfg = WindowConfig(batch_size=256, split="all", seed=3)
    a, b = WindowSampler(dataset, cfg).sample(), WindowSampler(dataset, cfg).sample()
    assert torch.equal(a[K.STEP], b[K.STEP]) and torch.equal(a[K.EPISODE], b[K.EPISODE])
    sampler = WindowSampler(dataset, cfg)
    eps = torch.cat([sampler.sample()[K.EPISODE][:, 0] for _ in range(40)])
    windows = (dataset.episode_lengths - cfg.raw_len + 1).clamp_min(0).float()
    expected = windows / windows.sum()
    freq = torch.bincount(eps, minlength=dataset.num_episodes).float() / eps.numel()
    # 10240 draws: the per-episode frequency follows the window count (not 1 / num_episodes)
    torch.testing.assert_close(freq, expected, atol=0.02, rtol=0)


def test_bad_configs(tmp_path, dataset):
    with pytest.raises(ValueError, match="frame_skip=0"):
        WindowConfig(frame_skip=0)
    with pytest.raises(ValueError, match="split='test'"):
        WindowConfig(split="test")
    with pytest.raises(DatasetError, match="long enough"):
        WindowSampler(dataset, WindowConfig(num_frames=10, frame_skip=4, split="all"))
    with pytest.raises(DatasetError, match="no entries"):
        WindowSampler(dataset, WindowConfig(pixel_keys=[("pixels", "overhead")], split="all"))
    with pytest.raises(TypeError, match="unknown WindowConfig fields"):
        WindowSampler(dataset, batch_sise=3)
    empty = DemoDataset.create(tmp_path / "empty", capacity=10)
    with pytest.raises(DatasetError, match="empty"):
        WindowSampler(empty)
