"""Latent MPC as a per-step TorchRL actor: encode, keep the history, plan, execute R blocks.

:class:`MPCActor` reads an env's two camera views and a goal latent and writes a raw 7-D action
every control step. Every k steps (one action block; k = the world model's frame skip) it encodes
the current views into a latent and appends it, with the block just executed, to the history of
the last h latents and h − 1 blocks (the predictor's context). Every R blocks it plans: the
history and the goal go through the latent env's reset into
:class:`~tclewm_rl.planning.LatentCEMPlanner` (warm-started from the last plan), and the first R
blocks of the plan (un-z-scored into raw actions, clipped to [-1, 1]) are queued.

Everything that outlives a step travels in the tensordict (STYLE 17) under private keys that the
actor writes as ``("next", key)``, so TorchRL's ``step_mdp`` (``env.rollout``, the collectors)
carries them to the next step: the history (``_mpc_latents``, ``_mpc_blocks``, ``_mpc_valid``),
the action queue (``_mpc_queue``, ``_mpc_pos``) and the planner's warm start (``_plan_mean``).
Where ``is_init`` is set (TorchRL's ``InitTracker``) or the keys are absent, the row starts afresh.
In a collector, append :meth:`MPCActor.make_tensordict_primer` to the env so that its
``step_mdp`` knows the keys.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from tclewm_rl import keys
from tclewm_rl.planning.cem import PREV_PLAN, LatentCEMPlanner
from tclewm_rl.planning.latent_env import CTX_ACTION, CTX_LATENT, CTX_VALID, GOAL_LATENT

__all__ = ["MPCActor", "make_mpc_actor"]

LATENTS, BLOCKS, VALID = "_mpc_latents", "_mpc_blocks", "_mpc_valid"
QUEUE, POS = "_mpc_queue", "_mpc_pos"


class MPCActor(TensorDictModuleBase):
    """Receding-horizon latent MPC over a world model (see the module docstring).

    Args:
        encoder: ``MultiViewEncoder`` of the world model (eval mode), called on the views.
        action_norm: the world model's ``StackedActionStandardizer`` (z-scores raw blocks).
        planner: a :class:`LatentCEMPlanner` over the model's latent env; its ``execute_blocks`` is R.
        cameras: the views, in the encoder's order.

    Keyword Args:
        goal_key: where the goal latent [D] is read (the caller encodes the goal image once).

    Reads ``("pixels", view)`` per camera, ``goal_key`` and ``is_init``; writes ``"action"`` [A]
    and its state under ``("next", ...)``. Batch ``[]`` or ``[B]`` (one plan per row).

    The actor computes where the world model is (:attr:`device`, e.g. a GPU) and reads and writes
    on the tensordict's device (the simulator's, the CPU): inputs move to the model, the action
    and the state move back.
    """

    def __init__(self, encoder, action_norm, planner: LatentCEMPlanner, *, cameras=None,
                 goal_key=GOAL_LATENT) -> None:  # fmt: skip
        super().__init__()
        self.encoder = encoder.eval()
        self.action_norm = action_norm
        self.planner = planner
        if not cameras:
            raise ValueError("MPCActor needs cameras: the encoder's views, in its order")
        self.cameras = tuple(cameras)
        self.goal_key = goal_key
        env = planner.env
        self.history, self.latent_dim, self.block_dim = env.history, env.latent_dim, env.action_dim
        # A, one env action: the size the model's action standardiser was fitted on (not a guess)
        self.step_dim = int(action_norm.mean.numel())
        if self.block_dim % self.step_dim:
            raise ValueError(
                f"the latent env's action blocks have {self.block_dim} values, not a multiple of the "
                f"{self.step_dim}-D actions the standardiser was fitted on"
            )
        self.frame_skip = self.block_dim // self.step_dim
        self.execute_blocks = planner.execute_blocks
        state = (LATENTS, BLOCKS, VALID, QUEUE, POS, PREV_PLAN)
        # the carried state is an input too: collectors hand a policy its in_keys only
        self.in_keys = [*((keys.PIXELS, c) for c in self.cameras), goal_key, keys.IS_INIT, *state]
        self.out_keys = [keys.ACTION] + [("next", k) for k in state]
        self.num_plans = 0  # planning calls so far (diagnostics)

    @property
    def device(self) -> torch.device:
        """Where the world model computes (its encoder's parameters)."""
        return next(self.encoder.parameters()).device

    @torch.no_grad()
    def encode(self, *views: torch.Tensor) -> torch.Tensor:
        """Latents [*, D] of the views (uint8 [*, 3, H, W] each, in :attr:`cameras` order, on any
        device), on :attr:`device`: how the caller encodes a goal image once."""
        return self.encoder(*(v.to(self.device) for v in views), return_tokens=False)

    def make_tensordict_primer(self):
        """The ``TensorDictPrimer`` that puts the actor's state keys into an env's specs, so that the
        collectors' ``step_mdp`` carries them (as TorchRL's ``TdMpc2Planner`` does); append it to
        the env (``TransformedEnv(env, actor.make_tensordict_primer())``)."""
        from torchrl.data import Unbounded
        from torchrl.envs.transforms import TensorDictPrimer

        fresh = self._fresh((), torch.device("cpu"))
        return TensorDictPrimer(
            {k: Unbounded(shape=v.shape, dtype=v.dtype) for k, v in fresh.items()}, expand_specs=True
        )

    def _fresh(self, batch, device) -> TensorDict:
        h, D, A, Q = self.history, self.latent_dim, self.block_dim, self.execute_blocks * self.frame_skip
        return TensorDict(
            {
                LATENTS: torch.zeros(*batch, h, D, device=device),
                BLOCKS: torch.zeros(*batch, max(h - 1, 0), A, device=device),
                VALID: torch.zeros(*batch, 1, dtype=torch.int64, device=device),
                QUEUE: torch.zeros(*batch, Q, self.step_dim, device=device),
                POS: torch.full((*batch, 1), Q, dtype=torch.int64, device=device),  # empty: plan now
                PREV_PLAN: torch.zeros(*batch, self.planner.planning_horizon, A, device=device),
            },
            batch_size=batch,
            device=device,
        )

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims == 0:
            out = self.forward(tensordict.unsqueeze(0))
            tensordict.update(out.squeeze(0).select(keys.ACTION, "next"))
            return tensordict
        if tensordict.batch_dims != 1:
            raise ValueError(f"MPCActor takes batch [] or [B], got {tuple(tensordict.batch_size)}")
        if self.goal_key not in tensordict.keys():
            raise KeyError(
                f"MPCActor needs the goal latent under {self.goal_key!r} (encode the goal image once)"
            )
        # one path wherever the model is: its inputs moved to it (a no-op on the same device), the
        # action and the state moved back to the simulator's side
        here, there = tensordict.get((keys.PIXELS, self.cameras[0])).device, self.device
        work = tensordict.select(*self.in_keys, strict=False)
        out = self._forward(work if here == there else work.to(there)).select(*self.out_keys)
        return tensordict.update(out if here == there else out.to(here))

    def _forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """:meth:`forward` on a [B] tensordict on :attr:`device`."""
        B, device = tensordict.batch_size, self.device
        goal = tensordict.get(self.goal_key)
        state = self._fresh(B, device)
        carried = tensordict.select(*state.keys(), strict=False)
        if set(carried.keys()) == set(state.keys()):  # a running episode: keep its state, unless is_init
            init = tensordict.get(keys.IS_INIT, None)
            keep = torch.ones(B, dtype=torch.bool, device=device) if init is None else ~init.reshape(B).bool()
            for key in state.keys():
                c = carried.get(key)
                state.set(key, torch.where(keep.view(-1, *[1] * (c.dim() - 1)), c, state.get(key)))
        pos, queue = state.get(POS).squeeze(-1), state.get(QUEUE)  # [B], [B, Q, 7]
        Q, k = queue.shape[-2], self.frame_skip
        # a block boundary: the first step of an episode, or k steps since the last one
        boundary = (state.get(VALID).squeeze(-1) == 0) | (pos % k == 0)
        if bool(boundary.any()):
            self._append_frame(tensordict, state, boundary, queue, pos)
        need = pos >= Q
        if bool(need.any()):
            self._plan(state, goal, need)
            pos = state.get(POS).squeeze(-1)
            queue = state.get(QUEUE)
        action = queue[torch.arange(B[0]), pos]  # [B, 7]
        state.set(POS, (pos + 1).unsqueeze(-1))
        tensordict.set(keys.ACTION, action)
        for key in state.keys():
            tensordict.set(("next", key), state.get(key))
        return tensordict

    def _append_frame(self, td, state, rows, queue, pos) -> None:
        """Encode the current views of ``rows`` and push the latent (and the block that led to it)."""
        views = [td.get((keys.PIXELS, c))[rows] for c in self.cameras]
        z = self.encoder(*views, return_tokens=False)  # [n, D]
        lat, blk, n = state.get(LATENTS).clone(), state.get(BLOCKS).clone(), state.get(VALID).clone()
        k = self.frame_skip
        for j, r in enumerate(rows.nonzero().flatten().tolist()):
            if int(n[r]) > 0 and self.history > 1:  # the block just executed: the k actions before pos
                p = int(pos[r])
                raw = queue[r, p - k : p].reshape(1, 1, -1)  # [1, 1, k·7]
                blk[r] = torch.cat([blk[r, 1:], self.action_norm(raw)[0]], 0)
            lat[r] = torch.cat([lat[r, 1:], z[j : j + 1]], 0)
            n[r] = min(int(n[r]) + 1, self.history)
        state.set(LATENTS, lat)
        state.set(BLOCKS, blk)
        state.set(VALID, n)

    def _plan(self, state, goal, rows) -> None:
        """Plan for ``rows`` from their history and queue the first R blocks as raw actions."""
        idx = rows.nonzero().flatten()
        start = TensorDict(
            {
                CTX_LATENT: state.get(LATENTS)[idx],
                CTX_ACTION: state.get(BLOCKS)[idx],
                CTX_VALID: state.get(VALID)[idx],
                GOAL_LATENT: goal[idx].float(),
            },
            batch_size=[len(idx)],
            device=goal.device,
        )
        td = self.planner.env.reset(start)
        # the warm start: the last plan (zeros in a new episode, i.e. a cold start)
        td.set(PREV_PLAN, state.get(PREV_PLAN)[idx])
        out = self.planner(td)
        plan = out.get(self.planner.plan_key)  # [n, H, A] z-scored
        R, k = self.execute_blocks, self.frame_skip
        raw = self._unnormalize(plan[:, :R])  # [n, R, k, A]
        queue, prev, pos = state.get(QUEUE).clone(), state.get(PREV_PLAN).clone(), state.get(POS).clone()
        queue[idx] = raw.reshape(len(idx), R * k, self.step_dim).clamp(-1.0, 1.0)
        prev[idx] = plan
        pos[idx] = 0
        state.set(QUEUE, queue)
        state.set(PREV_PLAN, prev)
        state.set(POS, pos)
        self.num_plans += len(idx)

    def _unnormalize(self, blocks: torch.Tensor) -> torch.Tensor:
        """z-scored blocks [*, k·A] → raw actions [*, k, A]."""
        shaped = blocks.unflatten(-1, (self.frame_skip, self.step_dim))
        return shaped * self.action_norm.std + self.action_norm.mean


def make_mpc_actor(
    world_model,
    *,
    horizon: int = 5,
    execute_blocks: int | None = None,
    optim_steps: int = 30,
    num_candidates: int = 300,
    top_k: int = 30,
    cameras=None,
    device=None,
    compile: bool = False,
    workers: int = 1,
    precision: str = "fp32",
    cost_transform: torch.Tensor | None = None,
) -> MPCActor:
    """The MPC actor of a loaded world model (:func:`tclewm_rl.checkpoints.load_world_model`).

    ``compile``: the predictor's planning path through ``torch.compile``
    (:meth:`~tclewm_rl.modules.predictor.ActionConditionedPredictor.compile_planning`);
    ``workers``: Python threads stepping the candidates (:class:`LatentCEMPlanner`). Both leave
    each prediction as it is to float rounding; CEM's iterations can amplify that rounding, so a
    plan is reproducible under the same settings, not across them. ``precision="bf16"``: the
    predictor under bf16 autocast (:class:`~tclewm_rl.planning.LatentPlanningEnv`; fast only with
    bf16 matrix units), which changes the predictions by bf16's rounding. ``device``: where the
    latent env plans, by default the world model's (load it there:
    ``load_world_model(path, device="cuda")``); the simulator's tensordicts may stay on the CPU.
    ``cost_transform``: the whitened cost's ``W`` (:mod:`tclewm_rl.planning.whitening`), ``None`` for
    the squared L2."""
    from tclewm_rl.planning.latent_env import make_latent_env

    model_device = next(world_model.parameters()).device
    device = model_device if device is None else torch.device(device)
    if device != model_device:
        raise ValueError(
            f"device={device} but the world model is on {model_device}: load it there "
            f"(load_world_model(path, device={str(device)!r})) or leave device out"
        )

    if compile:
        world_model["predictor"].module.compile_planning(threads=1 if workers > 1 else 0)
    env = make_latent_env(world_model, horizon=horizon, device=device, precision=precision,
                          cost_transform=cost_transform)  # fmt: skip
    planner = LatentCEMPlanner(
        env, horizon, optim_steps, num_candidates, top_k, execute_blocks=execute_blocks, workers=workers
    )
    if cameras is None:  # the views the world model's encoder reads, in its order
        cameras = tuple(k[-1] for k in world_model["encoder"].in_keys)
    return MPCActor(
        world_model["encoder"].module, world_model["action_norm"].module, planner, cameras=cameras
    )
