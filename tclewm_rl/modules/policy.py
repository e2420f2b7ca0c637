"""The flow-matching BC policy as TensorDict modules: normalisation, Euler sampling, chunk execution.

* :class:`FlowMatchingPolicy` reads visual tokens (cached, pre-pooled, or computed from pixels by a
  frozen :class:`VisualEncoder`) and the task id, integrates the DiT velocity field from Gaussian
  noise with ``num_steps`` Euler steps, de-normalises with the training statistics (buffers, so
  they travel with the weights) and writes ``keys.ACTION_CHUNK`` [*, H, 7] clamped to [-1, 1].
* :class:`ActionChunkExecutor` turns it into a per-step policy for TorchRL envs and collectors:
  each call emits ``keys.ACTION`` from the current chunk and re-plans every ``execution_horizon``
  steps and whenever an env was reset (TorchRL's ``InitTracker`` ``"is_init"`` flag).

Method: flow matching (Lipman et al., arXiv:2210.02747) with the straight path
X_γ = (1−γ)ξ + γA, whose velocity is A − ξ; the paper integrates it with 10 Euler steps.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Mapping, Sequence
from typing import Protocol, runtime_checkable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from tclewm_rl import keys
from tclewm_rl.modules.dit_policy import DiTHead, DiTHeadConfig, visual_tokens
from tclewm_rl.safe_io import torch_dtype

log = logging.getLogger(__name__)

__all__ = [
    "VISUAL_TOKENS",
    "IS_INIT",
    "VisualEncoder",
    "ViewTokensAdapter",
    "ActionNormalizer",
    "euler_sample",
    "euler_times",
    "FlowMatchingPolicy",
    "ActionChunkExecutor",
    "make_bc_policy",
    "make_bc_policy_from_hparams",
]

# Pooled visual tokens [*, V·17, C] (what the token cache stores) and TorchRL's InitTracker flag.
# Taken from keys.py once the lead adds them there; these are the names until then.
VISUAL_TOKENS: str = keys.VISUAL_TOKENS
IS_INIT: str = keys.IS_INIT


@runtime_checkable
class VisualEncoder(Protocol):
    """What the policy needs from a (frozen) encoder.

    ``encode_tokens(pixels)`` takes ``{camera: uint8 [N, 3, H, W]}`` (cameras in the policy's
    order, one flat batch dim) and returns ``(patch_tokens [N, V, P, C], cls_tokens [N, V, C])``
    with V = the number of cameras, views in the order given. Pixel preprocessing (dtype, ImageNet
    normalisation) is the encoder's job. If it is an ``nn.Module`` the policy freezes it.
    """

    def encode_tokens(self, pixels: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]: ...


class ViewTokensAdapter(nn.Module):
    """Makes a multi-view encoder whose ``forward(*views)`` returns ``(z, cls [N, V, C], patch
    [N, V, P, C])`` (the world model's ``MultiViewEncoder``) a :class:`VisualEncoder`.

    Args:
        encoder: the module; called with one tensor per camera, in ``cameras`` order.
        cameras: camera names, the view order the encoder was trained with.

    Examples:
        >>> class TwoViews(nn.Module):  # stands for MultiViewEncoder: (z, cls, patch)
        ...     def forward(self, *views):
        ...         x = torch.stack([v.float() for v in views], 1).flatten(-2)  # [N, V, 3, P]
        ...         patch = x.transpose(-1, -2)  # [N, V, P, 3]
        ...         return patch.mean((1, 2)), patch.mean(2), patch
        >>> enc = ViewTokensAdapter(TwoViews())
        >>> pix = {c: torch.zeros(4, 3, 8, 8, dtype=torch.uint8) for c in keys.CAMERAS}
        >>> [t.shape for t in enc.encode_tokens(pix)]
        [torch.Size([4, 2, 64, 3]), torch.Size([4, 2, 3])]
    """

    def __init__(self, encoder: nn.Module, cameras: Sequence[str] = keys.CAMERAS):
        super().__init__()
        self.encoder = encoder
        self.cameras = tuple(cameras)

    def encode_tokens(self, pixels: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        missing = [c for c in self.cameras if c not in pixels]
        if missing:
            raise KeyError(f"pixels for cameras {missing} are missing; got {sorted(pixels)}")
        out = self.encoder(*(pixels[c] for c in self.cameras))
        if not (isinstance(out, tuple) and len(out) == 3):
            raise TypeError(
                f"{type(self.encoder).__name__}.forward(*views) must return (z, cls, patch_tokens), "
                f"got {type(out).__name__}"
            )
        _, cls, patch = out
        return patch, cls


class ActionNormalizer(nn.Module):
    """Per-dimension z-scoring of actions with the training mean/std, stored as buffers.

    Dimensions whose std is below ``min_std`` (constant in the data) get std 1, so that they map to
    ``a − mean`` instead of dividing by ~0.

    Examples:
        >>> a = torch.randn(100, 8, 7) * 0.3 + 0.1
        >>> norm = ActionNormalizer.from_actions(a)
        >>> torch.allclose(norm.denormalize(norm.normalize(a)), a, atol=1e-6)
        True
        >>> sorted(norm.state_dict())
        ['mean', 'std']
    """

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, mean: torch.Tensor, std: torch.Tensor, *, min_std: float = 1e-6):
        super().__init__()
        mean = torch.as_tensor(mean, dtype=torch.float32)
        std = torch.as_tensor(std, dtype=torch.float32)
        if mean.ndim != 1 or std.shape != mean.shape:
            raise ValueError(
                f"action mean/std must both be [A], got {tuple(mean.shape)} and {tuple(std.shape)}"
            )
        if not (torch.isfinite(mean).all() and torch.isfinite(std).all()) or (std < 0).any():
            raise ValueError(f"action stats must be finite with std >= 0, got mean={mean}, std={std}")
        std = torch.where(std < min_std, torch.ones_like(std), std)
        self.register_buffer("mean", mean)
        self.register_buffer("std", std)

    @classmethod
    def from_actions(cls, actions: torch.Tensor, **kw) -> ActionNormalizer:
        """Statistics over every leading dim of ``actions`` [..., A]."""
        flat = actions.reshape(-1, actions.shape[-1]).double()
        return cls(flat.mean(0).float(), flat.std(0, correction=0).float(), **kw)

    @property
    def action_dim(self) -> int:
        return self.mean.shape[0]

    def normalize(self, actions: torch.Tensor) -> torch.Tensor:
        return (actions - self.mean) / self.std

    def denormalize(self, actions: torch.Tensor) -> torch.Tensor:
        return actions * self.std + self.mean


def euler_sample(
    velocity_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], noise: torch.Tensor, num_steps: int
) -> torch.Tensor:
    """Integrate dX/dγ = v(X, γ) from X_0 = ``noise`` to γ = 1 with ``num_steps`` Euler steps
    (γ_k = k / num_steps). ``velocity_fn(x, gamma)`` gets ``gamma`` as a 0-d tensor.

    On the straight flow-matching path the exact velocity is constant (A − ξ), so Euler integration
    is exact for any number of steps.

    Examples:
        >>> xi, A = torch.randn(3, 8, 7), torch.randn(3, 8, 7)
        >>> torch.allclose(euler_sample(lambda x, g: A - xi, xi, 3), A, atol=1e-6)
        True
    """
    x = noise
    dt = 1.0 / num_steps
    for gamma in euler_times(num_steps, dtype=noise.dtype, device=noise.device):
        x = x + dt * velocity_fn(x, gamma)
    return x


def euler_times(num_steps: int, *, dtype=torch.float32, device=None) -> torch.Tensor:
    """The flow times γ_k = k / num_steps, k = 0..num_steps−1, that :func:`euler_sample` visits.

    Examples:
        >>> euler_times(4).tolist()
        [0.0, 0.25, 0.5, 0.75]
    """
    if num_steps < 1:
        raise ValueError(f"{num_steps=} must be >= 1")
    return torch.arange(num_steps, dtype=torch.float64).div(num_steps).to(dtype=dtype, device=device)


class FlowMatchingPolicy(TensorDictModuleBase):
    """Task-conditioned flow-matching BC policy: tokens + task id → ``keys.ACTION_CHUNK``.

    Args:
        head: the velocity field; a :class:`DiTHead` or any ``nn.Module`` with
            ``forward(noisy_actions [*, H, A], gamma [*], tokens [*, N, C], task_id [*]) -> [*, H, A]``
            (``prepare``/``velocity`` are used when present, to reuse the conditioning across steps).
        normalizer: the action statistics (:class:`ActionNormalizer`).

    Keyword Args:
        encoder: optional frozen :class:`VisualEncoder`, used when the input holds pixels only. Its
            parameters are frozen, it is kept in eval mode and run under ``torch.no_grad``.
        num_steps: Euler steps at inference (paper: 10).
        grid: side of the pooled patch grid (paper: 4).
        cameras: camera names under ``keys.PIXELS``, in the view order of the tokens.
        horizon: chunk length H (default: ``head.cfg.horizon``, else ``keys.ACTION_CHUNK_LEN``).
        action_low, action_high: clamp of the de-normalised actions (the env's bounds).
        generator: optional ``torch.Generator`` for the initial noise.
        token_dtype: precision of the cached training tokens: tokens computed here from pixels are
            rounded to it (then cast back to float32), so that evaluation sees the tokens the head was
            trained on (float32 by default: no rounding).

    Token sources, first present wins: ``VISUAL_TOKENS`` [*, N, C] (e.g. from the token cache);
    ``keys.PATCH_TOKENS`` [*, V, P, C] + ``keys.CLS_TOKENS`` [*, V, C] (pooled here); pixels
    ``(keys.PIXELS, cam)`` uint8 [*, 3, H, W] through ``encoder``. ``keys.TASK_ID`` is [*] or [*, 1].
    ``forward`` is inference (no autograd graph); train through :class:`FlowMatchingBCLoss`, which
    calls :meth:`visual_tokens` and ``head`` directly.

    Examples:
        >>> from tensordict import TensorDict
        >>> cfg = DiTHeadConfig(token_dim=16, num_tasks=2, width=32, depth=1, heads=2)
        >>> policy = make_bc_policy(cfg, action_mean=torch.zeros(7), action_std=torch.ones(7))
        >>> td = TensorDict(
        ...     {VISUAL_TOKENS: torch.randn(5, 34, 16), keys.TASK_ID: torch.zeros(5, dtype=torch.long)}, [5]
        ... )
        >>> policy(td)[keys.ACTION_CHUNK].shape
        torch.Size([5, 8, 7])
    """

    def __init__(
        self,
        head: nn.Module,
        normalizer: ActionNormalizer,
        *,
        encoder: VisualEncoder | None = None,
        num_steps: int = 10,
        grid: int = 4,
        cameras: Sequence[str] = keys.CAMERAS,
        horizon: int | None = None,
        action_low: float = -1.0,
        action_high: float = 1.0,
        generator: torch.Generator | None = None,
        token_dtype: torch.dtype | str = torch.float32,
    ):
        super().__init__()
        token_dtype = torch_dtype(token_dtype, "token_dtype") if isinstance(token_dtype, str) else token_dtype
        if token_dtype not in (torch.float32, torch.float16, torch.bfloat16):
            raise ValueError(
                f"token_dtype={token_dtype} must be float32, float16 or bfloat16 (the token cache's)"
            )
        if num_steps < 1:
            raise ValueError(f"{num_steps=} must be >= 1")
        if not action_low < action_high:
            raise ValueError(f"{action_low=} must be < {action_high=}")
        if encoder is not None and not isinstance(encoder, VisualEncoder):
            raise TypeError(
                f"encoder must implement encode_tokens(pixels_dict) -> (patch, cls) (see VisualEncoder), "
                f"got {type(encoder).__name__}"
            )
        self.head = head
        self.normalizer = normalizer
        self.num_steps = int(num_steps)
        self.grid = int(grid)
        self.cameras = tuple(cameras)
        cfg = getattr(head, "cfg", None)
        self.horizon = int(horizon or getattr(cfg, "horizon", keys.ACTION_CHUNK_LEN))
        self.action_low = float(action_low)
        self.action_high = float(action_high)
        self.generator = generator
        self.token_dtype = token_dtype
        if isinstance(encoder, nn.Module):
            encoder.requires_grad_(False)
            encoder.eval()
            self.encoder = encoder  # a submodule: its weights are part of the policy checkpoint
        else:
            self.__dict__["encoder"] = encoder
        token_in = [(keys.PIXELS, cam) for cam in self.cameras] if encoder is not None else [VISUAL_TOKENS]
        self.in_keys = [*token_in, keys.TASK_ID]
        self.out_keys = [keys.ACTION_CHUNK]

    @property
    def action_dim(self) -> int:
        return self.normalizer.action_dim

    def train(self, mode: bool = True) -> FlowMatchingPolicy:
        super().train(mode)
        if isinstance(self.encoder, nn.Module):
            self.encoder.eval()  # frozen: BatchNorm/dropout stay in inference mode
        return self

    # -- inputs -----------------------------------------------------------------------------
    def encode_pixels(self, pixels: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Pooled visual tokens [*, V·(1+grid²), C] from ``{camera: uint8 [*, 3, H, W]}`` through the
        frozen encoder (no gradients)."""
        if self.encoder is None:
            raise RuntimeError(
                "the policy has no encoder, so it needs visual tokens in the input: "
                f"{VISUAL_TOKENS!r}, or {keys.PATCH_TOKENS!r} + {keys.CLS_TOKENS!r}; "
                "or build it with encoder=..."
            )
        missing = [c for c in self.cameras if c not in pixels]
        if missing:
            raise KeyError(f"pixels for cameras {missing} are missing; got {sorted(pixels)}")
        first = pixels[self.cameras[0]]
        batch = first.shape[:-3]
        flat = {c: pixels[c].reshape(-1, *pixels[c].shape[-3:]) for c in self.cameras}  # [N, 3, H, W]
        with torch.no_grad():
            patch, cls = self.encoder.encode_tokens(flat)
        N, V = flat[self.cameras[0]].shape[0], len(self.cameras)
        if patch.ndim != 4 or patch.shape[:2] != (N, V) or tuple(cls.shape) != (N, V, patch.shape[-1]):
            raise ValueError(
                f"encoder.encode_tokens must return patch [N, V, P, C] and cls [N, V, C] with N={N}, V={V}, "
                f"got {tuple(patch.shape)} and {tuple(cls.shape)}"
            )
        tokens = visual_tokens(patch, cls, grid=self.grid)  # [N, V·(1+grid²), C]
        # the precision of the training token cache (a no-op for float32): train and eval tokens agree
        tokens = tokens.to(self.token_dtype).float()
        return tokens.reshape(*batch, *tokens.shape[-2:])

    def visual_tokens(self, td: TensorDictBase) -> torch.Tensor:
        """Visual tokens [*, N, C] (float32, detached) from the first source present in ``td``."""
        tokens = td.get(VISUAL_TOKENS, None)
        if tokens is None:
            patch, cls = td.get(keys.PATCH_TOKENS, None), td.get(keys.CLS_TOKENS, None)
            if patch is not None and cls is not None:
                tokens = visual_tokens(patch, cls, grid=self.grid)
            elif self.encoder is not None and keys.PIXELS in td.keys():
                tokens = self.encode_pixels({c: td.get((keys.PIXELS, c)) for c in self.cameras})
            else:
                raise KeyError(
                    f"no visual input: expected {VISUAL_TOKENS!r}, or {keys.PATCH_TOKENS!r} + "
                    f"{keys.CLS_TOKENS!r}, or {keys.PIXELS!r}/{list(self.cameras)} with an encoder; "
                    f"the input has {sorted(map(str, td.keys(True, True)))}"
                )
        # The frozen encoder never trains here; cached tokens may be stored in half precision.
        return tokens.detach().float()

    def task_ids(self, td: TensorDictBase, batch: torch.Size) -> torch.Tensor:
        """``keys.TASK_ID`` as int64 with shape ``batch`` (a trailing [1] is dropped)."""
        task = td.get(keys.TASK_ID, None)
        if task is None:
            raise KeyError(f"the policy is task-conditioned and needs {keys.TASK_ID!r} in the input")
        if task.shape == (*batch, 1):
            task = task.squeeze(-1)
        if task.shape != batch:
            task = task.expand(batch) if task.ndim == 0 else task
        if task.shape != batch:
            raise ValueError(f"{keys.TASK_ID!r} must have shape {tuple(batch)}, got {tuple(task.shape)}")
        return task.long()

    # -- sampling ----------------------------------------------------------------------------
    def velocity_fn(self, tokens: torch.Tensor, task_id: torch.Tensor, num_steps: int | None = None):
        """``(x, gamma) -> v`` for fixed conditioning; uses :meth:`DiTHead.prepare` when present
        (conditioning of the ``num_steps`` Euler times precomputed once)."""
        if hasattr(self.head, "prepare") and hasattr(self.head, "velocity"):
            grid = euler_times(num_steps, dtype=tokens.dtype, device=tokens.device) if num_steps else None
            ctx = self.head.prepare(tokens, task_id, gammas=grid)
            return lambda x, g: self.head.velocity(x, g, ctx)
        return lambda x, g: self.head(x, g.expand(x.shape[:-2]), tokens, task_id)

    def sample(
        self,
        tokens: torch.Tensor,
        task_id: torch.Tensor,
        *,
        noise: torch.Tensor | None = None,
        num_steps: int | None = None,
    ) -> torch.Tensor:
        """Normalised action chunk [*, H, A] by Euler integration from ``noise`` (default ξ ~ N(0, I))."""
        batch = tokens.shape[:-2]
        if noise is None:
            noise = torch.randn(
                (*batch, self.horizon, self.action_dim),
                device=tokens.device,
                dtype=tokens.dtype,
                generator=self.generator,
            )
        num_steps = num_steps or self.num_steps
        return euler_sample(self.velocity_fn(tokens, task_id, num_steps), noise, num_steps)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # inference_mode is ~15 % faster than no_grad for this op-bound loop at batch 1; the clone
        # outside it gives callers (collectors writing in place) an ordinary tensor.
        with torch.inference_mode():
            tokens = self.visual_tokens(tensordict)
            task = self.task_ids(tensordict, tokens.shape[:-2])
            chunk = self.normalizer.denormalize(self.sample(tokens, task))
            chunk = chunk.clamp(self.action_low, self.action_high)
        tensordict.set(keys.ACTION_CHUNK, chunk.clone())
        return tensordict

    @property
    def hparams(self) -> dict:
        """What :func:`make_bc_policy` needs to rebuild this policy before ``load_state_dict``."""
        cfg = getattr(self.head, "cfg", None)
        return {
            "head": dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else None,
            "num_steps": self.num_steps,
            "grid": self.grid,
            "cameras": list(self.cameras),
            "action_low": self.action_low,
            "action_high": self.action_high,
            "token_dtype": str(self.token_dtype).removeprefix("torch."),
        }


class ActionChunkExecutor(TensorDictModuleBase):
    """Per-step policy over a chunk policy: emits ``keys.ACTION`` = the next action of the current
    chunk, and re-plans (calls ``policy`` for the rows that need it) after ``execution_horizon``
    actions, when the batch shape changes, after :meth:`reset`, and for every env whose
    ``IS_INIT`` flag is set (add ``torchrl.envs.InitTracker()`` to the env; without the flag the
    executor cannot see auto-resets and raises unless ``require_init_key=False``).

    Stateful by design (the chunk in flight); each collector worker holds its own copy. Works with
    any batch shape, including ``[]`` (a single unbatched env).

    Args:
        policy: a TensorDict module writing ``keys.ACTION_CHUNK`` [*, H, A].

    Keyword Args:
        execution_horizon: actions executed per chunk, 1..H (default H: the whole chunk).
        horizon: H, when the policy has no ``horizon`` attribute.
        init_key: the reset flag written by ``InitTracker``.
        require_init_key: raise when the flag is absent (default True).

    Examples:
        >>> from tensordict import TensorDict
        >>> cfg = DiTHeadConfig(token_dim=16, num_tasks=2, width=32, depth=1, heads=2)
        >>> policy = make_bc_policy(cfg, action_mean=torch.zeros(7), action_std=torch.ones(7))
        >>> actor = ActionChunkExecutor(policy, execution_horizon=4)
        >>> td = TensorDict({
        ...     VISUAL_TOKENS: torch.randn(2, 34, 16),
        ...     keys.TASK_ID: torch.zeros(2, dtype=torch.long),
        ...     IS_INIT: torch.ones(2, 1, dtype=torch.bool),  # every env was just reset
        ... }, [2])
        >>> actor(td)[keys.ACTION].shape
        torch.Size([2, 7])
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        *,
        execution_horizon: int | None = None,
        horizon: int | None = None,
        init_key: NestedKey = IS_INIT,
        require_init_key: bool = True,
    ):
        super().__init__()
        H = int(horizon or getattr(policy, "horizon", keys.ACTION_CHUNK_LEN))
        execution_horizon = H if execution_horizon is None else int(execution_horizon)
        if not 1 <= execution_horizon <= H:
            raise ValueError(f"{execution_horizon=} must be in [1, H={H}]")
        self.policy = policy
        self.horizon = H
        self.execution_horizon = execution_horizon
        self.init_key = init_key
        self.require_init_key = require_init_key
        self.in_keys = [k for k in getattr(policy, "in_keys", [])] + [init_key]
        self.out_keys = [keys.ACTION]
        self._chunk: torch.Tensor | None = None  # [*B, H, A]
        self._pos: torch.Tensor | None = None  # [*B] index of the next action in the chunk
        self.num_replans = 0  # rows re-planned so far (diagnostics)

    def reset(self) -> None:
        """Forget the chunk in flight; the next call re-plans every row."""
        self._chunk = None
        self._pos = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims == 0:
            out = self.forward(tensordict.unsqueeze(0))
            tensordict.set(keys.ACTION, out.get(keys.ACTION).squeeze(0))
            return tensordict
        batch = tensordict.batch_size
        device = tensordict.device
        fresh = self._chunk is None or self._chunk.shape[:-2] != batch
        if fresh:
            need = torch.ones(batch, dtype=torch.bool, device=device)
        else:
            need = self._pos >= self.execution_horizon
        init = tensordict.get(self.init_key, None)
        if init is not None:
            need = need | init.reshape(batch).to(need.device)
        elif self.require_init_key:
            raise KeyError(
                f"{self.init_key!r} is missing from the input, so env resets cannot be seen and a stale "
                "chunk would run into the next episode; append torchrl.envs.InitTracker() to the env, "
                "or pass require_init_key=False and call reset() between episodes"
            )
        if need.any():
            with torch.no_grad():
                sub = self.policy(tensordict[need].clone(False))
            chunk = sub.get(keys.ACTION_CHUNK)  # [n, H, A]
            if chunk.shape[-2] != self.horizon:
                raise ValueError(
                    f"policy returned chunks of length {chunk.shape[-2]}, expected H={self.horizon}"
                )
            if fresh:
                self._chunk = chunk.new_zeros((*batch, *chunk.shape[-2:]))
                self._pos = torch.zeros(batch, dtype=torch.long, device=chunk.device)
            self._chunk[need] = chunk
            self._pos[need] = 0
            self.num_replans += int(need.sum())
        idx = self._pos.reshape(*batch, 1, 1).expand(*batch, 1, self._chunk.shape[-1])
        action = self._chunk.gather(-2, idx).squeeze(-2)  # [*B, A]
        self._pos = self._pos + 1
        tensordict.set(keys.ACTION, action)
        return tensordict


def make_bc_policy(
    cfg: DiTHeadConfig,
    *,
    action_mean: torch.Tensor,
    action_std: torch.Tensor,
    encoder: VisualEncoder | None = None,
    num_steps: int = 10,
    grid: int = 4,
    cameras: Sequence[str] = keys.CAMERAS,
    action_low: float = -1.0,
    action_high: float = 1.0,
    token_dtype: torch.dtype | str = torch.float32,
) -> FlowMatchingPolicy:
    """Assemble the BC policy: a :class:`DiTHead` from ``cfg`` and the action statistics.

    ``cfg.num_visual_tokens`` must equal ``len(cameras)·(1 + grid²)`` (34 for the paper) unless
    the tokens come from elsewhere (e.g. an oracle-state baseline feeding ``VISUAL_TOKENS`` of its
    own shape) and no encoder is given. Wrap the result in :class:`ActionChunkExecutor` for rollouts.

    Examples:
        >>> cfg = DiTHeadConfig.preset("cpu", token_dim=192, num_tasks=10)
        >>> policy = make_bc_policy(cfg, action_mean=torch.zeros(7), action_std=torch.ones(7))
        >>> policy.num_steps, policy.horizon
        (10, 8)
    """
    expected = len(cameras) * (1 + grid * grid)
    if encoder is not None and cfg.num_visual_tokens != expected:
        raise ValueError(
            f"cfg.num_visual_tokens={cfg.num_visual_tokens} but {len(cameras)} cameras with a {grid}x{grid} "
            f"grid give {expected} tokens; set num_visual_tokens={expected}"
        )
    normalizer = ActionNormalizer(action_mean, action_std)
    if normalizer.action_dim != cfg.action_dim:
        raise ValueError(
            f"action stats have {normalizer.action_dim} dims but cfg.action_dim={cfg.action_dim}"
        )
    head = DiTHead(cfg)
    policy = FlowMatchingPolicy(
        head,
        normalizer,
        encoder=encoder,
        num_steps=num_steps,
        grid=grid,
        cameras=cameras,
        action_low=action_low,
        action_high=action_high,
        token_dtype=token_dtype,
    )
    n_head = sum(p.numel() for p in head.parameters())
    log.info(
        "BC policy: DiT head %.2fM parameters, %d Euler steps, H=%d", n_head / 1e6, num_steps, cfg.horizon
    )
    return policy


def make_bc_policy_from_hparams(
    hparams: Mapping, *, encoder: VisualEncoder | None = None
) -> FlowMatchingPolicy:
    """Rebuild a policy from :attr:`FlowMatchingPolicy.hparams` (as stored in a checkpoint); then
    ``load_state_dict`` restores the head weights and the action statistics (and the encoder's
    weights when the saved policy had one: pass an encoder of the same architecture).

    Examples:
        >>> cfg = DiTHeadConfig(token_dim=16, num_tasks=2, width=32, depth=1, heads=2)
        >>> p = make_bc_policy(cfg, action_mean=torch.full((7,), 0.1), action_std=torch.ones(7), num_steps=4)
        >>> q = make_bc_policy_from_hparams(p.hparams)
        >>> q.load_state_dict(p.state_dict())
        <All keys matched successfully>
        >>> q.num_steps, float(q.normalizer.mean[0])
        (4, 0.10000000149011612)
    """
    if not isinstance(hparams, Mapping) or not isinstance(hparams.get("head"), Mapping):
        raise ValueError(
            f"hparams must be FlowMatchingPolicy.hparams (a dict with a 'head' config), got {hparams!r}"
        )
    cfg = DiTHeadConfig(**hparams["head"])
    return make_bc_policy(
        cfg,
        action_mean=torch.zeros(cfg.action_dim),
        action_std=torch.ones(cfg.action_dim),
        encoder=encoder,
        num_steps=hparams.get("num_steps", 10),
        grid=hparams.get("grid", 4),
        cameras=tuple(hparams.get("cameras", keys.CAMERAS)),
        action_low=hparams.get("action_low", -1.0),
        action_high=hparams.get("action_high", 1.0),
        # checkpoints from before the field: float32 (what evaluation fed them)
        token_dtype=hparams.get("token_dtype", "float32"),
    )
