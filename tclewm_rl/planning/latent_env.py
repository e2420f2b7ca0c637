"""The trained predictor as a TorchRL environment over latents (``ModelBasedEnvBase``).

State (per row; h = the predictor's history, D its width, A = k·7 the stacked action block):

| key | shape | meaning |
| --- | --- | --- |
| ``"ctx_latent"`` | [h, D] | the last h latents, oldest first; the first h − n slots are padding |
| ``"ctx_action"`` | [h − 1, A] | the (z-scored) action blocks taken after the first h − 1 of them |
| ``"ctx_modulation"`` | ``"0"``..``"h−2"``: [depth, 6·D] each | their AdaLN modulations, cached at reset |
| ``"ctx_valid"`` | int64 [1] | n, the latent slots that hold frames (1..h; fewer at an episode start) |
| ``"goal_latent"`` | [D] | the latent of the goal image |
| ``"plan_step"`` | int64 [1] | planning steps taken since reset |

A step takes an action block [A] (in the dataset's z-scored action space, bounded by the image of
the raw [-1, 1] box), predicts ẑ from the window (context + the new action) and slides the
window. The reward is −‖ẑ − z_goal‖² at the step that reaches ``horizon`` and 0 before it
(LeWM's cost: the last predicted latent only); that step is also ``truncated``. Nothing
terminates. The predictor runs in eval mode (:meth:`train` keeps it there), so no BatchNorm pools
statistics over candidates and dropout does not randomise their ranking, and through its
incremental path (:meth:`~tclewm_rl.modules.ARPredictor.predict_next`): each step embeds and
modulates only the new action, and the modulations of the older ones travel in the state, one
entry per token, so that sliding the window moves references instead of copying it (a window
tensor copied at every step cost about 10 % of a compiled planning call). The
leading tokens of the window that are the same in every row (a planner's candidates all start
from one context) are computed once per step (``predict_next``'s ``shared``, counted by
:func:`~tclewm_rl.modules.predictor.shared_prefix` from the latents and the actions).

``precision="bf16"`` runs the predictor under bf16 autocast (its matrix products in bf16, norms and
the cost in fp32; the cached modulations are kept in bf16, the latents in fp32): several times
faster where the CPU has bf16 matrix units (AMX; ``tclewm_rl.config.cpu_supports_bf16``) or on a
GPU, and emulated, far slower, elsewhere. Plans differ from fp32's by the rounding CEM amplifies.

``reset`` needs the start in its input (``ctx_latent``, ``ctx_action``, ``ctx_valid``,
``goal_latent``; :func:`make_start` builds it from latents and actions); it computes the cache
and zeroes ``plan_step``.
"""

from __future__ import annotations

import contextlib
import inspect

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from tclewm_rl import keys
from tclewm_rl.modules.predictor import shared_prefix

__all__ = [
    "CTX_ACTION",
    "CTX_LATENT",
    "CTX_MODULATION",
    "CTX_VALID",
    "GOAL_LATENT",
    "PLAN_STEP",
    "LatentPlanningEnv",
    "make_latent_env",
    "make_start",
    "normalized_action_bounds",
]

CTX_LATENT = "ctx_latent"
CTX_ACTION = "ctx_action"
CTX_MODULATION = "ctx_modulation"
CTX_VALID = "ctx_valid"
GOAL_LATENT = "goal_latent"
PLAN_STEP = "plan_step"
PRECISIONS = ("fp32", "bf16")
_START_KEYS = (CTX_LATENT, CTX_ACTION, CTX_VALID, GOAL_LATENT)
_INTERFACE = ("history", "latent_dim", "action_dim", "modulation_shape", "action_modulations", "predict_next")


def normalized_action_bounds(
    mean: torch.Tensor, std: torch.Tensor, frame_skip: int, *, low: float = -1.0, high: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """The raw action box [low, high]^7 in z-scored units, tiled over the k stacked actions: [k·7] each.

    Examples:
        >>> lo, hi = normalized_action_bounds(torch.zeros(7), torch.full((7,), 0.5), 2)
        >>> lo.shape, float(lo[0]), float(hi[-1])
        (torch.Size([14]), -2.0, 2.0)
    """
    mean, std = mean.reshape(-1).float(), std.reshape(-1).float()
    return ((low - mean) / std).repeat(frame_skip), ((high - mean) / std).repeat(frame_skip)


class LatentPlanningEnv(ModelBasedEnvBase):
    """Latent dynamics of a trained predictor, stepped by action blocks (see the module docstring).

    Args:
        predictor: the world model's :class:`~tclewm_rl.modules.ActionConditionedPredictor`, or any
            module with its planning interface: ``history``, ``latent_dim``, ``action_dim``,
            ``modulation_shape``, ``action_modulations(action [*, T, A]) -> [*, T, *modulation_shape]``
            and ``predict_next(latents [*, h, D], modulations [*, h, ...], num_valid [*, 1]) -> [*, D]``
            (a toy dynamics in the tests); a ``shared`` keyword of ``predict_next`` is passed the
            leading tokens every row shares.
        action_low, action_high: bounds [A] of an action block in the predictor's (z-scored) action
            space (:func:`normalized_action_bounds`).
        horizon: the planning step that gets the reward (and is truncated).
        device: where the env and predictor live.
        precision: ``"fp32"`` (default) or ``"bf16"``: the predictor under bf16 autocast.
        cost_transform: ``W`` [D, D] or ``None``: the cost is ``‖(ẑ − z_goal) W‖²`` instead of the
            squared L2 (:mod:`tclewm_rl.planning.whitening`: the model's latent whitening).

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> from tclewm_rl.modules import PredictorConfig, make_predictor
        >>> net = make_predictor(PredictorConfig(depth=1, heads=2, dim_head=8, mlp_dim=32,
        ...                                      proj_hidden=32), latent_dim=16)
        >>> env = LatentPlanningEnv(net, -torch.ones(28), torch.ones(28), horizon=5)
        >>> start = make_start(torch.randn(3, 16), torch.zeros(2, 28), torch.randn(16), history=3)
        >>> check_env_specs(env, tensordict=env.reset(start))
        >>> r = env.rollout(5, tensordict=env.reset(start), auto_reset=False)["next", "reward"].squeeze(-1)
        >>> bool((r[:4] == 0).all()), bool(r[4] < 0)  # -||z_hat - z_goal||^2 at the last step only
        (True, True)
    """

    def __init__(
        self,
        predictor: nn.Module,
        action_low: torch.Tensor,
        action_high: torch.Tensor,
        *,
        horizon: int,
        device: torch.device | str = "cpu",
        precision: str = "fp32",
        cost_transform: torch.Tensor | None = None,
    ) -> None:
        missing = [a for a in _INTERFACE if not hasattr(predictor, a)]
        if not isinstance(predictor, nn.Module) or missing:
            raise TypeError(
                f"predictor must be an ActionConditionedPredictor (wm['predictor'].module of a loaded "
                f"world model) or a module with its planning interface; {type(predictor).__name__} "
                f"lacks {missing}"
            )
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"{horizon=} must be a positive int (planning steps, in action blocks)")
        if precision not in PRECISIONS:
            raise ValueError(f"{precision=} must be one of {PRECISIONS} (the predictor's compute precision)")
        super().__init__(predictor, device=device, batch_size=torch.Size([]))
        self.world_model.eval()
        A = predictor.action_dim
        low = torch.as_tensor(action_low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(action_high, dtype=torch.float32).reshape(-1)
        if low.shape != (A,) or high.shape != (A,) or bool((low >= high).any()):
            raise ValueError(
                f"action bounds must be two [{A}] tensors with low < high everywhere, got "
                f"{tuple(low.shape)} and {tuple(high.shape)}"
            )
        self.horizon = horizon
        self.precision = precision
        D = int(predictor.latent_dim)
        if cost_transform is not None:
            cost_transform = torch.as_tensor(cost_transform, dtype=torch.float32, device=device)
            if cost_transform.shape != (D, D) or not bool(torch.isfinite(cost_transform).all()):
                raise ValueError(f"cost_transform must be a finite [{D}, {D}] matrix, got "
                                 f"{tuple(cost_transform.shape)}")  # fmt: skip
        self.cost_transform = cost_transform
        # whether predict_next takes the leading tokens every row shares (ARPredictor does)
        self._takes_shared = "shared" in inspect.signature(predictor.predict_next).parameters
        self.history = h = int(predictor.history)
        self.latent_dim = D = int(predictor.latent_dim)
        self.action_dim = A
        mod_shape = tuple(predictor.modulation_shape)
        # whether predict_next takes the window's modulations as one per token (ARPredictor does);
        # otherwise they are stacked into [*, h, *modulation_shape] for it
        self._takes_tokens = bool(getattr(predictor, "takes_token_modulations", False))
        self.observation_spec = Composite(
            {
                CTX_LATENT: Unbounded((h, D)),
                CTX_ACTION: Unbounded((h - 1, A)),
                CTX_MODULATION: Composite(
                    {str(i): Unbounded(mod_shape, dtype=self.modulation_dtype) for i in range(h - 1)}
                ),
                CTX_VALID: Bounded(1, h, (1,), dtype=torch.int64),
                GOAL_LATENT: Unbounded((D,)),
                PLAN_STEP: Unbounded((1,), dtype=torch.int64),
            }
        )
        self.action_spec = Bounded(low.to(self.device), high.to(self.device), (A,))
        self.reward_spec = Unbounded((1,))
        self.full_done_spec = Composite(
            {
                keys.DONE: Bounded(False, True, (1,), dtype=torch.bool),
                keys.TERMINATED: Bounded(False, True, (1,), dtype=torch.bool),
                keys.TRUNCATED: Bounded(False, True, (1,), dtype=torch.bool),
            }
        )

    @property
    def predictor(self) -> nn.Module:
        return self.world_model

    @property
    def modulation_dtype(self) -> torch.dtype:
        """The dtype of the cached modulations: the predictor's compute dtype."""
        return torch.bfloat16 if self.precision == "bf16" else torch.float32

    def window_modulations(self, tokens: list[torch.Tensor]) -> list[torch.Tensor] | torch.Tensor:
        """The window's modulations as the predictor's ``predict_next`` takes them, from the h
        tokens' modulations ([*, *modulation_shape] each, oldest first): the list itself where the
        predictor takes one per token (``takes_token_modulations``: sliding copies nothing), else
        stacked into [*, h, *modulation_shape]."""
        if self._takes_tokens:
            return tokens
        return torch.stack(tokens, dim=tokens[0].dim() - len(self.predictor.modulation_shape))

    def autocast(self):
        """The context the predictor runs in: bf16 autocast for ``precision="bf16"``, else none.
        Entered in every reset and step (autocast is per thread: a planner's worker threads too).
        fp32 gets a null context, not ``torch.autocast(enabled=False)``, whose entering and leaving
        cost about 3 % of an fp32 planning call at 1 thread (the EPYC, idle, 2026-12-24)."""
        if self.precision != "bf16":
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=torch.bfloat16)

    def train(self, mode: bool = True) -> LatentPlanningEnv:
        """The env itself may change mode; the predictor stays in eval mode (planning needs it)."""
        super().train(mode)
        self.world_model.eval()
        return self

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        missing = [k for k in _START_KEYS if tensordict is None or k not in tensordict.keys()]
        if missing:
            raise KeyError(
                f"LatentPlanningEnv.reset needs the start context in its input, missing {missing}: "
                "build it with tclewm_rl.planning.make_start(latents, actions, goal_latent)"
            )
        batch = tensordict.batch_size
        with torch.no_grad(), self.autocast():
            mod = self.predictor.action_modulations(tensordict.get(CTX_ACTION)).to(self.modulation_dtype)
        out = TensorDict(
            {
                CTX_LATENT: tensordict.get(CTX_LATENT),
                CTX_ACTION: tensordict.get(CTX_ACTION),
                CTX_MODULATION: _slots(mod.unbind(-len(self.predictor.modulation_shape) - 1), batch),
                CTX_VALID: tensordict.get(CTX_VALID),
                GOAL_LATENT: tensordict.get(GOAL_LATENT),
                PLAN_STEP: torch.zeros(*batch, 1, dtype=torch.int64, device=self.device),
            },
            batch_size=batch,
            device=self.device,
        )
        out.update(self.full_done_spec.zero(batch))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION)  # [*, A]
        z = tensordict.get(CTX_LATENT)  # [*, h, D]
        n = tensordict.get(CTX_VALID)  # [*, 1]
        goal = tensordict.get(GOAL_LATENT)  # [*, D]
        step = tensordict.get(PLAN_STEP) + 1  # [*, 1]
        h = self.history
        with torch.no_grad(), self.autocast():
            new_mod = self.predictor.action_modulations(action.unsqueeze(-2)).to(self.modulation_dtype)
            ctx_mod = tensordict.get(CTX_MODULATION)
            # the window's modulations, one per token, oldest first: [*, *modulation_shape] each
            tokens = [ctx_mod.get(str(i)) for i in range(h - 1)] + [new_mod.squeeze(z.dim() - 2)]
            mod = self.window_modulations(tokens)
            ctx_action = tensordict.get(CTX_ACTION)
            window = torch.cat([ctx_action, action.unsqueeze(-2)], dim=-2)  # [*, h, A]
            if self._takes_shared:  # the window's leading tokens that every row shares
                z_next = self.predictor.predict_next(z, mod, n, shared=shared_prefix(z, window))  # [*, D]
            else:
                z_next = self.predictor.predict_next(z, mod, n)
        z_next = z_next.float()  # the latents and the cost stay fp32
        last = step >= self.horizon  # [*, 1]
        diff = z_next - goal
        if self.cost_transform is not None:  # the whitened cost: ||(z - g) W||^2
            diff = diff @ self.cost_transform
        cost = diff.square().sum(-1, keepdim=True)
        reward = torch.where(last, -cost, torch.zeros_like(cost))
        return TensorDict(
            {
                CTX_LATENT: torch.cat([z[..., 1:, :], z_next.unsqueeze(-2)], dim=-2),
                CTX_ACTION: window[..., 1:, :],
                CTX_MODULATION: _slots(tokens[1:], tensordict.batch_size),  # slid: no copy
                CTX_VALID: (n + 1).clamp(max=self.history),
                GOAL_LATENT: goal,
                PLAN_STEP: step,
                keys.REWARD: reward,
                keys.DONE: last.clone(),
                keys.TERMINATED: torch.zeros_like(last),
                keys.TRUNCATED: last,
            },
            batch_size=tensordict.batch_size,
            device=self.device,
        )


def _slots(tokens, batch) -> TensorDict:
    """The ``"ctx_modulation"`` entry: the context tokens' modulations as ``"0"``, ``"1"``, ...,
    oldest first (references, not copies)."""
    return TensorDict({str(i): t for i, t in enumerate(tokens)}, batch_size=batch)


def make_start(
    latents: torch.Tensor,
    actions: torch.Tensor,
    goal_latent: torch.Tensor,
    *,
    history: int,
) -> TensorDict:
    """A start for :meth:`LatentPlanningEnv.reset` from the frames seen so far.

    Args:
        latents: the last n latents [*, n, D], oldest first (n >= 1; only the last h are kept).
        actions: the action blocks taken after all but the last of them, z-scored: [*, n − 1, A].
        goal_latent: [*, D].
        history: h, the predictor's history (``env.history``): the last h latents are kept, fewer
            are left-padded to h slots.

    Examples:
        >>> start = make_start(torch.randn(1, 8), torch.zeros(0, 28), torch.randn(8), history=3)
        >>> start["ctx_latent"].shape, start["ctx_action"].shape, start["ctx_valid"].tolist()
        (torch.Size([3, 8]), torch.Size([2, 28]), [1])
    """
    *batch, n, D = latents.shape
    if n < 1 or actions.shape[:-1] != (*batch, n - 1):
        raise ValueError(
            f"expected latents [*, n, D] with n >= 1 and the n - 1 actions between them [*, n - 1, A]; "
            f"got latents {tuple(latents.shape)} and actions {tuple(actions.shape)}"
        )
    if goal_latent.shape != (*batch, D):
        raise ValueError(f"goal_latent must be [*, D] = {(*batch, D)}, got {tuple(goal_latent.shape)}")
    h = int(history)
    if h < 1:
        raise ValueError(f"{history=} must be >= 1")
    latents, actions = latents[..., max(n - h, 0) :, :], actions[..., max(n - h, 0) :, :]
    n = latents.shape[-2]
    pad = h - n
    A = actions.shape[-1]
    z = torch.cat([latents.new_zeros(*batch, pad, D), latents], dim=-2)
    a = torch.cat([actions.new_zeros(*batch, pad, A), actions], dim=-2)
    return TensorDict(
        {
            CTX_LATENT: z.float(),
            CTX_ACTION: a.float(),
            CTX_VALID: torch.full((*batch, 1), n, dtype=torch.int64, device=latents.device),
            GOAL_LATENT: goal_latent.float(),
        },
        batch_size=batch,
        device=latents.device,
    )


def make_latent_env(
    world_model,
    *,
    horizon: int,
    device: torch.device | str = "cpu",
    precision: str = "fp32",
    cost_transform: torch.Tensor | None = None,
) -> LatentPlanningEnv:
    """The latent env of a loaded world model (:func:`tclewm_rl.checkpoints.load_world_model`):
    its predictor, and action bounds from its action statistics and frame skip; ``cost_transform``:
    see :class:`LatentPlanningEnv`."""
    try:
        predictor = world_model["predictor"].module
        norm = world_model["action_norm"].module
    except (KeyError, AttributeError, TypeError):
        raise TypeError(
            "make_latent_env needs a world model from tclewm_rl.checkpoints.load_world_model (a "
            "TensorDictSequential with 'action_norm' and 'predictor')"
        ) from None
    k = predictor.action_dim // norm.mean.numel()
    low, high = normalized_action_bounds(norm.mean, norm.std, k)
    return LatentPlanningEnv(predictor, low, high, horizon=horizon, device=device, precision=precision,
                             cost_transform=cost_transform)  # fmt: skip
