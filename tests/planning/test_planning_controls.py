"""Issue #37's planning controls: the latent-whitened cost, the one-iteration CEM floor (cem1) and the
gripper-only pairs reported apart."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tclewm_rl.planning.latent_env import LatentPlanningEnv, make_start
from tclewm_rl.planning.protocol import PlanConfig, _summary
from tclewm_rl.planning.whitening import whitening_from_latents


def test_whitening_gives_the_mahalanobis_distance():
    g = torch.Generator().manual_seed(0)
    mix = torch.randn(5, 5, generator=g)
    z = torch.randn(4000, 5, generator=g) @ mix  # correlated, anisotropic
    W = whitening_from_latents(z, ridge=0.0)
    d = torch.randn(7, 5, generator=g)
    cov = torch.cov(z.double().T)
    want = torch.einsum("nd,de,ne->n", d.double(), torch.linalg.inv(cov), d.double())
    torch.testing.assert_close((d @ W).square().sum(-1).double(), want, rtol=1e-4, atol=1e-4)
    # the ridge bounds what a direction the frames never move can weigh
    flat = torch.cat([z[:, :4], torch.zeros(4000, 1)], 1)
    with pytest.raises(ValueError, match="singular"):
        whitening_from_latents(flat, ridge=0.0)
    Wr = whitening_from_latents(flat, ridge=1e-3)
    assert torch.isfinite(Wr).all()
    with pytest.raises(ValueError, match="latents"):
        whitening_from_latents(torch.zeros(1, 3))


def test_latent_env_cost_transform_changes_only_the_cost(toy):
    start = make_start(torch.zeros(1, 4), torch.zeros(0, 4), torch.tensor([1.0, 0.0, 0.0, 0.0]), history=2)
    action = torch.tensor([0.0, 1.0, 0.0, 0.0])
    W = torch.diag(torch.tensor([3.0, 1.0, 1.0, 1.0]))
    rewards = []
    for transform in (None, torch.eye(4), W):
        env = LatentPlanningEnv(toy, -torch.ones(4), torch.ones(4), horizon=1, cost_transform=transform)
        td = env.reset(start.clone())
        td.set("action", action)
        rewards.append(float(env.step(td)["next", "reward"]))
    # z_next = 0.5 * action = (0, .5, 0, 0); goal (1, 0, 0, 0): L2 = 1 + .25; whitened 9 + .25
    assert rewards[0] == pytest.approx(-1.25) and rewards[1] == pytest.approx(-1.25)
    assert rewards[2] == pytest.approx(-9.25)
    with pytest.raises(ValueError, match="cost_transform"):
        LatentPlanningEnv(toy, -torch.ones(4), torch.ones(4), horizon=1, cost_transform=torch.eye(3))


def test_gripper_only_pairs_are_reported_apart():
    rec = {"solved_at_start": False, "gripper_only": False}
    records = [
        {**rec, "method": "mpc", "success": True},
        {**rec, "method": "mpc", "success": False},
        {**rec, "method": "mpc", "success": True, "gripper_only": True},
        {**rec, "method": "mpc", "success": True, "solved_at_start": True},
        {"method": "mpc", "success": False, "solved_at_start": False},  # a record from before the flag
    ]
    main = _summary(records, ["mpc"])["mpc"]
    grip = _summary(records, ["mpc"], gripper_only=True)["mpc"]
    assert (main["successes"], main["pairs"]) == (1, 3)
    assert (grip["successes"], grip["pairs"]) == (1, 1)


def test_plan_config_takes_the_controls():
    cfg = PlanConfig(suite="smoke", methods=["cem1", "noop"], wm_checkpoint="x", cost="whitened")
    assert cfg.cost == "whitened"
    with pytest.raises(ValueError, match="cost"):
        PlanConfig(suite="smoke", methods=["noop"], cost="cosine")
    with pytest.raises(ValueError, match="wm_checkpoint"):
        PlanConfig(suite="smoke", methods=["cem1"])
    assert "cem1" not in PlanConfig(suite="smoke", wm_checkpoint="x").methods  # not a default method


def test_cem1_and_the_whitened_cost_end_to_end(make_square_dataset, tmp_path):
    from tclewm_rl.checkpoints import load_world_model
    from tclewm_rl.planning.protocol import evaluate_goals
    from tclewm_rl.planning.whitening import model_whitening
    from tclewm_rl.trainers.world_model import TrainWMConfig, train_world_model

    data = make_square_dataset(tmp_path / "data", episodes=6, length=30)
    train_world_model(
        TrainWMConfig.from_preset(
            "cpu", data=str(data), out=str(tmp_path / "wm"), steps=2, batch_size=4, num_directions=32,
            progress=False, collect_if_missing=False, precision="fp32", val_every=0, logger="none",
        )
    )  # fmt: skip
    wm, meta = load_world_model(tmp_path / "wm")
    w = model_whitening(meta, wm, frames=64)
    D = wm["predictor"].module.latent_dim
    assert w["W"].shape == (D, D) and w["frames"] == 64 and 0 < w["effective_dims"] <= D
    z = torch.randn(3, D)
    assert torch.isfinite(z @ w["W"]).all()

    cfg = PlanConfig(wm_checkpoint=str(tmp_path / "wm"), suite="smoke", tasks=["pick_place_bowl"], ks=[8],
                     pairs_per_task=1, methods=["mpc", "cem1", "noop"], iterations=2, candidates=16, top_k=4,
                     cost="whitened", whiten_frames=64, videos=0, device="cpu",
                     out=str(tmp_path / "plan"))  # fmt: skip
    res = evaluate_goals(cfg)
    assert res["planning_cost"]["cost"] == "whitened" and res["planning_cost"]["frames"] == 64
    stored = json.loads((tmp_path / "plan" / "results.json").read_text())
    assert stored["planning_cost"] == res["planning_cost"]
    block = res["by_k"]["8"]
    by_method = {r["method"]: r for r in block["records"]}
    assert set(by_method) == {"mpc", "cem1", "noop"}
    assert "gripper_only" in by_method["noop"] and "gripper_only" in block["counts"]
    if not by_method["cem1"]["solved_at_start"]:
        assert by_method["cem1"]["plans"] >= 1 and by_method["noop"]["plans"] == 0
    assert set(block["summary_gripper_only"]) == {"mpc", "cem1", "noop"}
    # a whitened run whose training data is gone says what to do
    meta_gone = {**meta, "dataset": {"path": str(tmp_path / "nothing")}}
    with pytest.raises(FileNotFoundError, match="--cost l2"):
        model_whitening(meta_gone, wm)
    np.testing.assert_equal(cfg.methods, ["mpc", "cem1", "noop"])
