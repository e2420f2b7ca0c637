"""Meta-World's scripted experts through our TorchRL collector into our on-disk dataset.

Until ``collect_demonstrations`` reads the benchmark interface (``--suite metaworld`` in
``examples/collect_demos.py``), this drives the same pieces it uses (``make_collector``,
``split_rollout``, ``episode_succeeded``, ``DemoDataset``) with the Meta-World env and expert, and
records the expert success per task in the manifest as the collection record does.
"""

from __future__ import annotations

import functools

import pytest
import torch

pytest.importorskip("metaworld", reason="an optional extra: TCLEWM_EXTRAS=...,metaworld")

from tclewm_rl import keys as K  # noqa: E402
from tclewm_rl.collectors.demos import episode_succeeded, make_collector, split_rollout  # noqa: E402
from tclewm_rl.data import DemoDataset  # noqa: E402
from tclewm_rl.envs.benchmark import get_benchmark  # noqa: E402

TASK = "drawer-open-v3"


def _env(task, seed, max_steps):
    return get_benchmark("metaworld").make_env(task, image_size=32, seed=seed, max_steps=max_steps)


def _expert(task):
    bench = get_benchmark("metaworld")
    env = bench.make_env(task, cameras=())
    try:
        return bench.make_expert(env)
    finally:
        env.close()


def test_scripted_expert_demos_through_a_torchrl_collector_into_a_dataset(tmp_path):
    bench = get_benchmark("metaworld")
    max_steps = 120  # drawer-open's expert succeeds within ~100 steps; the full 500 only cost time here
    collector = make_collector(
        [functools.partial(_env, TASK, 0, max_steps)],
        functools.partial(_expert, TASK),
        backend="direct",
        frames_per_batch=max_steps,
    )
    episodes, attempts = [], 0
    try:
        for batch in collector:
            for ep in split_rollout(batch):
                attempts += 1
                if episode_succeeded(ep):
                    episodes.append(ep)
            if len(episodes) >= 2 or attempts >= 4:
                break
    finally:
        collector.shutdown()
    assert len(episodes) == 2, f"expert succeeded {len(episodes)}/{attempts}"
    per_task = {TASK: {"attempts": attempts, "successes": 2, "expert_success_rate": 2 / attempts}}
    ds = DemoDataset.create(
        tmp_path / "mw",
        capacity=attempts * max_steps,
        info={"suite": "metaworld", "tasks": [TASK], "collection": {"per_task": per_task}},
    )
    ds.append_episodes(episodes, episode_info=[{"task": TASK}] * 2)
    ds.set_status("complete")

    again = DemoDataset.open(tmp_path / "mw")
    assert again.num_episodes == 2
    assert again.manifest["collection"]["per_task"][TASK]["expert_success_rate"] == 2 / attempts
    ep = again.episode(1)
    assert ep.shape == (max_steps,)
    assert ep["action"].shape == (max_steps, 4) and ep["action"].abs().max() <= 1
    assert ep["pixels", "top_cap2"].shape == (max_steps, 3, 32, 32)
    assert not torch.equal(ep["pixels", "top_cap2"][0], ep["pixels", "top_cap2"][-1])  # the arm moved
    assert ep["privileged", "state"].shape == (max_steps, 39)
    assert bool(ep[K.NEXT, K.SUCCESS][-1]) and bool(ep[K.NEXT, K.TRUNCATED][-1])
    assert int(ep[K.TASK_ID][0]) == bench.task_id(TASK)
    # the two demonstrations start from different layouts (the env's seeded generator)
    first = again.episode(0)["privileged", "state"][0]
    assert not torch.equal(first, ep["privileged", "state"][0])
