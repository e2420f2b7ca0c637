"""Windowed sampling for world-model training, built on TorchRL's ``SliceSampler``.

A window is T kept frames with frame skip k, plus the k raw actions that follow each kept frame:

    raw steps:    s, s+1, ..., s+T*k-1            (T*k consecutive steps of ONE episode)
    kept frames:  s, s+k, s+2k, ..., s+(T-1)k     -> pixels / proprio / task_id / episode [B, T, ...]
    actions:      a[s+t*k : s+(t+1)*k] stacked    -> action [B, T, k*7]

How frame skip is expressed with ``SliceSampler``: the sampler's trajectory table (the protected
``_get_stop_and_length`` hook that TorchRL's own subclasses specialise) is replaced by a table
of *windows*: one run of length exactly T*k per valid start position of every episode in the
requested split. ``SliceSampler`` with ``slice_len = T*k`` can then only return whole windows,
so (i) no window crosses an episode boundary, (ii) val episodes are never seen by a train sampler,
(iii) with replacement, windows are uniform over all start positions (stride 1, as in LeWM), and
(iv) without replacement (``SliceSamplerWithoutReplacement``) every window is visited exactly once
per epoch. The sampler returns raw row indices [B*T*k]; only the T kept frames' images are read
from the memory map (4x less pixel I/O than gathering the whole slice), the actions of all T*k
steps are read and reshaped.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDict
from torchrl.data import SliceSampler, SliceSamplerWithoutReplacement, TensorDictReplayBuffer

from tclewm_rl import keys as K
from tclewm_rl.data.dataset import DatasetError, DemoDataset

logger = logging.getLogger(__name__)


@dataclass
class WindowConfig:
    """Configuration of :class:`WindowSampler`.

    Attributes:
        batch_size: B, windows per batch.
        num_frames: T, kept frames per window (>= 1; world-model training uses h + 1 = 4).
        frame_skip: k, raw steps between two kept frames; the k actions in between are stacked.
        split: ``"train"``, ``"val"`` or ``"all"`` (episode-level split from the manifest).
        replacement: sample windows with replacement (endless) or visit each window once per epoch.
        drop_last: without replacement, drop the last, smaller batch of an epoch.
        pixel_keys: image entries to read; ``None`` = every ``("pixels", view)`` in the dataset.
        proprio_keys: proprio entries to read; ``None`` = all.
        extra_keys: further per-frame entries to read at the kept frames (e.g. ``("privileged", "x")``).
        seed: seed of the sampler's generator (``None`` = torch's global RNG).

    Examples:
        >>> from tclewm_rl.data import WindowConfig
        >>> WindowConfig(num_frames=4, frame_skip=4).raw_len  # raw steps per window: T * k
        16
        >>> WindowConfig(frame_skip=0)
        Traceback (most recent call last):
        ...
        ValueError: frame_skip=0 must be >= 1
    """

    batch_size: int = 128
    num_frames: int = 4
    frame_skip: int = 4
    split: str = "train"
    replacement: bool = True
    drop_last: bool = False
    pixel_keys: list | None = None
    proprio_keys: list | None = None
    extra_keys: list = field(default_factory=list)
    seed: int | None = None

    def __post_init__(self):
        if self.batch_size < 1:
            raise ValueError(f"batch_size={self.batch_size} must be >= 1")
        if self.num_frames < 1:
            raise ValueError(f"num_frames={self.num_frames} must be >= 1")
        if self.frame_skip < 1:
            raise ValueError(f"frame_skip={self.frame_skip} must be >= 1")
        if self.split not in ("train", "val", "all"):
            raise ValueError(f"split={self.split!r} must be 'train', 'val' or 'all'")

    @property
    def raw_len(self) -> int:
        """Raw steps covered by one window: T * k."""
        return self.num_frames * self.frame_skip


def window_table(
    lengths: torch.Tensor, offsets: torch.Tensor, episodes: torch.Tensor, raw_len: int
) -> torch.Tensor:
    """Start rows of every window of ``raw_len`` steps fully inside one of ``episodes``."""
    starts = [
        torch.arange(int(offsets[e]), int(offsets[e]) + int(lengths[e]) - raw_len + 1)
        for e in episodes.tolist()
        if int(lengths[e]) >= raw_len
    ]
    return torch.cat(starts) if starts else torch.zeros(0, dtype=torch.long)


def _plain(t: torch.Tensor) -> torch.Tensor:
    return t.as_subclass(torch.Tensor) if type(t) is not torch.Tensor else t


class _WindowRunsMixin:
    """Replace SliceSampler's trajectory discovery by a fixed table of length-``raw_len`` runs."""

    def _set_windows(self, starts: torch.Tensor, raw_len: int) -> None:
        st = starts.view(-1, 1)
        self._window_runs = (st, st + raw_len - 1, torch.full((st.shape[0],), raw_len, dtype=torch.long))

    def _get_stop_and_length(self, storage, fallback=True):
        return self._window_runs


class _WindowSliceSampler(_WindowRunsMixin, SliceSampler):
    pass


class _WindowSliceSamplerWithoutReplacement(_WindowRunsMixin, SliceSamplerWithoutReplacement):
    pass


class WindowSampler:
    """Samples [B, T] windows (frame skip k, stacked actions) from a :class:`DemoDataset`.

    Each batch is a TensorDict of batch shape [B, T] with ``("pixels", view)`` uint8
    [B, T, 3, H, W], ``("proprio", name)`` [B, T, d], ``"action"`` float32 [B, T, k*7] (the k raw,
    unnormalised actions from each kept frame on), ``"task_id"``, ``"episode"`` and ``"step"``
    int64 [B, T]. Windows never cross an episode boundary. With replacement, iteration is endless;
    without, one pass visits every window of the split exactly once.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from tclewm_rl.data import DemoDataset, WindowConfig, WindowSampler
        >>> def episode(n):
        ...     return TensorDict({"action": torch.rand(n, 7), "task_id": torch.zeros(n, dtype=torch.long),
        ...         ("pixels", "agentview"): torch.zeros(n, 3, 8, 8, dtype=torch.uint8),
        ...         ("proprio", "ee_pos"): torch.rand(n, 3),
        ...         ("next", "done"): torch.arange(n).eq(n - 1).unsqueeze(-1)}, [n])
        >>> ds = DemoDataset.create(tempfile.mkdtemp() + "/d", capacity=200, info={"suite": "toy"})
        >>> ds.append_episodes([episode(30), episode(40)])
        >>> sampler = WindowSampler(ds, WindowConfig(batch_size=8, split="all", seed=0))
        >>> batch = sampler.sample()
        >>> batch.batch_size, batch["action"].shape, batch["pixels", "agentview"].shape
        (torch.Size([8, 4]), torch.Size([8, 4, 28]), torch.Size([8, 4, 3, 8, 8]))
        >>> bool((batch["step"].diff(dim=1) == 4).all())
        True
    """

    def __init__(self, dataset: DemoDataset, cfg: WindowConfig | None = None, **overrides: Any):
        cfg = cfg or WindowConfig()
        if overrides:
            unknown = set(overrides) - set(WindowConfig.__dataclass_fields__)
            if unknown:
                raise TypeError(f"unknown WindowConfig fields {sorted(unknown)}")
            cfg = WindowConfig(**{**cfg.__dict__, **overrides})
        self.cfg = cfg
        self.dataset = dataset
        if dataset.num_episodes == 0:
            raise DatasetError(
                f"dataset {dataset.path} is empty (0 episodes); nothing to sample windows from"
            )
        episodes = dataset.split(cfg.split)
        if episodes.numel() == 0:
            raise DatasetError(
                f"split {cfg.split!r} of {dataset.path} has no episodes ({dataset.num_episodes} in total); "
                "use split='all' or a dataset with more episodes"
            )
        self.episodes = episodes
        starts = window_table(dataset.episode_lengths, dataset.episode_offsets, episodes, cfg.raw_len)
        if starts.numel() == 0:
            lengths = dataset.episode_lengths[episodes]
            raise DatasetError(
                f"no episode of split {cfg.split!r} is long enough for a window of T*k = "
                f"{cfg.num_frames}*{cfg.frame_skip} = {cfg.raw_len} steps (longest: {int(lengths.max())}); "
                "lower num_frames or frame_skip"
            )
        self.num_windows = int(starts.numel())
        common = dict(
            slice_len=cfg.raw_len,
            traj_key=K.EPISODE,
            truncated_key=None,
            init_key=None,
            strict_length=True,
            output_layout="batch_time",
        )
        if cfg.replacement:
            sampler = _WindowSliceSampler(**common)
        else:
            sampler = _WindowSliceSamplerWithoutReplacement(drop_last=cfg.drop_last, **common)
        sampler._set_windows(starts, cfg.raw_len)
        generator = torch.Generator().manual_seed(cfg.seed) if cfg.seed is not None else None
        # The buffer shares the dataset's storage (no copy); only its sampler is ours.
        self.replay_buffer = TensorDictReplayBuffer(
            storage=dataset.storage,
            sampler=sampler,
            batch_size=cfg.batch_size * cfg.raw_len,
            generator=generator,
        )
        self.sampler = sampler
        data = dataset.storage[: dataset.num_frames]
        pixel_keys = dataset.pixel_keys if cfg.pixel_keys is None else [tuple(k) for k in cfg.pixel_keys]
        proprio_keys = (
            dataset.proprio_keys if cfg.proprio_keys is None else [tuple(k) for k in cfg.proprio_keys]
        )
        frame_keys = [*pixel_keys, *proprio_keys, K.TASK_ID, K.EPISODE, K.STEP]
        frame_keys += [tuple(k) if isinstance(k, list) else k for k in cfg.extra_keys]
        missing = [k for k in frame_keys if data.get(k, None) is None]
        if missing:
            raise DatasetError(
                f"dataset {dataset.path} has no entries {missing}; stored keys: {dataset.keys}"
            )
        self.frame_keys = frame_keys
        # Plain-tensor views of the memory maps: torch.index_select on them is ~15x faster than
        # advanced indexing of a MemoryMappedTensor (1.6 vs 22 ms for 512 64x64 frames here).
        self._frames = {k: _plain(data.get(k)) for k in frame_keys}
        self._actions = _plain(data.get(K.ACTION))

    def action_stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Training-split action mean and std tiled to the stacked layout: two tensors [k*7].

        The sampler returns raw actions; z-score them with these (and keep them with the model's
        weights): ``(batch["action"] - mean) / std``.
        """
        stats = self.dataset.stats["action"]
        k = self.cfg.frame_skip
        return stats["mean"].repeat(k), stats["std"].repeat(k)

    def __len__(self) -> int:
        """Batches per epoch (without replacement); windows // B for the endless sampler."""
        full, rest = divmod(self.num_windows, self.cfg.batch_size)
        return full + int(rest > 0 and not (self.cfg.drop_last and not self.cfg.replacement))

    def sample(self) -> TensorDict:
        """One batch [B, T] (fewer rows only at the end of a without-replacement epoch)."""
        B, T, k = self.cfg.batch_size, self.cfg.num_frames, self.cfg.frame_skip
        index, _ = self.sampler.sample(self.dataset.storage, B * T * k)
        index = index[0] if isinstance(index, tuple) else index  # batch_time layout: [B, T*k]
        rows = index.reshape(-1, T * k)  # [B, T*k] consecutive rows of one episode each
        b = rows.shape[0]
        frames = rows[:, ::k].reshape(-1)  # [B*T] kept frames
        out = TensorDict({}, batch_size=[b, T])
        for key, src in self._frames.items():
            value = torch.index_select(src, 0, frames)
            out.set(key, value.reshape(b, T, *value.shape[1:]))
        actions = torch.index_select(self._actions, 0, rows.reshape(-1))  # [B*T*k, 7]
        out.set(K.ACTION, actions.reshape(b, T, k * actions.shape[-1]))
        return out

    def __iter__(self):
        if self.cfg.replacement:
            while True:
                yield self.sample()
        else:
            for _ in range(len(self)):
                yield self.sample()
