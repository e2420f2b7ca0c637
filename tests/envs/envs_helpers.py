"""Shared helpers for the env tests (imported as a top-level module: tests/ has no packages)."""

from __future__ import annotations

import numpy as np

from tclewm_rl.envs import registry


def all_tasks(include_smoke: bool = True) -> list[tuple[str, str]]:
    suites = list(registry.SUITES) + (list(registry.EXTRA_SUITES) if include_smoke else [])
    return [(s, t) for s in suites for t in registry.list_tasks(s)]


def sample_tasks(k: int, seed: int = 0) -> list[tuple[str, str]]:
    """A fixed random sample of registered tasks (fast tests), always including the smoke tasks."""
    tasks = all_tasks(include_smoke=False)
    rng = np.random.default_rng(seed)
    picked = [tasks[i] for i in sorted(rng.choice(len(tasks), size=min(k, len(tasks)), replace=False))]
    return [(s, t) for s in registry.EXTRA_SUITES for t in registry.list_tasks(s)] + picked


def run_expert_episode(env, expert, *, init_state_index: int | None = None, seed: int | None = None):
    """Roll the expert until done; returns (success, grasped_ever, steps)."""
    if seed is not None:
        env.set_seed(seed)
    kw = {} if init_state_index is None else {"init_state_index": init_state_index}
    td = env.reset(**kw)
    success = grasped = False
    for t in range(env.max_steps):
        td = expert(td)
        td = env.step(td)
        nxt = td["next"]
        grasped |= bool(nxt["grasped"])
        success |= bool(nxt["success"])
        if bool(nxt["done"]):
            return success, grasped, t + 1
        td = nxt.exclude("reward", "done", "terminated", "truncated")
    return success, grasped, env.max_steps
