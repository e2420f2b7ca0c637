"""CEM over the latent env, on TorchRL's ``CEMPlanner``, with what LeWM's planner adds to it.

:class:`LatentCEMPlanner` subclasses :class:`torchrl.modules.CEMPlanner` and keeps its loop: draw
candidates from a Gaussian per step of the horizon, clip them to the env's action spec, roll every
candidate through the env, score the returns with post-``done`` rewards masked (TorchRL's
``_mask_post_done_reward``), refit mean and std to the top k. It adds LeWM's parts
(public LeWM code; docs/design.md "Latent planning"):

- the current mean is kept as candidate 0 (a plan never gets worse than its mean by resampling);
- the whole planned sequence (the final mean, [H, A]) is returned under ``"plan"``, not just the
  first action;
- a warm start: the previous plan, carried in the tensordict as ``("next", "_plan_mean")``
  (STYLE 17; TorchRL's ``TdMpc2Planner`` does the same with its ``prev_mean_key``), shifted by the
  R executed blocks and padded with zeros (the dataset's mean action in z-scored units), is the
  first mean of the next call, except where ``is_init`` says the episode just started;
- a receding horizon: ``execute_blocks`` = R, how many blocks of each plan the caller executes
  before it re-plans (LeWM: all H).

How the candidates are rolled out is ``rollout``: ``"step"`` (the default) steps the env with
TorchRL's ``env.step`` and ``step_mdp`` and keeps only the rewards and done flags of each step;
``"rollout"`` calls ``env.rollout`` as ``CEMPlanner`` does. The two give the same plan;
``env.rollout`` also stacks every step's whole state into one trajectory (``maybe_dense_stack``:
about 37 MB per iteration at LeWM's settings, mostly the cached modulations), which CEM never reads
and which cost about a quarter of a planning call here (``benchmarks/planning.py`` times both).

:func:`bare_cem_plan` is the same algorithm as one batched loop on the predictor without TorchRL
(the speed reference of ``benchmarks/planning.py``); with the same seed both give the same plan.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.envs.utils import step_mdp
from torchrl.modules.planners import CEMPlanner
from torchrl.modules.planners.cem import _PrecomputedActionsSequentialSetter
from torchrl.modules.planners.common import _mask_post_done_reward, _planning_done_keys

from tclewm_rl import keys
from tclewm_rl.modules.predictor import shared_prefix
from tclewm_rl.planning.latent_env import (
    CTX_ACTION,
    CTX_LATENT,
    CTX_MODULATION,
    CTX_VALID,
    GOAL_LATENT,
    LatentPlanningEnv,
)

__all__ = ["PLAN", "PREV_PLAN", "LatentCEMPlanner", "bare_cem_plan"]

PLAN = "plan"  # [H, A]: the whole planned sequence of action blocks (z-scored)
PREV_PLAN = "_plan_mean"  # [H, A]: the last plan, carried as ("next", PREV_PLAN) for the warm start


class LatentCEMPlanner(CEMPlanner):
    """CEM planner over a :class:`~tclewm_rl.planning.LatentPlanningEnv` (LeWM's defaults).

    Args:
        env: the latent env; its ``horizon`` must equal ``planning_horizon`` (the env rewards the
            last planning step only).
        planning_horizon: H, action blocks per plan (LeWM: 5).
        optim_steps: CEM iterations (LeWM: 30; 10 in its paper for tasks other than PushT).
        num_candidates: candidates per iteration (LeWM: 300).
        top_k: elite candidates the mean and std are refitted to (LeWM: 30).

    Keyword Args:
        execute_blocks: R, blocks executed per plan before re-planning (default H); the warm start
            shifts the previous plan by R.
        keep_mean: keep the current mean as candidate 0.
        warm_start: start from the shifted previous plan when the input carries one.
        init_std: the std of the first iteration (1 = the dataset's action spread, z-scored).
        rollout: ``"step"`` (env.step + step_mdp, keeping rewards and done flags) or ``"rollout"``
            (``env.rollout``, as ``CEMPlanner``); the same plan either way.
        workers: Python threads that step the candidates (``rollout="step"``), each its share of
            them with one torch thread (the plan is the same to float rounding). Where the
            predictor's planning path is compiled (``compile_planning(threads=1)``), a thread holds
            the GIL only between fused graphs; eager, the Python between the many small operations
            holds it. Since the compiled graphs fuse the window's attention, 2 torch threads are as
            fast on 2 cores (the Speed section of docs/planning.md).
        plan_key, prev_plan_key, is_init_key: where the plan is written, the previous plan read,
            and the reset flag read.

    Writes ``"action"`` (the first block [*, A]), ``plan_key`` [*, H, A] and
    ``("next", prev_plan_key)`` [*, H, A].

    Examples:
        >>> from tclewm_rl.modules import PredictorConfig, make_predictor
        >>> from tclewm_rl.planning import LatentPlanningEnv, make_start
        >>> net = make_predictor(PredictorConfig(depth=1, heads=2, dim_head=8, mlp_dim=32,
        ...                                      proj_hidden=32), latent_dim=16)
        >>> env = LatentPlanningEnv(net, -torch.ones(28), torch.ones(28), horizon=5)
        >>> planner = LatentCEMPlanner(env, 5, optim_steps=3, num_candidates=20, top_k=4)
        >>> start = env.reset(make_start(torch.randn(3, 16), torch.zeros(2, 28), torch.randn(16), history=3))
        >>> out = planner(start)
        >>> out["action"].shape, out["plan"].shape, out["next", "_plan_mean"].shape
        (torch.Size([28]), torch.Size([5, 28]), torch.Size([5, 28]))
    """

    def __init__(
        self,
        env: LatentPlanningEnv,
        planning_horizon: int = 5,
        optim_steps: int = 30,
        num_candidates: int = 300,
        top_k: int = 30,
        *,
        execute_blocks: int | None = None,
        keep_mean: bool = True,
        warm_start: bool = True,
        init_std: float = 1.0,
        rollout: str = "step",
        workers: int = 1,
        plan_key: NestedKey = PLAN,
        prev_plan_key: NestedKey = PREV_PLAN,
        is_init_key: NestedKey = keys.IS_INIT,
    ) -> None:
        for name, value in (("planning_horizon", planning_horizon), ("optim_steps", optim_steps),
                            ("num_candidates", num_candidates), ("top_k", top_k)):  # fmt: skip
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}={value!r} must be a positive int")
        if not 2 <= top_k <= num_candidates:
            raise ValueError(f"{top_k=} must be in [2, num_candidates={num_candidates}] (the std needs 2)")
        env_horizon = getattr(env, "horizon", planning_horizon)
        if env_horizon != planning_horizon:
            raise ValueError(
                f"the env rewards planning step {env_horizon} but {planning_horizon=}; build the env with "
                f"horizon={planning_horizon}"
            )
        R = planning_horizon if execute_blocks is None else int(execute_blocks)
        if not 1 <= R <= planning_horizon:
            raise ValueError(f"execute_blocks={execute_blocks} must be in [1, H={planning_horizon}]")
        if not init_std > 0:
            raise ValueError(f"{init_std=} must be > 0")
        if rollout not in ("step", "rollout"):
            raise ValueError(f"{rollout=} must be 'step' (env.step loop) or 'rollout' (env.rollout)")
        if not isinstance(workers, int) or workers < 1:
            raise ValueError(f"{workers=} must be a positive int (Python threads stepping the candidates)")
        if workers > 1 and rollout != "step":
            raise ValueError(f"{workers=} splits the env.step loop: use rollout='step'")
        super().__init__(env, planning_horizon, optim_steps, num_candidates, top_k)
        self.execute_blocks = R
        self.keep_mean = keep_mean
        self.warm_start = warm_start
        self.init_std = float(init_std)
        self.rollout = rollout
        self.workers = workers
        self.plan_key = plan_key
        self.prev_plan_key = prev_plan_key
        self.next_prev_plan_key = (
            "next",
            *((prev_plan_key,) if isinstance(prev_plan_key, str) else prev_plan_key),
        )
        self.is_init_key = is_init_key
        self.out_keys = [self.action_key, plan_key, self.next_prev_plan_key]

    def initial_mean(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The first mean [*, 1, H, A]: zeros, or the previous plan shifted by R where it is given
        and the row's ``is_init`` is not set."""
        batch = tensordict.batch_size
        H, A = self.planning_horizon, self.action_spec.shape[-1]
        mean = torch.zeros(*batch, 1, H, A, device=tensordict.device, dtype=self.action_spec.dtype)
        prev = tensordict.get(self.prev_plan_key, None) if self.warm_start else None
        if prev is None:
            return mean
        if prev.shape != (*batch, H, A):
            raise ValueError(
                f"the previous plan {self.prev_plan_key!r} is {tuple(prev.shape)}, expected {(*batch, H, A)}"
            )
        R = self.execute_blocks
        shifted = torch.cat([prev[..., R:, :], prev.new_zeros(*batch, R, A)], dim=-2).unsqueeze(-3)
        init = tensordict.get(self.is_init_key, None)
        if init is None:
            return shifted.to(mean.dtype)
        fresh = init.reshape(*batch, 1, 1, 1).to(torch.bool)
        return torch.where(fresh, mean, shifted.to(mean.dtype))

    @torch.no_grad()
    def planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        """CEMPlanner's loop with a warm start and the mean as candidate 0; returns the plan [*, H, A]."""
        batch = tensordict.batch_size
        N, K, H = self.num_candidates, self.top_k, self.planning_horizon
        A = self.action_spec.shape[-1]
        K_DIM, TIME_DIM = -3, -2  # of [*, N, H, A] actions and [*, N, H, 1] rewards
        state_keys = [*self.env.observation_spec.keys(True, True), *self.env.done_keys]
        start = tensordict.select(*state_keys, strict=False)
        start = start.unsqueeze(-1).expand(*batch, N).to_tensordict()  # [*, N]
        mean = self.initial_mean(tensordict)  # [*, 1, H, A]
        std = torch.full_like(mean, self.init_std)
        done_keys = _planning_done_keys(self.env)
        for _ in range(self.optim_steps):
            actions = mean + std * torch.randn(*batch, N, H, A, device=mean.device, dtype=mean.dtype)
            if self.keep_mean:
                actions[..., :1, :, :] = mean
            actions = self.action_spec.project(actions)
            rollout = self._imagine(start, actions, done_keys)  # [*, N, H]
            returns = _mask_post_done_reward(
                rollout, reward_key=self.reward_key, done_key=done_keys, time_dim=TIME_DIM
            ).sum(dim=TIME_DIM, keepdim=True)  # [*, N, 1, 1]
            _, top = returns.topk(K, dim=K_DIM)  # [*, K, 1, 1]
            best = actions.gather(K_DIM, top.expand(*batch, K, H, A))
            mean = best.mean(dim=K_DIM, keepdim=True)
            std = best.std(dim=K_DIM, keepdim=True)
        return self.action_spec.project(mean.squeeze(K_DIM))  # [*, H, A]

    def _imagine(self, start: TensorDictBase, actions: torch.Tensor, done_keys) -> TensorDictBase:
        """Roll every candidate [*, N] through the env with its actions [*, N, H, A]; returns the
        steps' rewards and done flags (and, with ``rollout="rollout"``, everything) as [*, N, H]."""
        H = actions.shape[-2]
        if self.rollout == "rollout":
            return self.env.rollout(
                max_steps=H,
                policy=_PrecomputedActionsSequentialSetter(actions),
                auto_reset=False,
                tensordict=start.clone(False),
                break_when_any_done=False,
            )
        N = actions.shape[-3]
        W = min(self.workers, N)
        if W == 1:
            return self._step_loop(start, actions, done_keys)
        if getattr(self.env, "precision", "fp32") == "bf16" and _compiled(self.env):
            raise RuntimeError(
                f"workers={self.workers} with a compiled predictor under bf16 hangs at its first call (a "
                "known deadlock between dynamo's tracing and autocast across threads, docs/planning.md "
                "Speed): use workers=1, which is as fast on the compiled path, or the eager predictor"
            )
        bounds = [N * w // W for w in range(W + 1)]
        chunks = [(start[..., a:b], actions[..., a:b, :, :]) for a, b in zip(bounds, bounds[1:])]
        parts = list(_pool(W).map(lambda c: self._step_loop(*c, done_keys), chunks))
        return torch.cat(parts, dim=start.batch_dims - 1)  # along the candidates: [*, N, H]

    @torch.no_grad()  # grad mode is per thread: the workers' too
    def _step_loop(self, start: TensorDictBase, actions: torch.Tensor, done_keys) -> TensorDictBase:
        td, steps = start.clone(False), []
        keep = [self.reward_key, *done_keys]
        for t in range(actions.shape[-2]):
            td.set(self.action_key, actions[..., t, :])
            td = self.env.step(td)
            steps.append(td.select(*keep))
            td = step_mdp(td, keep_other=True, exclude_action=True)
        return torch.stack(steps, dim=-1)

    def forward(self, tensordict: TensorDictBase, tensordict_out=None, **kwargs) -> TensorDictBase:
        if "params" in kwargs or "vmap" in kwargs:
            raise ValueError("LatentCEMPlanner does not support functional calls")
        plan = self.planning(tensordict)
        out = tensordict if tensordict_out is None else tensordict_out
        out.set(self.action_key, plan[..., 0, :])
        out.set(self.plan_key, plan)
        out.set(self.next_prev_plan_key, plan)
        return out


_POOLS: dict[int, ThreadPoolExecutor] = {}


def _one_torch_thread() -> None:
    torch.set_num_threads(1)  # this thread's own OpenMP setting: the caller's stays as it is


def _pool(workers: int) -> ThreadPoolExecutor:
    """A process-wide pool of ``workers`` threads, each running torch on one thread."""
    if workers not in _POOLS:
        _POOLS[workers] = ThreadPoolExecutor(workers, "cem", initializer=_one_torch_thread)
    return _POOLS[workers]


@torch.no_grad()
def bare_cem_plan(
    env: LatentPlanningEnv,
    start: TensorDictBase,
    *,
    planning_horizon: int = 5,
    optim_steps: int = 30,
    num_candidates: int = 300,
    top_k: int = 30,
    init_mean: torch.Tensor | None = None,
    init_std: float = 1.0,
    keep_mean: bool = True,
) -> torch.Tensor:
    """The planner's algorithm as one batched loop on the env's predictor, without TorchRL's env
    machinery: the reference that ``benchmarks/planning.py`` times :class:`LatentCEMPlanner`
    against. Draws the same random numbers in the same order, so under the same seed it returns the
    same plan (to float rounding).

    Args:
        env: supplies the predictor, the action bounds and the precision.
        start: one reset state of ``env`` (batch ``[]``: ``env.reset(make_start(...))``).
        init_mean: [H, A] first mean (default zeros).

    Returns:
        The plan [H, A].
    """
    if start.batch_dims:
        raise ValueError(f"bare_cem_plan plans for one start (batch []), got batch {tuple(start.batch_size)}")
    net = env.predictor
    N, K, H, A, h = num_candidates, top_k, planning_horizon, env.action_dim, env.history
    low, high = env.action_spec.space.low, env.action_spec.space.high
    z0 = start.get(CTX_LATENT).expand(N, h, env.latent_dim)
    ctx_mod = start.get(CTX_MODULATION)  # the context tokens' modulations, as the env keeps them
    m0 = [ctx_mod.get(str(i)).expand(N, *ctx_mod.get(str(i)).shape) for i in range(h - 1)]
    a0 = start.get(CTX_ACTION).expand(N, h - 1, A)  # the context's blocks, for shared_prefix
    n0 = start.get(CTX_VALID).expand(N, 1)
    goal = start.get(GOAL_LATENT)
    dev = z0.device
    mean = (
        torch.zeros(1, H, A, device=dev) if init_mean is None else init_mean.reshape(1, H, A).float().to(dev)
    )
    std = torch.full_like(mean, init_std)
    for _ in range(optim_steps):
        actions = mean + std * torch.randn(N, H, A, device=dev)
        if keep_mean:
            actions[:1] = mean
        actions = torch.maximum(torch.minimum(actions, high), low)
        with env.autocast():  # the env's precision (bf16 autocast or none) for the whole rollout
            mods = net.action_modulations(actions).to(env.modulation_dtype)  # [N, H, depth, 6D]: all at once
            z, m, a, n = z0, m0, a0, n0
            for t in range(H):
                m = [*m, mods[:, t]]  # the window's h modulations [N, depth, 6D], one per token
                a = torch.cat([a, actions[:, t : t + 1]], dim=1)  # [N, h, A]: the window's blocks
                window = env.window_modulations(m)  # as predict_next takes the h tokens' modulations
                z_next = net.predict_next(z, window, n, shared=shared_prefix(z, a)).float()  # [N, D]
                z, m, a, n = (
                    torch.cat([z[:, 1:], z_next[:, None]], dim=1),
                    m[1:],
                    a[:, 1:],
                    (n + 1).clamp(max=h),
                )
        cost = (z_next - goal).square().sum(-1)  # [N]
        top = cost.topk(K, largest=False).indices
        best = actions[top]
        mean, std = best.mean(0, keepdim=True), best.std(0, keepdim=True)
    return torch.maximum(torch.minimum(mean[0], high), low)


def _compiled(env) -> bool:
    """Whether the env's predictor runs its planning path compiled (``compile_planning()``)."""
    pred = getattr(env.predictor, "predictor", env.predictor)
    return bool(getattr(pred, "planning_compiled", False))
