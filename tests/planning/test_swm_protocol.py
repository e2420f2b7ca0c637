"""stable-worldmodel's goal protocol on DeepMind Control reacher: held-out data-episode pairs, the
exact start state, the joint-angle success test, the baselines, and examples/plan.py --suite dmc."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torchrl.envs.utils import step_mdp

from tclewm_rl import keys
from tclewm_rl.envs.benchmark import get_benchmark
from tclewm_rl.planning.goals import make_baseline
from tclewm_rl.planning.protocol import PlanConfig, default_protocol
from tclewm_rl.planning.swm_protocol import (
    GOAL_OFFSET,
    QPOS_THRESHOLD,
    build_state_pairs,
    qpos_match,
    run_state_pair,
)

ROOT = Path(__file__).resolve().parents[2]
TASK = "reacher-easy"


@pytest.fixture(scope="module")
def setup():
    bench = get_benchmark("dmc")
    env = bench.make_env(TASK, seed=0, max_steps=10_000)
    try:
        pairs, counts = build_state_pairs(bench, TASK, k=GOAL_OFFSET, init_states=range(4), seed=0, env=env)
        yield bench, env, pairs, counts
    finally:
        env.close()


def test_qpos_match_is_every_joint_strictly_within_the_threshold():
    assert QPOS_THRESHOLD == 0.05
    assert qpos_match([0.0, 0.0], [0.049, -0.049])
    assert not qpos_match([0.0, 0.0], [0.049, 0.051])  # one joint out is a failure
    assert not qpos_match([0.0], [0.05])  # strict, as stable-worldmodel's get_termination
    assert qpos_match([0.0, 0.0], [0.09, 0.0], threshold=0.1)


def test_pairs_come_from_held_out_episodes_and_are_deterministic(setup):
    bench, env, pairs, counts = setup
    assert counts["replays"] == 4 and len(pairs) == 4
    L = bench.episode_length(TASK)
    assert all(0 <= p.t0 <= L - GOAL_OFFSET - 1 and p.k == GOAL_OFFSET for p in pairs)
    assert all(p.actions.shape == (p.t0 + p.k, 2) for p in pairs)
    assert len({p.t0 for p in pairs}) > 1  # drawn, not fixed
    again, _ = build_state_pairs(bench, TASK, init_states=range(4), seed=0, env=env)
    other, _ = build_state_pairs(bench, TASK, init_states=range(4), seed=1, env=env)
    for a, b, c in zip(pairs, again, other, strict=True):
        assert a.t0 == b.t0 and torch.equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.goal_scene["qpos"], b.goal_scene["qpos"])
        assert torch.equal(a.goal_pixels["fixed"], b.goal_pixels["fixed"])
        assert not torch.equal(a.actions[: min(len(a.actions), len(c.actions))],
                               c.actions[: min(len(a.actions), len(c.actions))])  # fmt: skip
    # the episodes start from the fixed evaluation init states (training data: random resets)
    for p in pairs:
        first = env.reset(init_state_index=p.init_state)
        policy = bench.make_expert(env, seed=0)
        td = first
        for a in p.actions[: p.t0]:
            td.set(keys.ACTION, a)
            td = step_mdp(env.step(td))
        for key in ("qpos", "qvel", "target_pos"):
            assert torch.equal(td[keys.PRIVILEGED, key], p.start_state[key])
        del policy


def test_the_goal_is_the_state_k_steps_after_the_restored_start(setup):
    bench, env, pairs, _ = setup
    for p in pairs:
        td = env.reset(state=p.start_state)
        for key in ("qpos", "qvel", "target_pos"):
            assert torch.equal(td[keys.PRIVILEGED, key], p.start_state[key])  # exact restoration
        for a in p.actions[p.t0 :]:
            td.set(keys.ACTION, a)
            td = step_mdp(env.step(td))
        got = td[keys.PRIVILEGED, "qpos"].double().numpy()
        assert np.abs(got - p.goal_scene["qpos"]).max() < 1e-4
        # the goal image is the scene's at the goal, target ball included
        assert (td[keys.PIXELS, "fixed"].int() - p.goal_pixels["fixed"].int()).abs().float().mean() < 1.0


def test_replay_reaches_the_goal_and_noop_and_random_do_not_pretend_to(setup):
    bench, env, pairs, _ = setup
    results = {m: [] for m in ("replay", "noop", "random")}
    for p in pairs:
        for m in results:
            res = run_state_pair(env, p, make_baseline(m, p, seed=p.init_state))
            results[m].append(res)
            assert res["steps"] <= 2 * p.k
    assert all(r["success"] and r["steps"] <= p.k for r, p in zip(results["replay"], pairs, strict=True))
    unsolved = [i for i, r in enumerate(results["noop"]) if not r["solved_at_start"]]
    assert unsolved, "every pair solved at the start: the test could not tell the baselines apart"
    assert sum(results["noop"][i]["success"] for i in unsolved) < len(unsolved)
    for i in unsolved:  # the start is as far from the goal as recorded
        assert results["noop"][i]["start_joint_dist"] >= QPOS_THRESHOLD
    # a replay that starts one step late misses: the success test reads the joint angles, not the clock
    p = pairs[0]
    late = type(p)(**{**p.__dict__, "actions": torch.cat([torch.zeros(1, 2), p.actions[:-1]])})
    res = run_state_pair(env, late, make_baseline("replay", late, seed=0), budget=p.k)
    exact = run_state_pair(env, p, make_baseline("replay", p, seed=0), budget=p.k)
    assert exact["success"]
    assert res["start_joint_dist"] == exact["start_joint_dist"]
    assert not res["success"] or res["steps"] != exact["steps"]


def test_baselines_take_the_benchmarks_action_size(setup):
    _, _, pairs, _ = setup
    p = pairs[0]
    from tensordict import TensorDict

    for m in ("noop", "random", "replay"):
        a = make_baseline(m, p, seed=0)(TensorDict({}, []))[keys.ACTION]
        assert a.shape == (2,)
    assert torch.equal(make_baseline("noop", p)(TensorDict({}, []))[keys.ACTION], torch.zeros(2))


def test_plan_config_picks_the_suites_protocol():
    assert default_protocol("dmc") == "swm" and default_protocol("spatial") == "goal"
    cfg = PlanConfig(suite="dmc", methods=["noop"])
    assert cfg.protocol == "swm" and cfg.ks == [GOAL_OFFSET]
    assert PlanConfig(suite="spatial", methods=["noop"]).ks == [20]
    with pytest.raises(ValueError, match="--protocol swm"):
        PlanConfig(suite="dmc", methods=["noop"], protocol="goal")
    with pytest.raises(ValueError, match="--protocol goal"):
        PlanConfig(suite="spatial", methods=["noop"], protocol="swm")


def test_plan_example_baselines_on_dmc(tmp_path):
    out = tmp_path / "plan"
    cmd = [sys.executable, str(ROOT / "examples" / "plan.py"), "--suite", "dmc", "--tasks", TASK,
           "--methods", "noop", "random", "replay", "--pairs-per-task", "3", "--out", str(out)]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())
    assert results["protocol"] == "swm"
    block = results["by_k"][str(GOAL_OFFSET)]
    assert block["budget"] == 50 and block["threshold"] == 0.05 and block["counts"]["pairs"] == 3
    s = block["summary"]
    assert s["replay"]["success"] == 1.0 and s["noop"]["success"] <= s["replay"]["success"]
    assert (out / "results.md").read_text().startswith("# stable-worldmodel goal protocol")
    # bad input: an unknown task ends in a clear error, no traceback
    bad = subprocess.run(cmd[:2] + ["--suite", "dmc", "--tasks", "reacher-medium", "--methods", "noop",
                                    "--out", str(tmp_path / "bad")], capture_output=True, text=True,
                         timeout=300)  # fmt: skip
    assert bad.returncode == 1 and bad.stderr.startswith("error:") and "Traceback" not in bad.stderr
    assert "reacher-easy" in bad.stderr


def _dmc_world_model(path: Path) -> Path:
    """An untrained world model of the dmc benchmark's view and 2-D actions, saved as train_wm saves one.
    Its action block is 7 actions (14 values), not the benchmark's frame skip 5: the protocol must take
    the frame skip from the model."""
    from tclewm_rl.checkpoints import (
        CHECKPOINT_NAME,
        WM_CHECKPOINT_FORMAT,
        build_world_model,
        save_checkpoint,
    )
    from tclewm_rl.modules.presets import EncoderConfig, PredictorConfig, WorldModelConfig

    torch.manual_seed(0)
    mc = WorldModelConfig(
        EncoderConfig(image_size=64, patch_size=16, width=32, depth=1, heads=2, latent_dim=16, proj_hidden=32,
                      views=("fixed",)),
        PredictorConfig(action_dim=14, raw_action_dim=2, depth=1, heads=2, dim_head=8, mlp_dim=32,
                        proj_hidden=32),
    )  # fmt: skip
    mean, std = torch.zeros(2), torch.full((2,), 0.58)  # uniform on [-1, 1]
    wm = build_world_model(mc, mean, std)
    save_checkpoint(path / CHECKPOINT_NAME, {
        "format": WM_CHECKPOINT_FORMAT, "step": 0, "train_config": {}, "model_config": mc.to_dict(),
        "dataset": {"path": "", "fingerprint": ""},
        "action_stats": {"mean": mean.tolist(), "std": std.tolist()},
        "world_model": wm.state_dict(),
    })  # fmt: skip
    return path


def test_plan_example_plans_on_dmc_with_a_world_model_and_writes_the_video(tmp_path):
    ckpt = _dmc_world_model(tmp_path / "wm")
    out = tmp_path / "plan"
    cmd = [sys.executable, str(ROOT / "examples" / "plan.py"), "--suite", "dmc", "--tasks", TASK,
           "--wm-checkpoint", str(ckpt), "--methods", "mpc", "cem1", "replay", "--pairs-per-task", "1",
           "--iterations", "2", "--candidates", "8", "--top-k", "2", "--videos", "1", "--device", "cpu",
           "--out", str(out)]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())
    block = results["by_k"][str(GOAL_OFFSET)]
    assert block["frame_skip"] == 7 and block["horizon"] == 4  # ceil(25 / 7) blocks of the model's 7
    recs = {r["method"]: r for r in block["records"]}
    if not recs["mpc"]["solved_at_start"]:
        assert recs["mpc"]["plans"] >= 1 and recs["cem1"]["plans"] >= 1
    assert recs["replay"]["success"]
    # the video: the rollout beside the goal's image
    assert results["videos"] and (out / results["videos"][0]).stat().st_size > 0
