"""The goal protocol end to end: pairs from expert replays, the success test, the baselines, the
MPC actor through the env, and examples/plan.py on a tiny trained world model."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tclewm_rl.planning.goals import (
    build_goal_pairs,
    make_baseline,
    make_goal_env,
    run_pair,
    scene_matches,
    scene_of,
)

ROOT = Path(__file__).resolve().parents[2]
TASK = ("smoke", "pick_place_bowl")


@pytest.fixture(scope="module")
def pairs():
    env = make_goal_env(*TASK, cameras=("agentview", "wrist"))
    try:
        ps, counts = build_goal_pairs(*TASK, k=12, init_states=range(3), seed=0, env=env)
        yield env, ps, counts
    finally:
        env.close()


def test_pairs_are_deterministic_and_drawn_along_the_replay(pairs):
    env, ps, counts = pairs
    assert counts == {"replays": 3, "too_short": 0} and len(ps) == 3
    again, _ = build_goal_pairs(*TASK, k=12, init_states=range(3), seed=0, env=env)
    for a, b in zip(ps, again):
        assert (a.t0, a.init_state) == (b.t0, b.init_state)
        assert torch.equal(a.actions, b.actions)
        assert torch.equal(a.goal_pixels["agentview"], b.goal_pixels["agentview"])
    for p in ps:
        assert 0 <= p.t0 <= p.replay_length - p.k and p.actions.shape == (p.t0 + p.k, 7)
    other, _ = build_goal_pairs(*TASK, k=12, init_states=range(3), seed=1, env=env)
    assert [p.t0 for p in other] != [p.t0 for p in ps] or not torch.equal(other[0].actions, ps[0].actions)


def test_expert_replay_reaches_the_goal_and_noop_does_not(pairs):
    env, ps, _ = pairs
    for p in ps:
        replay = run_pair(env, p, make_baseline("replay", p))
        assert replay["success"], p.record()
        assert replay["steps"] <= p.k or replay["solved_at_start"]
    moved = [p for p in ps if not run_pair(env, p, make_baseline("noop", p))["solved_at_start"]]
    assert moved, "every pair was solved at the start: the offsets are too short to test anything"
    assert not any(run_pair(env, p, make_baseline("noop", p))["success"] for p in moved)


def test_success_test_sees_object_gripper_and_ee_changes(pairs):
    env, ps, _ = pairs
    p = ps[0]
    env.reset(init_state_index=p.init_state)
    scene = scene_of(env)
    assert scene_matches(scene, scene)
    far = {**scene, "ee_pos": scene["ee_pos"] + np.array([0.0, 0.0, 0.031])}
    assert not scene_matches(far, scene)
    name = next(iter(scene["objects"]))
    for dx, ok in ((0.029, True), (0.031, False)):
        moved = {**scene, "objects": {**scene["objects"], name: scene["objects"][name] + [dx, 0.0, 0.0]}}
        assert scene_matches(moved, scene) is ok
    assert not scene_matches({**scene, "gripper_closed": not scene["gripper_closed"]}, scene)


@pytest.fixture(scope="module")
def tiny_wm(tmp_path_factory, make_square_dataset):
    from tclewm_rl.trainers.world_model import TrainWMConfig, train_world_model

    root = tmp_path_factory.mktemp("plan_wm")
    data = make_square_dataset(root / "data", episodes=6, length=30)
    train_world_model(
        TrainWMConfig.from_preset(
            "cpu", data=str(data), out=str(root / "wm"), steps=2, batch_size=4, num_directions=32,
            progress=False, collect_if_missing=False, precision="fp32", val_every=0, logger="none",
        )
    )  # fmt: skip
    return root / "wm"


def test_mpc_actor_plans_every_R_blocks_and_carries_its_state_in_the_tensordict(pairs, tiny_wm):
    from tclewm_rl.checkpoints import load_world_model
    from tclewm_rl.planning.mpc import make_mpc_actor

    env, ps, _ = pairs
    wm, _ = load_world_model(tiny_wm)
    actor = make_mpc_actor(wm, horizon=3, execute_blocks=2, optim_steps=2, num_candidates=16, top_k=4)
    p = next(p for p in ps if not run_pair(env, p, make_baseline("noop", p), budget=1)["solved_at_start"])
    with torch.no_grad():
        goal = wm["encoder"].module(
            *(p.goal_pixels[v][None] for v in ("agentview", "wrist")), return_tokens=False
        )[0]
    torch.manual_seed(0)
    res = run_pair(env, p, actor, budget=17, goal_latent=goal, keep_frames=True)
    if not res["success"]:  # an untrained model rarely reaches the goal; if it does, it stops early
        assert actor.num_plans == 3  # steps 0, 8, 16: every R = 2 blocks of k = 4 steps
    assert actor.num_plans == 1 + (res["steps"] - 1) // 8
    assert res["frames"]["agentview"].shape[0] == res["steps"] + 1
    # the same pair again from a fresh actor (is_init resets the carried state): the same actions
    torch.manual_seed(0)
    again = make_mpc_actor(wm, horizon=3, execute_blocks=2, optim_steps=2, num_candidates=16, top_k=4)
    res2 = run_pair(env, p, again, budget=17, goal_latent=goal, keep_frames=True)
    assert torch.equal(res["frames"]["agentview"], res2["frames"]["agentview"])
    # the goal encoded once where the model is (its device), as the protocol does
    assert actor.device == torch.device("cpu")
    views = [p.goal_pixels[v][None] for v in ("agentview", "wrist")]
    torch.testing.assert_close(actor.encode(*views)[0], goal)
    with pytest.raises(ValueError, match="load it there"):  # planning elsewhere than the model is refused
        make_mpc_actor(wm, horizon=3, device="meta")


def test_plan_example_end_to_end(tiny_wm, tmp_path):
    out = tmp_path / "plan"
    cmd = [sys.executable, str(ROOT / "examples" / "plan.py"), "--wm-checkpoint", str(tiny_wm),
           "--suite", "smoke", "--tasks", "pick_place_bowl", "--ks", "8", "--pairs-per-task", "2",
           "--iterations", "2", "--compile-planner", "--planner-workers", "2", "--device", "cpu",
           "--candidates", "16", "--top-k", "4", "--videos", "1", "--out", str(out)]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())
    block = results["by_k"]["8"]
    assert block["horizon"] == 2 and block["counts"]["pairs"] == 2
    assert results["config"]["compile_planner"] and results["config"]["planner_workers"] == 2
    assert results["config"]["device"] == "cpu" and results["machine"]["gpu"] is None
    assert set(block["summary"]) == {"mpc", "noop", "random", "replay"}
    assert block["summary"]["replay"]["success"] == 1.0 or block["summary"]["replay"]["pairs"] == 0
    assert (out / "results.md").read_text().startswith("# Goal protocol")
    assert results["videos"] and (out / results["videos"][0]).stat().st_size > 0
    bad = subprocess.run(cmd[:2] + ["--wm-checkpoint", str(tmp_path / "nothing"), "--suite", "smoke"],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert bad.returncode == 1 and bad.stderr.startswith("error:") and "Traceback" not in bad.stderr


def test_open_loop_r2_matches_a_naive_rollout_and_the_copy_baseline(tiny_wm, make_square_dataset, tmp_path):
    from tclewm_rl.checkpoints import load_world_model
    from tclewm_rl.data import DemoDataset
    from tclewm_rl.planning.diagnostics import open_loop_r2, rollout_latents

    wm, _ = load_world_model(tiny_wm)
    net = wm["predictor"].module
    ctx, blk, fut = torch.randn(5, 3, 128), torch.randn(5, 2, 28), torch.randn(5, 4, 28)
    fast = rollout_latents(net, ctx, blk, fut)
    zs, acts = ctx, torch.cat([blk, fut], 1)
    for t in range(4):  # LeWM's rollout: the full forward over the last h frames
        zs = torch.cat([zs, net(zs[:, -3:], acts[:, t : t + 3])[:, -1:]], 1)
    torch.testing.assert_close(fast, zs[:, 3:], rtol=1e-4, atol=1e-5)

    ds = DemoDataset.open(make_square_dataset(tmp_path / "d", episodes=5, length=40))
    res = open_loop_r2(wm, ds, max_k=3, split="all")
    assert res["k"] == [1, 2, 3] and res["episodes"] == 5 and res["windows"] > 0
    assert all(r <= 1 for r in res["r2"] + res["r2_copy"])
    # the copy baseline by hand, for k = 1, on the first episode alone
    one = open_loop_r2(wm, _OneEpisode(ds), max_k=1, split="all")
    ep = ds.episode(0)
    with torch.no_grad():
        z = wm["encoder"].module(ep["pixels", "agentview"], ep["pixels", "wrist"], return_tokens=False)
    ts = [z[s::4][: (40 - s) // 4] for s in range(4)]  # kept frames of each frame-skip offset
    assert one["windows"] == sum(len(t) - 3 for t in ts)  # contexts at frames 2 .. n-2
    last = torch.cat([t[2 : len(t) - 1] for t in ts])
    tgt = torch.cat([t[3 : len(t)] for t in ts])
    r2_copy = 1 - (last - tgt).square().sum() / (tgt - tgt.mean(0)).square().sum()
    assert abs(one["r2_copy"][0] - float(r2_copy)) < 1e-4


class _OneEpisode:
    """The first episode of a dataset, with the dataset's interface."""

    def __init__(self, ds):
        self.ds = ds

    def split(self, name):
        return torch.tensor([0])

    def episode(self, i):
        return self.ds.episode(i)


def test_whole_task_protocol_runs_through_the_evaluation_collector(tiny_wm):
    from tclewm_rl.planning.task_protocol import evaluate_task_protocol

    res = evaluate_task_protocol(
        str(tiny_wm), "smoke", ["pick_place_bowl"], k=8, horizon=2, optim_steps=1, num_candidates=8, top_k=2,
        rollouts_per_task=1, max_steps=24,
    )  # fmt: skip
    (rec,) = res["rollouts"]
    assert rec["task"] == "pick_place_bowl" and rec["init_state"] == 0
    assert rec["steps"] == 24 or rec["success"]  # the untrained model rarely succeeds; the episode runs out
    assert res["tasks"]["pick_place_bowl"]["rollouts"] == 1


def test_plan_example_whole_task_protocol_end_to_end_and_resumed(tiny_wm, tmp_path):
    """examples/plan.py --protocol task: per-rollout records, results, a video with the subgoal beside
    the views; a resumed run with more init states runs only the new ones and keeps the old records."""
    import importlib.util

    out = tmp_path / "task"
    cmd = [sys.executable, str(ROOT / "examples" / "plan.py"), "--protocol", "task", "--wm-checkpoint",
           str(tiny_wm), "--suite", "smoke", "--tasks", "pick_place_bowl", "--ks", "8", "--rollouts-per-task",
           "1", "--max-steps", "20", "--iterations", "1", "--candidates", "8", "--top-k", "2",
           "--videos", "1",
           "--out", str(out)]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    first = json.loads((out / "results.json").read_text())
    (rec,) = first["rollouts"]
    assert rec["task"] == "pick_place_bowl" and rec["init_state"] == 0
    assert rec["steps"] == 20 or rec["success"]
    assert rec["expert_steps"] <= 20 and rec["subgoals"] == len(range(8, rec["expert_steps"] + 1, 8)) + (
        rec["expert_steps"] % 8 != 0
    )
    assert first["videos"] == [rec["video"]] and (out / rec["video"]).stat().st_size > 0
    assert (out / "results.md").read_text().startswith("# Whole-task protocol")
    lines = (out / "task_records.jsonl").read_text().splitlines()
    assert json.loads(lines[0])["settings"]["protocol"] == "task" and json.loads(lines[1]) == rec

    spec = importlib.util.spec_from_file_location("plan_example", ROOT / "examples" / "plan.py")
    plan = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(plan)
    again = plan.main([*cmd[2:], "--rollouts-per-task", "2", "--resume"])
    assert again["resumed_rollouts"] == 1 and [r["init_state"] for r in again["rollouts"]] == [0, 1]
    assert again["rollouts"][0] == rec  # kept as it was, not run again
    # a rollout depends on its init state alone: init state 1 run after 0 in one process is the same
    fresh = plan.main([*cmd[2:-1], str(tmp_path / "fresh"), "--rollouts-per-task", "2"])
    assert fresh["rollouts"][1]["final_ee_pos"] == again["rollouts"][1]["final_ee_pos"]
    assert {k: v for k, v in fresh["rollouts"][0].items() if k != "video"} == {
        k: v for k, v in rec.items() if k != "video"
    }
    # fewer init states again: the results are of init state 0 alone, and no record is lost
    fewer = plan.main([*cmd[2:], "--resume"])
    assert [r["init_state"] for r in fewer["rollouts"]] == [0] and fewer["resumed_rollouts"] == 1
    assert len((out / "task_records.jsonl").read_text().splitlines()) == 3  # settings + 2 rollouts
    with pytest.raises(FileExistsError, match="--resume"):
        plan.main(cmd[2:])
    # other settings in the same --out are refused, and nothing on disk changes
    before = (out / "task_records.jsonl").read_bytes()
    with pytest.raises(ValueError, match="other settings"):
        plan.main([*cmd[2:], "--candidates", "16", "--resume"])
    assert (out / "task_records.jsonl").read_bytes() == before


def test_whole_task_runner_replays_each_expert_once_in_one_process(tiny_wm, tmp_path, monkeypatch):
    """One collector worker runs in the runner's process: the record's and video's replay is the one
    the rollout's actor made (kept by expert_subgoal_frames), not a second replay."""
    import importlib.util

    from tclewm_rl.planning import task_protocol

    calls = []
    real = task_protocol._replay_expert
    monkeypatch.setattr(task_protocol, "_replay_expert", lambda *a: calls.append(a) or real(*a))
    monkeypatch.setattr(task_protocol, "_REPLAYS", type(task_protocol._REPLAYS)())  # none kept yet
    spec = importlib.util.spec_from_file_location("plan_example", ROOT / "examples" / "plan.py")
    plan = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(plan)
    res = plan.main(["--protocol", "task", "--wm-checkpoint", str(tiny_wm), "--suite", "smoke", "--tasks",
                     "pick_place_bowl", "--ks", "8", "--rollouts-per-task", "2", "--max-steps", "12",
                     "--iterations", "1", "--candidates", "8", "--top-k", "2", "--videos", "1",
                     "--out", str(tmp_path / "task")])  # fmt: skip
    assert [r["init_state"] for r in res["rollouts"]] == [0, 1] and res["rollouts"][0]["video"]
    assert sorted(c[2] for c in calls) == [0, 1]  # one replay per init state
    (one,) = [c for c in calls if c[2] == 1]
    cams, size = one[5], one[6]
    again = task_protocol.expert_subgoal_frames("smoke", "pick_place_bowl", 1, k=8, seed=0, cameras=cams,
                                                image_size=size, max_steps=12)  # fmt: skip
    assert len(calls) == 2 and again["steps"] == res["rollouts"][1]["expert_steps"]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--methods", "mpc", "noop"], "runs mpc alone"),
        (["--ks", "20", "40"], "one subgoal spacing"),
        (["--rollouts-per-task", "51"], "1..50"),
    ],
)
def test_whole_task_protocol_refuses_what_it_cannot_run(extra, message):
    from tclewm_rl.planning.protocol import PlanConfig

    kw = {"--methods": "methods", "--ks": "ks", "--rollouts-per-task": "rollouts_per_task"}
    name, values = kw[extra[0]], extra[1:]
    value = int(values[0]) if name == "rollouts_per_task" else [int(v) if v.isdigit() else v for v in values]
    with pytest.raises(ValueError, match=message):
        PlanConfig(wm_checkpoint="runs/wm", suite="spatial", protocol="task", **{name: value})


def test_mpc_state_survives_a_torchrl_collector(tiny_wm):
    """The collectors hand a policy its in_keys only and carry what the env's specs name: with the
    actor's primer on the env, its history and queue reach the next step (no re-plan every step)."""
    from tclewm_rl.checkpoints import load_world_model
    from tclewm_rl.collectors.demos import make_collector, split_rollout
    from tclewm_rl.collectors.evaluate import make_eval_env
    from tclewm_rl.planning.mpc import make_mpc_actor

    wm, _ = load_world_model(tiny_wm)
    actor = make_mpc_actor(wm, horizon=2, optim_steps=1, num_candidates=8, top_k=2)
    goal = torch.zeros(128)

    def policy(td):
        td.set("goal_latent", goal)
        return actor(td)

    def env_fn():
        env = make_eval_env("smoke", "pick_place_bowl", slots=[0], num_states=1, max_steps=24)
        env.append_transform(actor.make_tensordict_primer())
        return env

    from tensordict.nn import TensorDictModuleBase

    class Wrapped(TensorDictModuleBase):
        in_keys, out_keys = actor.in_keys, actor.out_keys

        def forward(self, td):
            return policy(td)

    collector = make_collector([env_fn], lambda: Wrapped(), backend="direct", frames_per_batch=24)
    try:
        (ep,) = split_rollout(next(iter(collector)))
    finally:
        collector.shutdown()
    assert ep.shape[0] == 24
    # 3 plans in 24 steps (every 2 blocks of 4), plus at most one the collector makes to probe keys
    assert 3 <= actor.num_plans <= 4


def test_whole_task_protocol_on_a_gpu_takes_one_worker(monkeypatch, tmp_path):
    """Collector workers are processes: they plan on the CPU, so a GPU run is refused with them (before
    anything is written)."""
    import tclewm_rl.config
    from tclewm_rl.planning.protocol import PlanConfig
    from tclewm_rl.planning.task_protocol import run_task_protocol

    monkeypatch.setattr(tclewm_rl.config, "resolve_device", lambda d: torch.device("cuda", 0))
    cfg = PlanConfig(wm_checkpoint="runs/wm", suite="smoke", protocol="task", workers=2, device="cuda",
                     out=str(tmp_path / "task"))  # fmt: skip
    with pytest.raises(ValueError, match="--workers 1 to plan on cuda:0, or --device cpu"):
        run_task_protocol(cfg)
    assert not (tmp_path / "task").exists()
