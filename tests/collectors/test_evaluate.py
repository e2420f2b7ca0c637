"""Closed-loop evaluation through TorchRL collectors on the real smoke-suite env."""

import json
import math
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from tclewm_rl import keys
from tclewm_rl.collectors.evaluate import (
    EVAL_SLOT,
    EvalConfig,
    EvalInitStates,
    check_policy_fits,
    evaluate,
    make_eval_env,
    summarize_rollouts,
)
from tclewm_rl.data import DemoDataset

SUITE, TASK = "smoke", "pick_place_bowl"


def _cfg(out: Path, **kw) -> EvalConfig:
    base = dict(policy="expert", suite=SUITE, tasks=[TASK], rollouts_per_task=2, eval_seeds=1, videos=0,
                out=str(out), progress=False)  # fmt: skip
    return EvalConfig(**{**base, **kw})


def test_expert_successes_are_counted(tmp_path):
    res = evaluate(_cfg(tmp_path / "ok"))
    t = res["tasks"][TASK]
    assert (t["rollouts"], t["successes"], t["success_mean"], t["grasp_rate"]) == (2, 2, 1.0, 1.0)
    assert [r["init_state"] for r in res["rollouts"]] == [0, 1]  # the fixed init states, in order
    assert all(r["steps"] < 200 for r in res["rollouts"])  # success ended the episodes early
    md = (tmp_path / "ok" / "results.md").read_text()
    assert "| pick_place_bowl | 100.0 ± 0.0 | 100.0 | 100.0 | 2 |" in md
    assert json.loads((tmp_path / "ok" / "results.json").read_text())["overall"]["successes"] == 2


def test_truncated_expert_fails_and_video_is_written(tmp_path):
    # 12 steps are far too few to pick and place: every rollout must count as a failure.
    res = evaluate(_cfg(tmp_path / "short", max_steps=12, videos=1, rollouts_per_task=1))
    t = res["tasks"][TASK]
    assert (t["successes"], t["success_mean"], t["grasp_rate"]) == (0, 0.0, 0.0)
    assert math.isnan(t["place_given_grasp"])
    assert [r["steps"] for r in res["rollouts"]] == [12]
    video = tmp_path / "short" / res["videos"][0]
    assert video.name.endswith("_fail.mp4") and video.stat().st_size > 0
    import imageio.v2 as imageio

    frames = [f for f in imageio.get_reader(str(video))]  # list() would ask len() = inf
    # both cameras side by side (scaled 3x from 64 px), under the caption bar
    assert len(frames) == 13 and frames[0].shape[1] == 2 * 3 * 64 and frames[0].shape[0] > 3 * 64


def test_init_state_schedule_transform():
    env = make_eval_env(SUITE, TASK, slots=[1, 2], num_states=2, cameras=())
    first = env.reset()
    assert int(first[EVAL_SLOT]) == 1 and bool(first[keys.IS_INIT])
    p1 = first[keys.PRIVILEGED].clone()
    second = env.reset()
    assert int(second[EVAL_SLOT]) == 2 and env.base_env.init_state_index == 0
    env.reset()  # the schedule starts over: slot 1 = init state 1 again
    again = env.reset()
    assert int(again[EVAL_SLOT]) == 2
    assert not torch.equal(
        p1.to_dict()[next(iter(p1.keys()))], second[keys.PRIVILEGED].to_dict()[next(iter(p1.keys()))]
    )
    with pytest.raises(ValueError, match="non-empty"):
        EvalInitStates([], 2)
    env.close()


def test_summary_statistics():
    recs = [{"task": t, "seed": s, "success": ok, "grasped": g, "steps": 5}
            for t, s, ok, g in [("a", 0, 1, 1), ("a", 0, 1, 1), ("a", 1, 0, 1), ("a", 1, 1, 1),
                                ("b", 0, 0, 0), ("b", 0, 0, 1), ("b", 1, 0, 0), ("b", 1, 0, 0)]]  # fmt: skip
    out = summarize_rollouts(recs, ["a", "b"], 2)
    assert out["tasks"]["a"]["success_per_seed"] == [1.0, 0.5]
    assert out["tasks"]["a"]["success_mean"] == 0.75 and out["tasks"]["a"]["success_std"] == 0.25
    assert out["tasks"]["b"]["grasp_rate"] == 0.25 and out["tasks"]["b"]["place_given_grasp"] == 0.0
    assert out["overall"]["success_per_seed"] == [0.5, 0.25] and out["overall"]["successes"] == 3


def test_stage_rates_leave_out_tasks_without_a_lift_stage(tmp_path):
    # press_button lifts nothing: its rollouts must not dilute the grasp rate (paper: stage-wise
    # analysis over the tasks that have a lift stage)
    res = evaluate(_cfg(tmp_path / "stages", tasks=[TASK, "press_button"], rollouts_per_task=1))
    press = res["tasks"]["press_button"]
    assert press["successes"] == 1 and press["grasp_rate"] is None and press["place_given_grasp"] is None
    assert press["grasp_rollouts"] == 0
    assert [r["grasped"] for r in res["rollouts"]] == [True, None]
    o = res["overall"]
    assert (o["grasp_rate"], o["place_given_grasp"], o["grasp_tasks"], o["grasp_rollouts"]) == (
        1.0,
        1.0,
        1,
        1,
    )
    md = (tmp_path / "stages" / "results.md").read_text()
    assert "| press_button | 100.0 ± 0.0 | n/a | n/a | 1 |" in md and "1 of 2 tasks, 1 rollouts" in md
    # a selection with no lift stage at all: n/a, not 0 %
    res = evaluate(_cfg(tmp_path / "none", tasks=["press_button"], rollouts_per_task=1))
    assert res["overall"]["grasp_rate"] is None and res["overall"]["grasp_tasks"] == 0
    assert json.loads((tmp_path / "none" / "results.json").read_text())["overall"]["grasp_rate"] is None


def test_eval_seeds_and_workers_have_their_own_streams(tmp_path):
    # 1 init state x 2 eval seeds on 2 workers: each worker runs one eval seed of the same init state.
    # With one shared seed the two rollouts were the same expert plan; now each has its own stream.
    kw = dict(rollouts_per_task=1, eval_seeds=2, seed=0)
    two = evaluate(_cfg(tmp_path / "w2", workers=2, **kw))["rollouts"]
    assert [r["init_state"] for r in two] == [0, 0]
    assert two[0]["steps"] != two[1]["steps"]  # different demonstrator plans from the same layout
    assert two[0]["noise_seed"] != two[1]["noise_seed"]
    # reproducible: a rerun, and a run on one worker, repeat every rollout
    again = evaluate(_cfg(tmp_path / "w2b", workers=2, **kw))["rollouts"]
    one = evaluate(_cfg(tmp_path / "w1", workers=1, **kw))["rollouts"]
    assert again == two and one == two
    other = evaluate(_cfg(tmp_path / "s1", workers=1, **{**kw, "seed": 1}))["rollouts"]
    assert {r["noise_seed"] for r in other}.isdisjoint(r["noise_seed"] for r in two)


def test_reuse_takes_earlier_eval_seeds_and_runs_only_the_missing_ones(tmp_path):
    """Extending an evaluation by eval seeds gives exactly the rollouts of running them all at once."""
    kw = dict(rollouts_per_task=1, seed=0)
    full = evaluate(_cfg(tmp_path / "full", eval_seeds=3, **kw))
    first = evaluate(_cfg(tmp_path / "first", eval_seeds=1, videos=1, **kw))
    more = evaluate(
        _cfg(tmp_path / "more", eval_seeds=3, workers=2, videos=1, reuse=str(tmp_path / "first"), **kw)
    )
    assert more["rollouts"] == full["rollouts"]  # the same records, slot by slot
    assert more["rollouts"][0] == first["rollouts"][0]
    assert len({r["steps"] for r in full["rollouts"]}) > 1  # the eval seeds differ, so the check has teeth
    assert more["overall"] == full["overall"]
    assert more["throughput"]["reused_rollouts"] == 1
    assert more["videos"] == first["videos"] and (tmp_path / "more" / more["videos"][0]).is_file()
    # everything reused: nothing runs
    same = evaluate(
        _cfg(tmp_path / "same", eval_seeds=3, reuse=str(tmp_path / "more" / "results.json"), **kw)
    )
    assert same["rollouts"] == full["rollouts"] and same["throughput"]["env_steps"] == 0


def test_reuse_refuses_another_evaluations_rollouts(tmp_path, bc_policies):
    kw = dict(rollouts_per_task=1)
    evaluate(_cfg(tmp_path / "first", eval_seeds=2, **kw))
    for bad, match in [
        (dict(seed=1), r"\['seed'\]"),
        (dict(max_steps=50), "max_steps"),
        (dict(eval_seeds=1), r"eval_seeds \(2 > 1\)"),
        (dict(policy=str(bc_policies[SUITE]), max_steps=5), "policy"),
    ]:
        with pytest.raises(ValueError, match=match):
            evaluate(_cfg(tmp_path / "bad", **{"eval_seeds": 3, **kw, **bad}, reuse=str(tmp_path / "first")))
        assert not (tmp_path / "bad" / "results.json").exists()
    with pytest.raises(FileNotFoundError, match="no evaluation results"):
        evaluate(_cfg(tmp_path / "bad", eval_seeds=3, reuse=str(tmp_path / "nowhere"), **kw))
    (tmp_path / "junk.json").write_text("{}")
    with pytest.raises(ValueError, match="not an evaluation's results.json"):
        evaluate(_cfg(tmp_path / "bad", eval_seeds=3, reuse=str(tmp_path / "junk.json"), **kw))


def test_rollout_seeder_reseeds_per_episode_and_bc_noise_follows():
    from tclewm_rl.collectors.evaluate import NOISE_STREAM, RolloutSeeder, derive_seed

    seen = []
    actor = lambda td: td.set(keys.ACTION, torch.zeros(7))  # noqa: E731
    seeder = RolloutSeeder(actor, seen.append, base_seed=5, task_index=2, rollouts_per_task=3)
    step = lambda slot, init: TensorDict({EVAL_SLOT: torch.tensor(slot), keys.IS_INIT: torch.tensor([init])})  # noqa: E731
    for slot, init in [(4, True), (4, False), (0, True)]:
        seeder(step(slot, init))
    assert seen == [derive_seed(5, NOISE_STREAM, 2, 1, 1), derive_seed(5, NOISE_STREAM, 2, 0, 0)]
    with pytest.raises(KeyError, match="make_eval_env"):
        seeder(TensorDict({keys.IS_INIT: torch.tensor([True])}))
    with pytest.raises(ValueError, match="one env"):
        seeder(
            TensorDict(
                {EVAL_SLOT: torch.zeros(2, dtype=torch.long), keys.IS_INIT: torch.ones(2, 1).bool()}, [2]
            )
        )


def test_bad_policy_inputs_are_refused(tmp_path):
    meta = {"kind": "wm", "env": {"suite": SUITE, "tasks": [TASK], "num_tasks": 1, "action_dim": 7},
            "encoder": {"encoder_config": {"image_size": 64}}}  # fmt: skip
    check_policy_fits(meta, SUITE, [TASK], 64)
    with pytest.raises(ValueError, match="--suite smoke"):
        check_policy_fits(meta, "spatial", [TASK], 64)
    with pytest.raises(ValueError, match="--image-size 64"):
        check_policy_fits(meta, SUITE, [TASK], 96)
    with pytest.raises(ValueError, match="not trained on tasks"):
        check_policy_fits(meta, SUITE, ["other"], 64)
    with pytest.raises(ValueError, match="7-D"):
        check_policy_fits({**meta, "env": {**meta["env"], "action_dim": 6}}, SUITE, [TASK], 64)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        evaluate(_cfg(tmp_path / "x", policy=str(tmp_path / "no_such_policy")))
    with pytest.raises(ValueError, match="at most 50"):
        evaluate(_cfg(tmp_path / "y", rollouts_per_task=51))
    evaluate(_cfg(tmp_path / "z", rollouts_per_task=1, max_steps=2))
    with pytest.raises(FileExistsError, match="--overwrite"):
        evaluate(_cfg(tmp_path / "z", rollouts_per_task=1, max_steps=2))


def _smoke_like_dataset(path: Path, suite: str) -> Path:
    # Real smoke-env frames would need an expert run; a synthetic dataset that *claims* the smoke
    # suite is enough to train a 2-step BC policy whose rollouts exercise the whole pipeline.
    gen = torch.Generator().manual_seed(0)
    info = {"suite": suite, "tasks": [TASK], "env_config": {"image_size": 64, "cameras": list(keys.CAMERAS)}}
    ds = DemoDataset.create(path, capacity=100, info=info, val_fraction=0.0)
    eps = []
    for n in (20, 24):
        px = torch.randint(0, 255, (n, 3, 64, 64), dtype=torch.uint8, generator=gen)
        eps.append(TensorDict({
            keys.ACTION: torch.rand(n, 7, generator=gen) * 2 - 1,
            keys.TASK_ID: torch.zeros(n, dtype=torch.long),
            keys.PIXELS_AGENTVIEW: px, keys.PIXELS_WRIST: px.flip(-1), keys.EE_POS: torch.rand(n, 3),
            (keys.NEXT, keys.DONE): torch.arange(n).eq(n - 1).unsqueeze(-1)}, [n]))  # fmt: skip
    ds.append_episodes(eps)
    return path


@pytest.fixture(scope="module")
def bc_policies(tmp_path_factory):
    from tclewm_rl.trainers.bc import TrainBCConfig, train_bc
    from tclewm_rl.trainers.world_model import TrainWMConfig, train_world_model

    root = tmp_path_factory.mktemp("evalbc")
    out = {}
    for suite in (SUITE, "spatial"):
        data = _smoke_like_dataset(root / f"data_{suite}", suite)
        train_world_model(TrainWMConfig.from_preset(
            "cpu", data=str(data), out=str(root / f"wm_{suite}"), steps=1, batch_size=4, num_directions=16,
            progress=False, collect_if_missing=False, precision="fp32", val_every=0,
            logger="none"))  # fmt: skip
        train_bc(TrainBCConfig.from_preset(
            "cpu", wm_checkpoint=str(root / f"wm_{suite}"), out=str(root / f"bc_{suite}"), steps=2,
            batch_size=4,
            progress=False, precision="fp32", cache_dir=str(root / "cache"), eval_rollouts=0, val_batches=0,
            logger="none"))  # fmt: skip
        out[suite] = root / f"bc_{suite}"
    out["wm"] = root / f"wm_{SUITE}"
    return out


def test_bc_policy_rollouts_through_the_collector(bc_policies, tmp_path):
    res = evaluate(_cfg(tmp_path / "bc", policy=str(bc_policies[SUITE]), rollouts_per_task=1, max_steps=10,
                        execution_horizon=4))  # fmt: skip
    assert res["policy"]["kind"] == "wm"
    assert [r["steps"] for r in res["rollouts"]] == [10]
    assert res["throughput"]["env_steps"] >= 10


def test_policy_from_another_suite_or_without_its_encoder_is_refused(bc_policies, tmp_path):
    with pytest.raises(ValueError, match="trained on suite 'spatial'"):
        evaluate(_cfg(tmp_path / "a", policy=str(bc_policies["spatial"])))
    ckpt = bc_policies["wm"] / "checkpoint.pt"
    ckpt.rename(ckpt.with_suffix(".moved"))
    try:
        with pytest.raises(FileNotFoundError, match="frozen encoder"):
            evaluate(_cfg(tmp_path / "b", policy=str(bc_policies[SUITE])))
    finally:
        ckpt.with_suffix(".moved").rename(ckpt)
