"""The env API dispatches through the benchmark interface: our suites are TableTopBenchmark, a user's
own benchmark is reached by 'package.module:attribute', and an env knows the benchmark that built it."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import InitTracker, TransformedEnv

from tclewm_rl.envs import (
    TableTopBenchmark,
    env_benchmark,
    get_benchmark,
    list_suites,
    list_tasks,
    make_env,
    make_expert,
    suite_spec,
)

USER = "tests.envs.pointmass_bench:PointMassBenchmark"


def test_our_suites_are_table_top_benchmarks_with_their_old_constants():
    from tclewm_rl import keys
    from tclewm_rl.envs.init_states import N_INIT_STATES

    assert list_suites() == ["spatial", "object", "goal", "long"]
    for suite in [*list_suites(), "smoke"]:
        bench = get_benchmark(suite)
        assert isinstance(bench, TableTopBenchmark) and bench.list_tasks() == list_tasks(suite)
        s = bench.spec
        assert (s.cameras, s.action_dim, s.proprio_keys) == (keys.CAMERAS, keys.ACTION_DIM, keys.PROPRIO_KEYS)
        assert (s.control_hz, s.frame_skip, s.n_init_states, s.gripper_index) == (20.0, 4, N_INIT_STATES, 6)
        assert not s.keep_failed_demos and s.terminate_on_success


def test_make_expert_finds_the_benchmark_through_transforms():
    env = TransformedEnv(make_env("smoke", "pick_place_bowl", cameras=(), seed=0), InitTracker())
    assert env_benchmark(env) == (get_benchmark("smoke"), "pick_place_bowl")
    assert env.rollout(3, make_expert(env, seed=0))["action"].shape == (3, 7)


def test_a_user_benchmark_is_reached_by_its_import_path():
    spec = suite_spec(USER)
    assert (spec.action_dim, spec.cameras, spec.gripper_index, spec.frame_skip) == (2, ("top",), None, 2)
    assert list_tasks(USER) == ["reach_near", "reach_far"]
    env = TransformedEnv(make_env(USER, "reach_far", seed=0), InitTracker())
    td = env.rollout(40, make_expert(env, seed=0))
    assert td["next", "pixels", "top"].shape[-3:] == (3, 64, 64) and td["action"].shape[-1] == 2
    assert bool(td["next", "success"][-1]), "the PD expert reaches the target within the horizon"
    # fixed evaluation starts are deterministic
    a, b = env.reset(init_state_index=1), env.reset(init_state_index=1)
    assert torch.equal(a["proprio", "position"], b["proprio", "position"])
    assert torch.equal(a["pixels", "top"], b["pixels", "top"])


def test_unknown_names_list_the_valid_ones():
    with pytest.raises(KeyError, match=r"valid tasks: \['reach_near', 'reach_far'\]"):
        make_env(USER, "reach_moon")
    with pytest.raises(KeyError, match="other benchmarks: \\['metaworld', 'dmc'\\]"):
        get_benchmark("nope")
    with pytest.raises(TypeError, match="does not know its benchmark"):
        env_benchmark(object())
