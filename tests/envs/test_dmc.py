"""The DeepMind Control benchmark (``--suite dmc``): spec, keys, init states, data policy, state
restoration, and frames that are dm_control's own camera even beside one of our suites' envs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs, step_mdp

from tclewm_rl import keys
from tclewm_rl.envs.benchmark import get_benchmark
from tclewm_rl.envs.dmc import CAMERA, DEFAULT_VISUALS, DMCBenchmark, DMCEnv, RandomDataPolicy


@pytest.fixture(scope="module")
def bench() -> DMCBenchmark:
    return get_benchmark("dmc")


def test_registry_gives_the_dmc_benchmark(bench):
    assert isinstance(bench, DMCBenchmark)
    assert {"reacher-easy", "reacher-hard"} <= set(bench.list_tasks())
    assert bench.task_id("reacher-hard") == bench.list_tasks().index("reacher-hard")
    with pytest.raises(LookupError, match="valid tasks"):
        bench.task_id("reacher-medium")
    assert bench.episode_length("reacher-easy") == 200


@pytest.mark.parametrize("task", ["reacher-easy", "reacher-hard"])
def test_spec_matches_the_env(bench, task):
    env = bench.make_env(task, seed=0)
    try:
        check_env_specs(env)
        s = bench.spec
        assert env.action_spec.shape == (s.action_dim,) == (2,)
        assert s.gripper_index is None and s.keep_failed_demos and not s.terminate_on_success
        assert env.control_hz == pytest.approx(s.control_hz)  # 1 / (0.02 s x action repeat 2)
        assert s.frame_skip == 5 and s.cameras == (CAMERA,)
        obs = env.observation_spec
        for key in s.proprio_keys:
            assert key in obs.keys(True, True)
        assert env.task_id == bench.task_id(task)
    finally:
        env.close()


@pytest.mark.parametrize("size", [64, 96])
def test_keys_and_shapes(bench, size):
    env = bench.make_env("reacher-easy", image_size=size, seed=0)
    try:
        td = env.rollout(4, bench.make_expert(env, seed=0), break_when_any_done=False)
    finally:
        env.close()
    assert td["next", keys.PIXELS, CAMERA].shape == (4, 3, size, size)
    assert td["next", keys.PIXELS, CAMERA].dtype == torch.uint8
    assert td["action"].shape == (4, 2) and td["action"].dtype == torch.float32
    assert td["action"].abs().max() <= 1
    for k in (keys.JOINT_POS, keys.JOINT_VEL):
        assert td["next", k[0], k[1]].shape == (4, 2) and td["next", k[0], k[1]].dtype == torch.float32
    for k, n in (("qpos", 2), ("qvel", 2), ("target_pos", 2)):
        assert td["next", keys.PRIVILEGED, k].shape == (4, n)
    assert torch.equal(td["next", keys.PRIVILEGED, "qpos"], td["next", keys.PROPRIO, "joint_pos"])
    assert td["next", keys.STEP].tolist() == [1, 2, 3, 4]
    assert td["next", keys.SUCCESS].shape == (4, 1) and td["next", keys.REWARD].shape == (4, 1)
    # the pixels move with the arm: a random policy's frames are not all the same
    px = td["next", keys.PIXELS, CAMERA]
    assert not torch.equal(px[0], px[-1])


def test_no_cameras_drops_pixels_and_bad_options_are_refused(bench):
    env = bench.make_env("reacher-easy", cameras=(), seed=0)
    try:
        assert keys.PIXELS not in env.reset().keys()
    finally:
        env.close()
    with pytest.raises(ValueError, match="one camera"):
        DMCEnv("reacher-easy", cameras=("agentview",))
    with pytest.raises(ValueError, match="valid tasks"):
        DMCEnv("cheetah-run")


def test_truncates_at_the_episode_length_and_never_ends_on_success(bench):
    env = bench.make_env("reacher-easy", cameras=(), seed=0, max_steps=7)
    try:
        td = env.rollout(50, bench.make_expert(env, seed=1))
    finally:
        env.close()
    assert td.shape == (7,) and bool(td["next", keys.TRUNCATED][-1]) and not td["next", keys.TERMINATED].any()


def test_fixed_init_states_are_deterministic_and_distinct(bench):
    a = bench.make_env("reacher-easy", seed=0)
    b = bench.make_env("reacher-easy", seed=123)  # the env's own seed does not move them
    try:
        states = []
        for i in (0, 1, 7):
            x, y = a.reset(init_state_index=i), b.reset(init_state_index=i)
            for k in ("qpos", "qvel", "target_pos"):
                assert torch.equal(x[keys.PRIVILEGED, k], y[keys.PRIVILEGED, k])
            assert torch.equal(x[keys.PIXELS, CAMERA], y[keys.PIXELS, CAMERA])
            states.append(x[keys.PRIVILEGED, "qpos"])
        assert not torch.equal(states[0], states[1]) and not torch.equal(states[1], states[2])
        # from a reset tensordict too, and out of range is refused
        z = a.reset(a.reset().update({"init_state_index": torch.tensor(7)}))
        assert torch.equal(z[keys.PRIVILEGED, "qpos"], states[2])
        with pytest.raises(IndexError, match="out of range"):
            a.reset(init_state_index=bench.spec.n_init_states)
    finally:
        a.close()
        b.close()
    # the hard task has its own states
    h = bench.make_env("reacher-hard", cameras=())
    try:
        assert not torch.equal(h.reset(init_state_index=0)[keys.PRIVILEGED, "qpos"], states[0])
    finally:
        h.close()


def test_eval_init_states_cycle_and_random_resets_follow_the_seed(bench):
    env = bench.make_env("reacher-easy", cameras=(), eval_init_states=True)
    ref = bench.make_env("reacher-easy", cameras=())
    try:
        for i in range(3):
            assert torch.equal(env.reset()[keys.PRIVILEGED, "qpos"],
                               ref.reset(init_state_index=i)[keys.PRIVILEGED, "qpos"])  # fmt: skip
    finally:
        env.close()
        ref.close()
    draws = []
    for _ in range(2):
        e = bench.make_env("reacher-easy", cameras=(), seed=5)
        draws.append(torch.stack([e.reset()[keys.PRIVILEGED, "qpos"] for _ in range(3)]))
        e.close()
    assert torch.equal(draws[0], draws[1]) and not torch.equal(draws[0][0], draws[0][1])


def test_data_policy_is_seeded_and_batched(bench):
    env = bench.make_env("reacher-easy", cameras=(), seed=0)
    try:
        runs = [env.rollout(20, bench.make_expert(env, seed=3), break_when_any_done=False)["action"]
                for _ in range(2)]  # fmt: skip
        other = env.rollout(20, bench.make_expert(env, seed=4), break_when_any_done=False)["action"]
    finally:
        env.close()
    assert torch.equal(runs[0], runs[1]) and not torch.equal(runs[0], other)
    # uniform on [-1, 1]: both signs and most of the box within 20 draws per joint
    assert runs[0].min() < -0.5 and runs[0].max() > 0.5
    from tensordict import TensorDict

    out = RandomDataPolicy(2, seed=0)(TensorDict({keys.STEP: torch.zeros(3, 5, dtype=torch.int64)}, [3, 5]))
    assert out["action"].shape == (3, 5, 2)


def test_state_restore_is_exact(bench):
    """A data episode's step restored in a fresh env: the same privileged state bit for bit, the same
    frame, and the recorded actions replayed from it retrace the episode."""
    env = bench.make_env("reacher-easy", seed=0)
    try:
        td = env.rollout(40, bench.make_expert(env, seed=9), break_when_any_done=False)
    finally:
        env.close()
    t0 = 15
    start = td[t0]  # the observation the action at t0 was taken from
    fresh = bench.make_env("reacher-easy", seed=77)
    try:
        got = fresh.reset(state=start[keys.PRIVILEGED])
        for k in ("qpos", "qvel", "target_pos"):
            assert torch.equal(got[keys.PRIVILEGED, k], start[keys.PRIVILEGED, k]), k
        assert torch.equal(got[keys.PIXELS, CAMERA], start[keys.PIXELS, CAMERA])
        x = got
        for t in range(t0, 40):
            x.set(keys.ACTION, td[t]["action"])
            x = step_mdp(fresh.step(x))
            # float32-rounded start: the replay stays within 1e-4 rad of the episode for 25 steps
            err = (x[keys.PRIVILEGED, "qpos"] - td[t]["next", keys.PRIVILEGED, "qpos"]).abs().max()
            assert err < 1e-4, (t, float(err))
        with pytest.raises(ValueError, match="finite"):
            fresh.reset(state={"qpos": [0.0, float("nan")], "qvel": [0.0, 0.0], "target_pos": [0.0, 0.0]})
    finally:
        fresh.close()


_REFERENCE = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from dm_control import suite
    states, size, out = json.loads(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    env = suite.load("reacher", "easy")
    env.reset()
    p = env.physics
    frames = []
    for s in states:
        with p.reset_context():
            p.data.qpos[:] = s["qpos"]
            p.data.qvel[:] = s["qvel"]
            p.named.model.geom_pos["target", ["x", "y"]] = s["target_pos"]
        frames.append(p.render(size, size, camera_id=0))
    np.save(out, np.stack(frames))
    """
)


def test_frames_are_dm_controls_own_beside_our_suites_env(bench, tmp_path):
    """Rendered in one process with one of our LIBERO-shaped envs, the dmc frames (default visuals)
    equal dm_control's own ``physics.render`` of the same states in a process of its own, and our
    env's frames are untouched by the dmc env's renderer."""
    from tclewm_rl.envs import make_env

    ours = make_env("smoke", "pick_place_bowl", seed=0)
    dmc = bench.make_env("reacher-easy", seed=0, render=DEFAULT_VISUALS)
    try:
        ours_before = ours.reset(init_state_index=0)[keys.PIXELS, keys.AGENTVIEW].clone()
        policy = bench.make_expert(dmc, seed=2)
        td, x, frames, states = dmc.reset(init_state_index=0), None, [], []
        for _ in range(4):  # interleaved: each dmc frame follows one of our env's frames
            ours.reset(init_state_index=0)
            x = step_mdp(dmc.step(policy(td if x is None else x)))
            frames.append(x[keys.PIXELS, CAMERA].permute(1, 2, 0).numpy())
            states.append({k: v.tolist() for k, v in dmc.get_state().items()})
        ours_after = ours.reset(init_state_index=0)[keys.PIXELS, keys.AGENTVIEW]
    finally:
        ours.close()
        dmc.close()
    assert torch.equal(ours_before, ours_after)
    out = tmp_path / "reference.npy"
    env = {**os.environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"}
    subprocess.run([sys.executable, "-c", _REFERENCE, json.dumps(states), "64", str(out)], check=True,
                   env=env, timeout=300)  # fmt: skip
    reference = np.load(out)
    assert reference.shape == (4, 64, 64, 3)
    for got, want in zip(frames, reference, strict=True):
        np.testing.assert_array_equal(got, want)
    # the frames show the scene: arm and target differ from the floor, and the arm moves
    assert reference.std() > 5 and np.abs(reference[0].astype(int) - reference[-1]).max() > 0


def test_reseeding_the_data_policy_repeats_its_actions(bench):
    env = bench.make_env("reacher-easy", cameras=(), seed=0)
    try:
        policy = bench.make_expert(env, seed=0)
        first = env.rollout(5, policy, break_when_any_done=False)["action"]
        bench.reseed_expert(policy, 0)
        again = env.rollout(5, policy, break_when_any_done=False)["action"]
    finally:
        env.close()
    assert torch.equal(first, again)


def test_batched_envs_take_the_data_policy(bench):
    from torchrl.envs import SerialEnv

    env = SerialEnv(2, lambda: bench.make_env("reacher-easy", cameras=(), seed=0))
    try:
        policy = bench.make_expert(bench.make_env("reacher-easy", cameras=()), seed=0)
        td = env.rollout(3, policy, break_when_any_done=False)
    finally:
        env.close()
    assert td["action"].shape == (2, 3, 2) and not torch.equal(td["action"][0], td["action"][1])
