"""The predictor's incremental (planning) path equals its full forward, to float rounding."""

import pytest
import torch

from tclewm_rl.modules import AdaLNZeroBlock, ARPredictor, PredictorConfig, make_predictor


def _perturbed(depth=2, dropout=0.1, seed=0):
    """A predictor whose AdaLN-zero gates are open (zero-initialised gates hide the action path)."""
    torch.manual_seed(seed)
    pred = ARPredictor(latent_dim=16, num_frames=3, depth=depth, heads=2, dim_head=8, mlp_dim=32,
                       proj_hidden=32, dropout=dropout)  # fmt: skip
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for m in pred.modules():
            if isinstance(m, AdaLNZeroBlock):
                lin = m.modulation[-1]
                lin.weight.copy_(torch.randn(lin.weight.shape, generator=g) * 0.3)
                lin.bias.copy_(torch.randn(lin.bias.shape, generator=g) * 0.3)
        # non-trivial BatchNorm running statistics, as after training
        pred.projector.norm.running_mean.copy_(torch.randn(32, generator=g))
        pred.projector.norm.running_var.copy_(torch.rand(32, generator=g) + 0.5)
    return pred.eval()


@pytest.mark.parametrize("depth", [1, 2, 3])
@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
@pytest.mark.parametrize("T", [1, 2, 3])
def test_predict_next_equals_last_output_of_forward(depth, batch, T):
    pred = _perturbed(depth)
    z, c = torch.randn(*batch, T, 16), torch.randn(*batch, T, 16)
    full = pred(z, c)[..., -1, :]
    fast = pred.predict_next(z, pred.modulations(c))
    assert fast.shape == (*batch, 16)
    torch.testing.assert_close(fast, full, rtol=1e-5, atol=1e-5)
    assert (full - pred(z, torch.randn_like(c))[..., -1, :]).abs().max() > 1e-3  # actions matter


def test_left_padded_rows_equal_forward_on_their_valid_frames():
    pred = _perturbed()
    B, h = 6, 3
    n = torch.tensor([1, 2, 3, 1, 2, 3])
    z, c = torch.randn(B, h, 16), torch.randn(B, h, 16)
    fast = pred.predict_next(z, pred.modulations(c), n)
    for b in range(B):
        k = int(n[b])
        ref = pred(z[b : b + 1, h - k :], c[b : b + 1, h - k :])[0, -1]
        torch.testing.assert_close(fast[b], ref, rtol=1e-5, atol=1e-5)
    # what sits in the padding slots does not matter (as long as it is finite)
    z2, c2 = z.clone(), c.clone()
    for b in range(B):
        z2[b, : h - int(n[b])] = 1e3 * torch.randn(h - int(n[b]), 16)
        c2[b, : h - int(n[b])] = torch.randn(h - int(n[b]), 16)
    torch.testing.assert_close(pred.predict_next(z2, pred.modulations(c2), n[:, None]), fast)


def test_rollout_over_the_sliding_window_equals_naive_recomputation():
    """LeWM's rollout: each step runs the predictor on the last h frames of the growing sequence."""
    torch.manual_seed(3)
    net = make_predictor(
        PredictorConfig(depth=2, heads=2, dim_head=8, mlp_dim=32, proj_hidden=32, dropout=0.1), latent_dim=16
    )
    _perturb(net)
    net.eval()
    B, h, steps = 4, 3, 6
    z = [torch.randn(B, 16)]
    actions = torch.randn(B, steps, 28)
    mods = net.action_modulations(actions)  # [B, steps, depth, 6D]
    zs_fast = torch.stack(z, 1)
    ms = mods[:, :0]
    for t in range(steps):
        ms = torch.cat([ms, mods[:, t : t + 1]], 1)[:, -h:]
        zc = zs_fast[:, -h:]
        nxt = net.predict_next(zc, ms[:, -zc.shape[1] :])
        zs_fast = torch.cat([zs_fast, nxt[:, None]], 1)
        zs = torch.stack(z, 1)
        z.append(net(zs[:, -h:], actions[:, max(0, t + 1 - h) : t + 1])[:, -1])
    torch.testing.assert_close(zs_fast, torch.stack(z, 1), rtol=1e-4, atol=1e-5)


def _perturb(module):
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, AdaLNZeroBlock):
                m.modulation[-1].weight.copy_(torch.randn(m.modulation[-1].weight.shape, generator=g) * 0.3)


def test_incremental_path_refuses_training_mode_and_bad_shapes():
    pred = _perturbed().train()
    z, c = torch.randn(2, 3, 16), torch.randn(2, 3, 16)
    with pytest.raises(RuntimeError, match="eval"):
        pred.predict_next(z, pred.modulations(c))
    pred.eval()
    with pytest.raises(ValueError, match="T <= h"):
        pred.predict_next(torch.randn(2, 4, 16), pred.modulations(torch.randn(2, 4, 16)))
    with pytest.raises(ValueError, match="modulations"):
        pred.predict_next(z, pred.modulations(c)[:, :2])
    with pytest.raises(ValueError, match="num_valid"):
        pred.predict_next(z, pred.modulations(c), torch.tensor([0, 3]))


def test_training_forward_is_unchanged_by_the_planning_path():
    """The planning methods add no parameters or buffers and leave the training forward alone."""
    a, b = _perturbed(), _perturbed()
    assert a.state_dict().keys() == b.state_dict().keys()
    a.train(), b.train()
    z, c = torch.randn(8, 3, 16), torch.randn(8, 3, 16)
    torch.manual_seed(0)
    out_a = a(z, c)
    b.eval()
    b.predict_next(z, b.modulations(c))
    b.train()
    torch.manual_seed(0)
    torch.testing.assert_close(b(z, c), out_a, rtol=0, atol=0)
