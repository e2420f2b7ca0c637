"""The MLP head of CortexBench in the BC trainer (``--head mlp``), beside the DiT flow-matching head.

The frozen encoder's visual tokens come from the same token cache as for the DiT head (one encoder
pass per dataset and encoder); the MLP reads, per view, the CLS token of each of the last
``frames`` frames (the frame itself and the ones before it in its episode; the episode's first frame
fills the history, as CortexBench's embedding buffer does) and the dataset's proprio entries, and is
trained with :class:`~tclewm_rl.losses.MLPBCLoss` on the frame's own action (a chunk of one).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from tclewm_rl import keys
from tclewm_rl.modules.mlp_policy import CORTEXBENCH_HIDDEN, FRAME_EMBEDDINGS, MLPBCPolicy, make_mlp_bc_policy

__all__ = ["stack_index", "StackedFrameData", "build_mlp_policy", "cls_embeddings"]


def stack_index(lengths: torch.Tensor, offsets: torch.Tensor, frames: int) -> torch.Tensor:
    """Rows of the last ``frames`` frames of every frame, oldest first, clamped at the episode start.

    Examples:
        >>> stack_index(torch.tensor([3, 2]), torch.tensor([0, 3]), 3).tolist()
        [[0, 0, 0], [0, 0, 1], [0, 1, 2], [3, 3, 3], [3, 3, 4]]
    """
    lengths = torch.as_tensor(lengths, dtype=torch.long)
    offsets = torch.as_tensor(offsets, dtype=torch.long)
    ep = torch.repeat_interleave(torch.arange(lengths.numel()), lengths)
    row = torch.arange(int(lengths.sum()))
    back = torch.arange(frames - 1, -1, -1)  # [K]: frames - 1, ..., 0 steps back
    return torch.maximum(row[:, None] - back[None], offsets[ep][:, None])


def cls_embeddings(tokens: torch.Tensor, num_views: int) -> torch.Tensor:
    """Per-view CLS tokens of pooled visual tokens ``[N, V·(1+g²), C]`` -> ``[N, V·C]`` (views in order)."""
    per_view = tokens.shape[1] // num_views
    if per_view * num_views != tokens.shape[1]:
        raise ValueError(f"{tokens.shape[1]} visual tokens do not split into {num_views} views")
    return tokens[:, ::per_view][:, :num_views].reshape(tokens.shape[0], -1)


class StackedFrameData:
    """Per-frame samples for the MLP head: stacked frame embeddings, proprio and the frame's action.

    The same interface as :class:`~tclewm_rl.trainers.bc.BCData` (``rows``, ``inputs``, :meth:`get`,
    :meth:`sample`); ``keys.ACTION_CHUNK`` [B, 1, A] is there too, for the validation's action MSE.
    """

    def __init__(self, dataset, embeddings: torch.Tensor, proprio_keys: list, *, frames: int):
        from tclewm_rl.trainers.bc import BCData

        n = dataset.num_frames
        if embeddings.shape[0] != n or embeddings.ndim != 2:
            raise ValueError(f"embeddings must be [N={n}, D], got {tuple(embeddings.shape)}")
        data = dataset.data
        self.actions = data.get(keys.ACTION).to(torch.float32).clone()
        if not torch.isfinite(self.actions).all():
            raise ValueError(f"dataset {dataset.path} has non-finite actions; fix the data")
        self.task_ids = data.get(keys.TASK_ID).reshape(n).to(torch.long).clone()
        self.proprio_keys = list(proprio_keys)
        self.proprio = {k: data.get(k).to(torch.float32).reshape(n, -1).clone() for k in self.proprio_keys}
        self.inputs = embeddings  # [N, D]
        self.index = stack_index(dataset.episode_lengths, dataset.episode_offsets, frames)  # [N, K]
        self.rows = {s: BCData._rows(dataset, s) for s in ("train", "val")}
        if self.rows["train"].numel() == 0:
            self.rows["train"] = BCData._rows(dataset, "all")

    def get(self, rows: torch.Tensor) -> TensorDict:
        td = TensorDict(
            {
                FRAME_EMBEDDINGS: self.inputs[self.index[rows]].to(torch.float32),  # [B, K, D]
                keys.TASK_ID: self.task_ids[rows],
                keys.ACTION: self.actions[rows],
                keys.ACTION_CHUNK: self.actions[rows].unsqueeze(1),
            },
            [rows.numel()],
        )
        for k, v in self.proprio.items():
            td.set(k, v[rows])
        return td

    def sample(self, batch_size: int, split: str = "train") -> TensorDict:
        rows = self.rows[split]
        if rows.numel() == 0:
            raise ValueError(f"the {split!r} split has no frames")
        return self.get(rows[torch.randint(rows.numel(), (batch_size,))])

    def feature_stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std of the unstandardised MLP inputs over the train frames (mjrl's in_shift/in_scale)."""
        rows = self.rows["train"]
        total, total_sq, count = None, None, 0
        for chunk in rows.split(4096):
            td = self.get(chunk)
            x = torch.cat(
                [td[FRAME_EMBEDDINGS].reshape(chunk.numel(), -1), *(td[k] for k in self.proprio_keys)], -1
            )
            x = x.double()
            total = x.sum(0) if total is None else total + x.sum(0)
            total_sq = x.pow(2).sum(0) if total_sq is None else total_sq + x.pow(2).sum(0)
            count += chunk.numel()
        mean = total / count
        std = (total_sq / count - mean.pow(2)).clamp_min(0).sqrt()
        return mean.float(), std.float()


def build_mlp_policy(
    dataset, tokens: torch.Tensor, cameras: tuple[str, ...], stats: dict, *, frames: int
) -> tuple[MLPBCPolicy, StackedFrameData]:
    """The MLP policy and its data from cached visual tokens ``[N, V·(1+g²), C]`` of ``dataset``."""
    proprio_keys = list(dataset.proprio_keys)
    emb = cls_embeddings(tokens, len(cameras))
    data = StackedFrameData(dataset, emb, proprio_keys, frames=frames)
    mean, std = data.feature_stats()
    policy = make_mlp_bc_policy(
        embed_dim=emb.shape[-1], proprio_dims=[data.proprio[k].shape[-1] for k in proprio_keys],
        action_mean=stats["mean"], action_std=stats["std"], feature_mean=mean, feature_std=std,
        frames=frames, hidden=CORTEXBENCH_HIDDEN, cameras=cameras, proprio_keys=proprio_keys,
    )  # fmt: skip
    return policy, data
