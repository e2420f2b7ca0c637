import pytest
import torch

from tclewm_rl.modules import ActionEmbedder


@pytest.mark.parametrize("batch", [(4,), (2, 4), (2, 3, 4)])
def test_shapes(batch):
    emb = ActionEmbedder(action_dim=28, embed_dim=16)
    assert emb(torch.randn(*batch, 28)).shape == (*batch, 16)


def test_matches_lewm_conv1d_form():
    torch.manual_seed(0)
    emb = ActionEmbedder(action_dim=28, embed_dim=16)
    a = torch.randn(3, 5, 28)  # [B, T, k·7]
    conv = torch.nn.functional.conv1d(a.transpose(1, 2), emb.smooth.weight[..., None], emb.smooth.bias)
    ref = emb.mlp(conv.transpose(1, 2))
    torch.testing.assert_close(emb(a), ref)
    assert emb.smooth.out_features == 10 and emb.mlp[0].out_features == 4 * 16


def test_per_step_embedding_is_independent_across_time():
    emb = ActionEmbedder(action_dim=14, embed_dim=8)
    a = torch.randn(2, 4, 14)
    a2 = a.clone()
    a2[:, 2] += 1.0
    e, e2 = emb(a), emb(a2)
    torch.testing.assert_close(e[:, [0, 1, 3]], e2[:, [0, 1, 3]])
    assert not torch.allclose(e[:, 2], e2[:, 2])


def test_wrong_action_width_says_what_to_check():
    with pytest.raises(ValueError, match="frame skip"):
        ActionEmbedder(action_dim=28, embed_dim=8)(torch.randn(2, 4, 7))
