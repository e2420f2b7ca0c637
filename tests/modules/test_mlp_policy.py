"""CortexBench's MLP BC head: shapes across batch layouts, frame stacking from pixels (CatFrames'
layout included), gradients only into the head, statistics in the state dict, rebuild from hparams."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from tclewm_rl import keys
from tclewm_rl.losses import MLPBCLoss
from tclewm_rl.modules.encoder import MultiViewEncoder
from tclewm_rl.modules.mlp_policy import FRAME_EMBEDDINGS, MLPHead, make_mlp_bc_policy
from tclewm_rl.modules.policy import ActionChunkExecutor, ViewTokensAdapter
from tclewm_rl.modules.vit import ViT

GRIP = (keys.PROPRIO, "gripper_distance")
PROPRIO = [keys.EE_POS, GRIP]


def _policy(embed_dim=8, **kw):
    return make_mlp_bc_policy(
        embed_dim=embed_dim, proprio_dims=[3, 1], action_mean=torch.zeros(4), action_std=torch.ones(4),
        proprio_keys=PROPRIO, **kw,
    )  # fmt: skip


def _td(*batch, embed_dim=8):
    return TensorDict(
        {
            FRAME_EMBEDDINGS: torch.randn(*batch, 3, embed_dim),
            keys.PROPRIO: {"ee_pos": torch.randn(*batch, 3), "gripper_distance": torch.rand(*batch, 1)},
        },
        list(batch),
    )


def test_cortexbench_architecture():
    head = _policy(embed_dim=768).head  # a ViT-B embedding, 3 frames, 4 proprio values
    linears = [m for m in head.net if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [
        (3 * 768 + 4, 256),
        (256, 256),
        (256, 256),
        (256, 4),
    ]
    assert sum(isinstance(m, torch.nn.ReLU) for m in head.net) == 3


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_shapes_across_batch_layouts(batch):
    policy = _policy()
    out = policy(_td(*batch))
    assert out[keys.ACTION].shape == (*batch, 4) and out[keys.ACTION_CHUNK].shape == (*batch, 1, 4)
    assert out[keys.ACTION].abs().max() <= 1


def test_bad_inputs_are_refused():
    policy = _policy()
    with pytest.raises(ValueError, match=r"\[\*, 3, D\]"):
        policy(_td(2).set(FRAME_EMBEDDINGS, torch.randn(2, 2, 8)))
    with pytest.raises(KeyError, match="gripper_distance"):
        policy(_td(2).exclude(GRIP))
    with pytest.raises(ValueError, match="one size per proprio key"):
        make_mlp_bc_policy(
            embed_dim=8, proprio_dims=[3], action_mean=torch.zeros(4), action_std=torch.ones(4)
        )
    with pytest.raises(ValueError, match=">= 1"):
        MLPHead(0, 4)


def _encoder():
    vit = ViT(image_size=32, patch_size=8, width=24, depth=1, heads=2)
    return MultiViewEncoder(vit, num_views=1, latent_dim=8, proj_hidden=32)


def test_frozen_encoder_from_stacked_pixels_gets_no_gradient():
    wm = _encoder()
    policy = _policy(
        embed_dim=24, encoder=ViewTokensAdapter(wm, cameras=("top_cap2",)), cameras=("top_cap2",)
    )
    pixels = torch.randint(0, 256, (4, 3, 3, 32, 32), dtype=torch.uint8)  # [B, K, 3, H, W]
    td = _td(4).exclude(FRAME_EMBEDDINGS).set((keys.PIXELS, "top_cap2"), pixels)
    td.set(keys.ACTION, torch.rand(4, 4) * 2 - 1)
    MLPBCLoss(policy)(td)["loss_bc"].backward()
    assert all(p.grad is None and not p.requires_grad for p in wm.parameters()) and not wm.training
    assert all(p.grad is not None for p in policy.head.parameters())
    # TorchRL's CatFrames(N=3, dim=-3) layout [B, 9, H, W] gives the same features
    cat = td.clone().set((keys.PIXELS, "top_cap2"), pixels.reshape(4, 9, 32, 32))
    torch.testing.assert_close(policy.features(cat), policy.features(td))
    # the oldest frame matters: a different first frame changes the features
    other = pixels.clone()
    other[:, 0] = 255 - other[:, 0]
    assert not torch.allclose(
        policy.features(td.clone().set((keys.PIXELS, "top_cap2"), other)), policy.features(td)
    )


def test_statistics_travel_and_rebuild():
    policy = _policy(feature_mean=torch.full((28,), 0.5), feature_std=torch.full((28,), 2.0))
    state = policy.state_dict()
    assert {"feature_mean", "feature_std", "normalizer.mean", "normalizer.std"} <= set(state)
    hp = policy.hparams
    again = make_mlp_bc_policy(
        embed_dim=(hp["in_dim"] - 4) // hp["frames"], proprio_dims=[3, 1], action_mean=torch.zeros(4),
        action_std=torch.ones(4), frames=hp["frames"], hidden=hp["hidden"],
        proprio_keys=[tuple(k) for k in hp["proprio_keys"]],
    )  # fmt: skip
    again.load_state_dict(state)
    td = _td(3)
    torch.testing.assert_close(again(td.clone())[keys.ACTION], policy(td.clone())[keys.ACTION])


def test_toy_fit_learns_a_linear_policy():
    """On a toy task (action = a fixed linear map of the features, within [-1, 1]) the head fits it."""
    torch.manual_seed(0)
    n = 512
    data = _td(n)
    w = torch.randn(28, 4) * 0.1
    feats = torch.cat(
        [
            data[FRAME_EMBEDDINGS].reshape(n, -1),
            data["proprio", "ee_pos"],
            data["proprio", "gripper_distance"],
        ],
        -1,
    )
    data.set(keys.ACTION, torch.tanh(feats @ w))
    policy = _policy()
    loss_fn = MLPBCLoss(policy)
    opt = torch.optim.Adam(policy.head.parameters(), lr=1e-3)  # CortexBench's lr
    first = float(loss_fn(data)["loss_bc"].detach())
    for _ in range(300):
        idx = torch.randint(n, (64,))
        loss = loss_fn(data[idx])["loss_bc"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    last = loss_fn(data).detach()
    assert float(last["loss_bc"]) < 0.1 * first
    assert float(last["action_mse_raw"]) < 0.01


def test_runs_under_the_chunk_executor_one_action_per_step():
    policy = _policy()
    actor = ActionChunkExecutor(policy)
    assert actor.horizon == 1
    td = _td(2).set(keys.IS_INIT, torch.zeros(2, 1, dtype=torch.bool))
    a = actor(td.clone())[keys.ACTION]
    b = actor(td.clone())[keys.ACTION]
    assert a.shape == (2, 4) and actor.num_replans == 4  # re-planned at every step
    torch.testing.assert_close(a, b)
