"""The whole-task protocol: latent MPC follows the expert's subgoal images, every k steps, through
the evaluation collectors (the same fixed init states, seeds and workers as BC evaluation), and
succeeds by the task's own predicate.

For init state i the task's scripted expert is replayed once (seed
``derive_seed(seed, GOAL_STREAM, task_index, i)``, as in :mod:`~tclewm_rl.planning.goals`); its
frames at steps k, 2k, … and its last frame are the subgoals. At episode step t the MPC actor plans
towards subgoal ``min(t // k + 1, n)``: the expert's frame k steps ahead of where the expert was at
t, and its final frame once the replay has ended. The env is
:func:`~tclewm_rl.collectors.evaluate.make_eval_env` (success terminates the episode, as in LIBERO)
with the actor's primer appended, run by :func:`~tclewm_rl.collectors.demos.make_collector`.
"""

from __future__ import annotations

import functools
import logging
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import step_mdp

from tclewm_rl import keys

log = logging.getLogger(__name__)

__all__ = ["SubgoalMPC", "evaluate_task_protocol", "expert_subgoals"]


@torch.no_grad()
def expert_subgoals(suite: str, task: str, init_state: int, *, k: int, seed: int, encoder, cameras,
                    image_size: int = 64) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """The expert's subgoals from ``init_state``: latents [n, D] and agentview images [n, 3, H, W]
    of its frames at steps k, 2k, … and its last frame."""
    from tclewm_rl.collectors.evaluate import derive_seed
    from tclewm_rl.envs import list_tasks, make_expert
    from tclewm_rl.planning.goals import GOAL_STREAM, make_goal_env

    env = make_goal_env(suite, task, image_size=image_size, cameras=cameras)
    try:
        s = derive_seed(seed, GOAL_STREAM, list_tasks(suite).index(task), int(init_state))
        expert = make_expert(env, seed=s)
        td = env.reset(init_state_index=int(init_state))
        frames = []
        for t in range(1, env.max_steps + 1):
            td = env.step(expert(td))
            nxt = td.get("next")
            ended = bool(nxt.get(keys.SUCCESS).any())
            if t % k == 0 or ended:
                frames.append({c: nxt.get((keys.PIXELS, c)) for c in cameras})
            td = step_mdp(td)
            if ended:
                break
    finally:
        env.close()
    z = torch.cat([encoder(*(f[c][None] for c in cameras), return_tokens=False) for f in frames])
    return z, torch.stack([f[cameras[0]] for f in frames])


class SubgoalMPC(TensorDictModuleBase):
    """Writes the current subgoal latent of the episode (from its ``eval_slot`` and ``step``), then
    runs the MPC actor. Subgoals are replayed once per init state, when first needed."""

    def __init__(self, actor, *, suite: str, task: str, k: int, seed: int, rollouts_per_task: int,
                 image_size: int) -> None:  # fmt: skip
        super().__init__()
        self.actor, self.k = actor, int(k)
        self.spec = dict(suite=suite, task=task, seed=seed, image_size=image_size)
        self.rollouts = int(rollouts_per_task)
        self.subgoals: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        self.in_keys = [*actor.in_keys, "eval_slot", keys.STEP]
        self.out_keys = list(actor.out_keys)

    def subgoals_of(self, init_state: int):
        if init_state not in self.subgoals:
            self.subgoals[init_state] = expert_subgoals(
                init_state=init_state, k=self.k, encoder=self.actor.encoder, cameras=self.actor.cameras,
                **self.spec,
            )  # fmt: skip
        return self.subgoals[init_state]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        from tclewm_rl.planning.latent_env import GOAL_LATENT

        slot = int(tensordict.get("eval_slot").reshape(-1)[0])
        z, _ = self.subgoals_of(slot % self.rollouts)
        t = int(tensordict.get(keys.STEP).reshape(-1)[0])
        tensordict.set(GOAL_LATENT, z[min(t // self.k, len(z) - 1)].expand(*tensordict.batch_size, -1))
        return self.actor(tensordict)


def make_subgoal_actor(wm_checkpoint: str, suite: str, task: str, *, k: int, horizon: int, execute_blocks,
                       optim_steps: int, num_candidates: int, top_k: int, seed: int, task_index: int,
                       rollouts_per_task: int, image_size: int):  # fmt: skip
    """Built in each collector worker: the world model's MPC actor behind subgoals and a seeder."""
    from tclewm_rl.checkpoints import load_world_model
    from tclewm_rl.collectors.evaluate import RolloutSeeder
    from tclewm_rl.planning.mpc import make_mpc_actor

    wm, meta = load_world_model(wm_checkpoint)
    cameras = tuple(meta["model_config"]["encoder"]["views"])
    actor = make_mpc_actor(wm, horizon=horizon, execute_blocks=execute_blocks, optim_steps=optim_steps,
                           num_candidates=num_candidates, top_k=top_k, cameras=cameras)  # fmt: skip
    sub = SubgoalMPC(actor, suite=suite, task=task, k=k, seed=seed, rollouts_per_task=rollouts_per_task,
                     image_size=image_size)  # fmt: skip
    # the planner draws from torch's global stream: each rollout reseeds it (RolloutSeeder)
    return RolloutSeeder(sub, torch.manual_seed, base_seed=seed, task_index=task_index,
                         rollouts_per_task=rollouts_per_task)  # fmt: skip


def _primed_env(actor_primer, **kw):
    from tclewm_rl.collectors.evaluate import make_eval_env

    env = make_eval_env(**kw)
    env.append_transform(actor_primer())
    return env


def evaluate_task_protocol(
    wm_checkpoint: str,
    suite: str,
    tasks: list[str],
    *,
    k: int = 20,
    horizon: int = 5,
    execute_blocks: int | None = None,
    optim_steps: int = 30,
    num_candidates: int = 300,
    top_k: int = 30,
    rollouts_per_task: int = 10,
    workers: int = 1,
    max_steps: int | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Roll the subgoal-following MPC out from the first ``rollouts_per_task`` fixed evaluation init
    states of each task through the evaluation collector; success is the task's own predicate.

    Returns ``{"tasks": {task: {"success", "rollouts"}}, "rollouts": [records]}``.
    """
    from tclewm_rl.checkpoints import load_world_model
    from tclewm_rl.collectors.demos import make_collector, split_rollout
    from tclewm_rl.collectors.evaluate import ENV_STREAM, derive_seed
    from tclewm_rl.envs import list_tasks
    from tclewm_rl.planning.mpc import make_mpc_actor

    wm, meta = load_world_model(wm_checkpoint)
    enc = meta["model_config"]["encoder"]
    image_size, cameras = int(enc["image_size"]), tuple(enc["views"])
    probe = make_mpc_actor(wm, horizon=horizon, execute_blocks=execute_blocks, optim_steps=1,
                           num_candidates=2, top_k=2, cameras=cameras)  # fmt: skip
    primer = probe.make_tensordict_primer
    suite_tasks = list_tasks(suite)
    records: list[dict] = []
    R = rollouts_per_task
    for task in tasks:
        tid = suite_tasks.index(task)
        nw = min(workers, R)
        slots = list(range(R))
        env_fns = [
            functools.partial(_primed_env, primer, suite=suite, task=task, slots=slots[w::nw], num_states=R,
                              image_size=image_size, cameras=cameras, max_steps=max_steps,
                              seed=derive_seed(seed, ENV_STREAM, tid, w))
            for w in range(nw)
        ]  # fmt: skip
        factory = functools.partial(
            make_subgoal_actor, wm_checkpoint, suite, task, k=k, horizon=horizon,
            execute_blocks=execute_blocks, optim_steps=optim_steps, num_candidates=num_candidates,
            top_k=top_k, seed=seed, task_index=tid, rollouts_per_task=R, image_size=image_size,
        )  # fmt: skip
        collector = make_collector(env_fns, factory, backend="direct" if nw == 1 else "process",
                                   frames_per_batch=64, trajs_per_batch=nw)  # fmt: skip
        pending = set(slots)
        try:
            for batch in collector:
                for ep in split_rollout(batch):
                    slot = int(ep.get("eval_slot").reshape(-1)[0])
                    if slot not in pending:
                        continue
                    pending.discard(slot)
                    ok = bool(ep.get(("next", keys.SUCCESS)).any())
                    records.append({"task": task, "init_state": slot, "success": ok, "steps": ep.shape[0]})
                if not pending:
                    break
        finally:
            collector.shutdown()
        log.info(
            "task protocol %s: %d of %d", task, sum(r["success"] for r in records if r["task"] == task), R
        )
    per_task = {
        t: {"success": sum(r["success"] for r in rs) / len(rs), "rollouts": len(rs)}
        for t in tasks
        if (rs := [r for r in records if r["task"] == t])
    }
    return {"tasks": per_task, "rollouts": records}
