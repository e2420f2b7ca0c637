"""Object-pose decodability on real collected demonstrations (smoke suite, the real env and expert)."""

import numpy as np
import pytest
import torch

from tclewm_rl import keys
from tclewm_rl.analysis.object_poses import (
    encode_features,
    object_pose_decodability,
    object_pose_targets,
    random_encoder,
    task_objects,
)
from tclewm_rl.envs.registry import get_task


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from tclewm_rl.collectors import CollectConfig, collect_demonstrations

    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("poses") / "data"
    tasks = ["pick_place_bowl", "stack_blocks"]
    cfg = CollectConfig(suite="smoke", out=str(out), demos_per_task=4, tasks=tasks, workers=1, image_size=64,
                        seed=0, progress=False)  # fmt: skip
    return collect_demonstrations(cfg)


def _frames(ds):
    n = ds.num_frames
    get = lambda k: ds.data.get(k)[:n].numpy().reshape(n)  # noqa: E731
    return np.arange(n), get(keys.TASK_ID), get(keys.EPISODE), get(keys.STEP)


def test_task_objects_are_the_target_and_the_predicate_objects():
    assert task_objects(get_task("smoke", "pick_place_bowl")) == ["red_block", "bowl"]
    long = get_task("long", "press_button_and_put_red_block_in_bowl")
    assert set(task_objects(long)) == {long.target, "button_press", "red_block", "bowl"}


def test_targets_are_the_privileged_positions_of_the_named_objects(demos):
    rows, task, episode, step = _frames(demos)
    targets, objects = object_pose_targets(demos, rows, task)
    names = {o["task"]: o for o in objects.values()}
    assert names["pick_place_bowl"]["objects"] == ["red_block", "bowl"]
    assert names["stack_blocks"]["objects"] == ["red_block", "blue_block"]
    t = next(k for k, o in objects.items() if o["task"] == "stack_blocks")
    m = torch.as_tensor(task == t)
    want = torch.cat([demos.data.get((keys.PRIVILEGED, f"{o}_pose"))[: demos.num_frames][m][:, :3]
                      for o in ("red_block", "blue_block")], -1)  # fmt: skip
    np.testing.assert_allclose(targets[t], want.double().numpy())
    # features that contain the poses decode them; features without them do not
    rng = np.random.default_rng(0)
    y_all = np.zeros((len(rows), 6))
    for k, y in targets.items():
        y_all[task == k] = y
    good = np.c_[y_all @ rng.normal(size=(6, 6)), rng.normal(size=(len(rows), 4))]
    res = object_pose_decodability(good, targets, task, episode, step)
    assert res["pearson"] > 0.99 and set(res["per_task"]) == set(targets)
    # the resting support's height never moves (< 1 mm): left out rather than correlated as jitter
    assert all(k[-1] is False and k[0] is True for k in res["kept"].values())
    bad = object_pose_decodability(rng.normal(size=(len(rows), 10)), targets, task, episode, step)
    assert bad["pearson"] < 0.5


def test_random_encoder_is_the_bc_random_baseline_and_tokens_have_the_bc_width(demos):
    import dataclasses

    from tclewm_rl.modules.presets import get_preset
    from tclewm_rl.trainers.bc import build_frozen_encoder  # the BC trainer's own entry point

    ec = dataclasses.asdict(get_preset("cpu").encoder)
    mine = random_encoder(ec, seed=3)
    theirs, _ = build_frozen_encoder("random", encoder_config=ec, seed=3)
    for (n, a), (_, b) in zip(mine.state_dict().items(), theirs.encoder.state_dict().items()):
        assert torch.equal(a, b), n
    assert not torch.equal(next(iter(random_encoder(ec, seed=4).parameters())), next(iter(mine.parameters())))
    feats = encode_features({"random": mine}, demos.data, np.arange(5), ec["views"], batch_size=2)
    assert feats["random"]["z"].shape == (5, ec["latent_dim"])
    assert feats["random"]["tokens"].shape == (5, len(ec["views"]) * 17 * ec["width"])  # 34 tokens of C


def test_a_dataset_without_privileged_state_is_refused_with_the_fix(tmp_path):
    from tclewm_rl.data import DemoDataset

    ds = DemoDataset.create(tmp_path / "d", capacity=4, info={"suite": "smoke"})
    with pytest.raises(ValueError, match="collect_demos"):
        object_pose_targets(ds, np.arange(0), np.arange(0))


def test_targets_of_an_mcap_reimport_are_those_of_the_collection(demos, tmp_path):
    # an imported dataset keeps no per-episode task record: the names come from its manifest
    from tclewm_rl.data import export_mcap, import_mcap

    (path,) = export_mcap(demos, tmp_path / "demos.mcap", progress=False)
    back = import_mcap(path, tmp_path / "back")
    rows, task, _, _ = _frames(demos)
    targets, objects = object_pose_targets(demos, rows, task)
    targets_back, objects_back = object_pose_targets(back, rows, task)
    assert objects_back == objects and {o["task"] for o in objects.values()} == {
        "pick_place_bowl",
        "stack_blocks",
    }
    for t in targets:
        np.testing.assert_array_equal(targets_back[t], targets[t])
