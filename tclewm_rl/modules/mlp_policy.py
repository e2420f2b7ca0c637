"""CortexBench's behaviour-cloning policy as an option beside the flow-matching DiT head.

CortexBench (the VC-1 paper, Majumdar et al., arXiv:2303.18240; facebookresearch/eai-vc,
``cortexbench/mujoco_vc``) evaluates a frozen visual encoder by training, on its embeddings, an MLP
policy: the embeddings of the last 3 frames (oldest first; at an episode's start the first frame
fills the history) concatenated with the first proprioceptive values (4 on Meta-World: hand xyz and
gripper), hidden sizes (256, 256, 256) with ReLU, trained with MSE on the next action, one action
per step (no chunk). Its BC (mjrl) standardises inputs and outputs with the training data's
statistics; so does this module, with the statistics as buffers that travel with the weights.

* :class:`MLPHead`: the plain network ``[*, F] -> [*, A]``.
* :class:`MLPBCPolicy`: the ``TensorDictModule``: frame embeddings (``FRAME_EMBEDDINGS`` [*, K, D],
  or pixels of the K stacked frames through a frozen :class:`~tclewm_rl.modules.policy.VisualEncoder`,
  its CLS token per view as the embedding) and proprio -> ``keys.ACTION`` [*, A] (and
  ``keys.ACTION_CHUNK`` [*, 1, A], so that :class:`~tclewm_rl.modules.policy.ActionChunkExecutor`
  runs it with a chunk of one).
* :func:`make_mlp_bc_policy`: the factory. The loss is :class:`~tclewm_rl.losses.MLPBCLoss`.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from tclewm_rl import keys
from tclewm_rl.modules.policy import ActionNormalizer, VisualEncoder

log = logging.getLogger(__name__)

__all__ = [
    "FRAME_EMBEDDINGS",
    "CORTEXBENCH_HIDDEN",
    "MLPHead",
    "MLPBCPolicy",
    "EmbeddingHistory",
    "make_mlp_bc_policy",
]

FRAME_EMBEDDINGS = "frame_embeddings"  # [*, K, D]: frozen embeddings of the last K frames, oldest first
CORTEXBENCH_HIDDEN = (256, 256, 256)
CORTEXBENCH_FRAMES = 3


class MLPHead(nn.Module):
    """``Linear -> ReLU`` per hidden size, then a linear output: ``[*, in_dim] -> [*, action_dim]``.

    Examples:
        >>> head = MLPHead(10, 4)
        >>> head(torch.randn(2, 3, 10)).shape
        torch.Size([2, 3, 4])
        >>> [m.out_features for m in head.net if isinstance(m, nn.Linear)]
        [256, 256, 256, 4]
    """

    def __init__(
        self, in_dim: int, action_dim: int, hidden: Sequence[int] = CORTEXBENCH_HIDDEN, *, dropout=0.0
    ):
        super().__init__()
        if in_dim < 1 or action_dim < 1 or any(h < 1 for h in hidden):
            raise ValueError(f"{in_dim=}, {action_dim=} and hidden={tuple(hidden)} must all be >= 1")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"{dropout=} must be in [0, 1)")
        layers: list[nn.Module] = []
        width = in_dim
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            if dropout:
                layers.append(nn.Dropout(dropout))
            width = h
        layers.append(nn.Linear(width, action_dim))
        self.net = nn.Sequential(*layers)
        self.in_dim, self.action_dim, self.hidden = (
            int(in_dim),
            int(action_dim),
            tuple(int(h) for h in hidden),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"MLPHead expects [*, {self.in_dim}] features, got {tuple(x.shape)}")
        return self.net(x)


class MLPBCPolicy(TensorDictModuleBase):
    """Frozen embeddings of K stacked frames + proprio -> one action (module docstring).

    Args:
        head: the :class:`MLPHead` (``in_dim = K * D + P``).
        normalizer: action statistics (:class:`~tclewm_rl.modules.policy.ActionNormalizer`).
        feature_mean, feature_std: input statistics [F] (buffers; a std below 1e-6 counts as 1).

    Keyword Args:
        encoder: optional frozen :class:`~tclewm_rl.modules.policy.VisualEncoder`, used when the
            input has pixels but no ``FRAME_EMBEDDINGS``: pixels ``(keys.PIXELS, cam)`` uint8 of
            shape [*, K, 3, H, W], or [*, 3K, H, W] as TorchRL's ``CatFrames(N=K, dim=-3)`` stacks
            them. Frozen, kept in eval mode, run without gradients.
        frames: K (CortexBench: 3).
        cameras: views, in the order the embeddings concatenate them.
        proprio_keys: proprio entries, concatenated in this order after the embeddings.
        action_low, action_high: clamp of the de-normalised action (the env's bounds).

    Examples:
        >>> from tensordict import TensorDict
        >>> policy = make_mlp_bc_policy(
        ...     embed_dim=8, proprio_dims=[3, 1], action_mean=torch.zeros(4), action_std=torch.ones(4),
        ...     proprio_keys=[keys.EE_POS, ("proprio", "g")])
        >>> td = TensorDict({FRAME_EMBEDDINGS: torch.randn(5, 3, 8), "proprio": {"ee_pos": torch.randn(5, 3),
        ...                  "g": torch.randn(5, 1)}}, [5])
        >>> policy(td)[keys.ACTION].shape, td[keys.ACTION_CHUNK].shape
        (torch.Size([5, 4]), torch.Size([5, 1, 4]))
    """

    horizon = 1  # one action per call: ActionChunkExecutor re-plans every step

    def __init__(
        self,
        head: MLPHead,
        normalizer: ActionNormalizer,
        feature_mean: torch.Tensor,
        feature_std: torch.Tensor,
        *,
        encoder: VisualEncoder | None = None,
        frames: int = CORTEXBENCH_FRAMES,
        cameras: Sequence[str] = keys.CAMERAS,
        proprio_keys: Sequence = (),
        action_low: float = -1.0,
        action_high: float = 1.0,
    ):
        super().__init__()
        if frames < 1:
            raise ValueError(f"{frames=} must be >= 1")
        if normalizer.action_dim != head.action_dim:
            raise ValueError(
                f"action stats have {normalizer.action_dim} dims, the head emits {head.action_dim}"
            )
        feature_mean, feature_std = (
            torch.as_tensor(feature_mean).float(),
            torch.as_tensor(feature_std).float(),
        )
        if feature_mean.shape != (head.in_dim,) or feature_std.shape != (head.in_dim,):
            raise ValueError(
                f"feature statistics must be [{head.in_dim}], got {tuple(feature_mean.shape)} and "
                f"{tuple(feature_std.shape)}"
            )
        if not action_low < action_high:
            raise ValueError(f"{action_low=} must be < {action_high=}")
        self.head = head
        self.normalizer = normalizer
        self.register_buffer("feature_mean", feature_mean.clone())
        self.register_buffer(
            "feature_std", torch.where(feature_std < 1e-6, torch.ones_like(feature_std), feature_std)
        )
        self.frames = int(frames)
        self.cameras = tuple(cameras)
        self.proprio_keys = [tuple(k) if isinstance(k, (list, tuple)) else k for k in proprio_keys]
        self.action_low, self.action_high = float(action_low), float(action_high)
        if isinstance(encoder, nn.Module):
            encoder.requires_grad_(False)
            encoder.eval()
            self.encoder = encoder  # a submodule: its weights travel with the policy
        else:
            self.__dict__["encoder"] = encoder
        emb_in = [(keys.PIXELS, c) for c in self.cameras] if encoder is not None else [FRAME_EMBEDDINGS]
        self.in_keys = [*emb_in, *self.proprio_keys]
        self.out_keys = [keys.ACTION, keys.ACTION_CHUNK]

    @property
    def action_dim(self) -> int:
        return self.normalizer.action_dim

    def train(self, mode: bool = True) -> MLPBCPolicy:
        super().train(mode)
        if isinstance(self.encoder, nn.Module):
            self.encoder.eval()
        return self

    # -- inputs ----------------------------------------------------------------------------
    def encode_pixels(self, pixels: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """``FRAME_EMBEDDINGS`` [*, K, V·C] from stacked pixels (per view CLS tokens; no gradients)."""
        if self.encoder is None:
            raise RuntimeError(f"the policy has no encoder, so it needs {FRAME_EMBEDDINGS!r} in the input")
        missing = [c for c in self.cameras if c not in pixels]
        if missing:
            raise KeyError(f"pixels for cameras {missing} are missing; got {sorted(pixels)}")
        flat, batch = {}, None
        for c in self.cameras:
            x = pixels[c]
            if x.ndim >= 4 and x.shape[-3] == 3 * self.frames and (x.ndim < 5 or x.shape[-4] != self.frames):
                x = x.reshape(*x.shape[:-3], self.frames, 3, *x.shape[-2:])  # CatFrames' [*, 3K, H, W]
            if x.ndim < 4 or x.shape[-4:-2] != (self.frames, 3):
                raise ValueError(
                    f"pixels of {c!r} must be [*, {self.frames}, 3, H, W] or [*, {3 * self.frames}, H, W] "
                    f"(the last {self.frames} frames), got {tuple(x.shape)}"
                )
            batch = x.shape[:-4]
            flat[c] = x.reshape(-1, *x.shape[-3:])  # [N·K, 3, H, W]
        with torch.no_grad():
            _, cls = self.encoder.encode_tokens(flat)  # [N·K, V, C]
        return cls.reshape(*batch, self.frames, -1).float()

    def features(self, td: TensorDictBase) -> torch.Tensor:
        """Standardised input features [*, K·D + P]: the frame embeddings, then the proprio values."""
        emb = td.get(FRAME_EMBEDDINGS, None)
        if emb is None:
            if self.encoder is None or keys.PIXELS not in td.keys():
                raise KeyError(
                    f"no visual input: expected {FRAME_EMBEDDINGS!r} [*, {self.frames}, D], or "
                    f"{keys.PIXELS!r}/{list(self.cameras)} with an encoder; the input has "
                    f"{sorted(map(str, td.keys(True, True)))}"
                )
            emb = self.encode_pixels({c: td.get((keys.PIXELS, c)) for c in self.cameras})
        if emb.ndim < 2 or emb.shape[-2] != self.frames:
            raise ValueError(f"{FRAME_EMBEDDINGS!r} must be [*, {self.frames}, D], got {tuple(emb.shape)}")
        batch = emb.shape[:-2]
        parts = [emb.detach().float().reshape(*batch, -1)]  # the frozen encoder never trains here
        for k in self.proprio_keys:
            value = td.get(k, None)
            if value is None:
                raise KeyError(f"the policy reads proprio {k!r}, which the input lacks")
            parts.append(value.float().reshape(*batch, -1))
        x = torch.cat(parts, -1)
        return (x - self.feature_mean) / self.feature_std

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with torch.inference_mode():
            action = self.normalizer.denormalize(self.head(self.features(tensordict)))
            action = action.clamp(self.action_low, self.action_high)
        action = action.clone()  # an ordinary tensor for collectors writing in place
        tensordict.set(keys.ACTION, action)
        tensordict.set(keys.ACTION_CHUNK, action.unsqueeze(-2))
        return tensordict

    @property
    def hparams(self) -> dict:
        """What :func:`make_mlp_bc_policy` needs to rebuild this policy before ``load_state_dict``."""
        return {
            "head": "mlp",
            "in_dim": self.head.in_dim,
            "action_dim": self.head.action_dim,
            "hidden": list(self.head.hidden),
            "frames": self.frames,
            "cameras": list(self.cameras),
            "proprio_keys": [list(k) if isinstance(k, tuple) else k for k in self.proprio_keys],
            "action_low": self.action_low,
            "action_high": self.action_high,
        }


class EmbeddingHistory(TensorDictModuleBase):
    """Frozen embeddings of each env's last ``frames`` frames, for an :class:`MLPBCPolicy` in rollouts.

    Each call encodes the current frame (per view CLS tokens of ``encoder``, no gradients) and writes
    ``FRAME_EMBEDDINGS`` [*B, K, D], oldest first. Rows whose ``init_key`` flag is set (TorchRL's
    ``InitTracker``: an env was just reset) start a new history filled with the current frame, as
    CortexBench's embedding buffer does at reset. Stateful by design, like
    :class:`~tclewm_rl.modules.policy.ActionChunkExecutor` (each collector worker holds its own copy);
    it must see every step of every env, which the executor guarantees for a chunk of one.

    Examples:
        >>> from tensordict import TensorDict
        >>> class Enc:  # stands for a frozen VisualEncoder: CLS = the mean pixel per view
        ...     def encode_tokens(self, pixels):
        ...         x = torch.stack([p.float().mean((1, 2, 3)) for p in pixels.values()], 1)  # [N, V]
        ...         return x[..., None, None], x[..., None]
        >>> hist = EmbeddingHistory(Enc(), cameras=("cam",), frames=3)
        >>> def step(value, init):
        ...     td = TensorDict({("pixels", "cam"): torch.full((1, 3, 2, 2), value, dtype=torch.uint8),
        ...                      keys.IS_INIT: torch.tensor([[init]])}, [1])
        ...     return hist(td)[FRAME_EMBEDDINGS][0, :, 0].tolist()
        >>> step(1, True), step(2, False), step(3, False), step(4, False), step(9, True)
        ([1.0, 1.0, 1.0], [1.0, 1.0, 2.0], [1.0, 2.0, 3.0], [2.0, 3.0, 4.0], [9.0, 9.0, 9.0])
    """

    def __init__(self, encoder: VisualEncoder, *, cameras: Sequence[str], frames: int, init_key=keys.IS_INIT):
        super().__init__()
        if frames < 1:
            raise ValueError(f"{frames=} must be >= 1")
        if isinstance(encoder, nn.Module):
            encoder.requires_grad_(False)
            encoder.eval()
            self.encoder = encoder
        else:
            self.__dict__["encoder"] = encoder
        self.cameras, self.frames, self.init_key = tuple(cameras), int(frames), init_key
        self.in_keys = [*((keys.PIXELS, c) for c in self.cameras), init_key]
        self.out_keys = [FRAME_EMBEDDINGS]
        self._history: torch.Tensor | None = None  # [*B, K, D]

    def reset(self) -> None:
        """Forget every history; the next call starts each env's anew."""
        self._history = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims == 0:
            out = self.forward(tensordict.unsqueeze(0))
            tensordict.set(FRAME_EMBEDDINGS, out.get(FRAME_EMBEDDINGS).squeeze(0))
            return tensordict
        batch = tensordict.batch_size
        pixels = {c: tensordict.get((keys.PIXELS, c)) for c in self.cameras}
        flat = {c: x.reshape(-1, *x.shape[-3:]) for c, x in pixels.items()}
        with torch.no_grad():
            _, cls = self.encoder.encode_tokens(flat)  # [N, V, C]
        emb = cls.float().reshape(*batch, -1)  # [*B, D]
        init = tensordict.get(self.init_key, None)
        fresh = self._history is None or self._history.shape[:-2] != batch
        restart = torch.ones(batch, dtype=torch.bool) if fresh else torch.zeros(batch, dtype=torch.bool)
        if init is not None:
            restart = restart | init.reshape(batch).cpu()
        elif not fresh:
            raise KeyError(
                f"{self.init_key!r} is missing from the input, so env resets cannot be seen and the frame "
                "history would run into the next episode; append torchrl.envs.InitTracker() to the env"
            )
        if fresh:
            hist = emb.unsqueeze(-2).expand(*batch, self.frames, emb.shape[-1]).clone()
        else:
            hist = torch.cat([self._history[..., 1:, :], emb.unsqueeze(-2)], -2)
        restart = restart.to(hist.device)
        hist[restart] = emb[restart].unsqueeze(-2).expand(-1, self.frames, -1)
        self._history = hist
        tensordict.set(FRAME_EMBEDDINGS, hist.clone())
        return tensordict


def make_mlp_bc_policy(
    *,
    embed_dim: int,
    proprio_dims: Sequence[int],
    action_mean: torch.Tensor,
    action_std: torch.Tensor,
    feature_mean: torch.Tensor | None = None,
    feature_std: torch.Tensor | None = None,
    encoder: VisualEncoder | None = None,
    frames: int = CORTEXBENCH_FRAMES,
    hidden: Sequence[int] = CORTEXBENCH_HIDDEN,
    cameras: Sequence[str] = keys.CAMERAS,
    proprio_keys: Sequence = (),
    action_low: float = -1.0,
    action_high: float = 1.0,
) -> MLPBCPolicy:
    """Assemble CortexBench's MLP policy: ``frames`` embeddings of ``embed_dim`` + proprio -> action.

    Examples:
        >>> p = make_mlp_bc_policy(embed_dim=384, proprio_dims=[3, 1], action_mean=torch.zeros(4),
        ...                        action_std=torch.ones(4), proprio_keys=[keys.EE_POS, ("proprio", "g")])
        >>> p.head.in_dim, p.frames
        (1156, 3)
    """
    if len(proprio_dims) != len(proprio_keys):
        raise ValueError(
            f"proprio_dims={list(proprio_dims)} must give one size per proprio key {list(proprio_keys)}"
        )
    in_dim = frames * int(embed_dim) + sum(int(d) for d in proprio_dims)
    normalizer = ActionNormalizer(torch.as_tensor(action_mean).float(), torch.as_tensor(action_std).float())
    head = MLPHead(in_dim, normalizer.action_dim, hidden)
    mean = torch.zeros(in_dim) if feature_mean is None else feature_mean
    std = torch.ones(in_dim) if feature_std is None else feature_std
    policy = MLPBCPolicy(
        head, normalizer, mean, std, encoder=encoder, frames=frames, cameras=cameras,
        proprio_keys=proprio_keys, action_low=action_low, action_high=action_high,
    )  # fmt: skip
    log.info("BC policy: MLP head %s on %d features", head.hidden, in_dim)
    return policy


def mlp_rollout_policy(hparams: Mapping, weights: Mapping, *, encoder: VisualEncoder) -> TensorDictModuleBase:
    """A trained MLP policy for rollouts: :class:`EmbeddingHistory` (the frozen ``encoder``) then the head.

    Args:
        hparams: :attr:`MLPBCPolicy.hparams`, as a BC checkpoint records them.
        weights: ``{"head", "normalizer", "features": {"mean", "std"}}`` state dicts and statistics.
        encoder: the frozen encoder the policy was trained on.

    Returns:
        a ``TensorDictSequential`` reading pixels (one frame per step), ``IS_INIT`` and the proprio
        keys, writing ``keys.ACTION`` and ``keys.ACTION_CHUNK`` [*, 1, A]; its ``horizon`` is 1.
    """
    from tensordict.nn import TensorDictSequential

    frames, in_dim = int(hparams["frames"]), int(hparams["in_dim"])
    head = MLPHead(in_dim, int(hparams["action_dim"]), hparams["hidden"])
    head.load_state_dict(weights["head"])
    A = int(hparams["action_dim"])
    normalizer = ActionNormalizer(torch.zeros(A), torch.ones(A))
    normalizer.load_state_dict(weights["normalizer"])
    core = MLPBCPolicy(
        head, normalizer, weights["features"]["mean"], weights["features"]["std"], frames=frames,
        cameras=hparams["cameras"], proprio_keys=[tuple(k) for k in hparams["proprio_keys"]],
        action_low=hparams["action_low"], action_high=hparams["action_high"],
    )  # fmt: skip
    history = EmbeddingHistory(encoder, cameras=hparams["cameras"], frames=frames)
    policy = TensorDictSequential(history, core)
    policy.horizon = 1
    policy.deterministic = True  # no sampling noise: evaluation's per-rollout reseeding has nothing to seed
    return policy
