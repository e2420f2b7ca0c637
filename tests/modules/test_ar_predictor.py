import pytest
import torch

from tclewm_rl.modules import AdaLNZeroBlock, ARPredictor, make_predictor


def _pred(**kw):
    torch.manual_seed(0)
    args = dict(latent_dim=16, num_frames=3, depth=2, heads=2, dim_head=8, mlp_dim=32, proj_hidden=32)
    args.update(kw)
    return ARPredictor(**args)


def _perturb_gates(module, std=0.2):
    """Give the zero-initialised AdaLN-zero layers random weights (what training does)."""
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, AdaLNZeroBlock):
                lin = m.modulation[-1]
                lin.weight.copy_(torch.randn(lin.weight.shape, generator=g) * std)
                lin.bias.copy_(torch.randn(lin.bias.shape, generator=g) * std)


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
@pytest.mark.parametrize("T", [1, 3, 4, 6])
def test_shapes_across_batch_layouts_and_lengths(batch, T):
    pred = _pred()
    z, c = torch.randn(*batch, T, 16), torch.randn(*batch, T, 16)
    if not batch:  # BatchNorm in training mode needs more than one row
        pred.eval()
    assert pred(z, c).shape == (*batch, T, 16)


def test_block_is_identity_at_init_and_gates_are_zero():
    block = AdaLNZeroBlock(16, heads=2, dim_head=8, mlp_dim=32, dropout=0.1)
    x, c = torch.randn(4, 3, 16), torch.randn(4, 3, 16)
    assert torch.equal(block(x, c), x)
    assert torch.count_nonzero(block.modulation[-1].weight) == 0
    assert torch.count_nonzero(block.modulation[-1].bias) == 0


def test_actions_matter_only_once_gates_move():
    pred = _pred().eval()
    z = torch.randn(4, 3, 16)
    c1, c2 = torch.randn(4, 3, 16), torch.randn(4, 3, 16)
    torch.testing.assert_close(pred(z, c1), pred(z, c2))  # identity blocks: no action path at init
    _perturb_gates(pred)
    assert not torch.allclose(pred(z, c1), pred(z, c2), atol=1e-4)


def test_one_training_step_opens_the_action_path():
    torch.manual_seed(0)
    net = make_predictor_default()
    z, a, target = torch.randn(8, 3, 16), torch.randn(8, 3, 28), torch.randn(8, 3, 16)
    a_other = torch.randn(8, 3, 28)
    net.eval()
    torch.testing.assert_close(net(z, a), net(z, a_other), rtol=0, atol=0)  # zero gates: no action path
    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    (net(z, a) - target).square().mean().backward()
    opt.step()
    net.eval()
    assert (net(z, a) - net(z, a_other)).abs().max() > 1e-4


def make_predictor_default():
    from tclewm_rl.modules import PredictorConfig

    cfg = PredictorConfig(depth=2, heads=2, dim_head=8, mlp_dim=32, proj_hidden=32, dropout=0.0)
    return make_predictor(cfg, latent_dim=16)


@pytest.mark.parametrize("T", [3, 5])
def test_causal_future_latents_and_actions_do_not_change_earlier_outputs(T):
    pred = _pred()
    _perturb_gates(pred)
    pred.eval()  # in training mode the projector's BatchNorm pools over time (as in LeWM)
    z, c = torch.randn(4, T, 16), torch.randn(4, T, 16)
    out = pred(z, c)
    for t in range(T):
        z2, c2 = z.clone(), c.clone()
        z2[:, t:] += 3.0
        c2[:, t:] -= 2.0
        out2 = pred(z2, c2)
        torch.testing.assert_close(out2[:, :t], out[:, :t])
        assert not torch.allclose(out2[:, t], out[:, t])


def test_sliding_window_keeps_context_at_h():
    pred = _pred()
    _perturb_gates(pred)
    pred.eval()
    z, c = torch.randn(4, 5, 16), torch.randn(4, 5, 16)
    out = pred(z, c)
    torch.testing.assert_close(out[:, :3], pred(z[:, :3], c[:, :3]))
    for t in (3, 4):  # output t sees frames t-2..t only
        torch.testing.assert_close(out[:, t], pred(z[:, t - 2 : t + 1], c[:, t - 2 : t + 1])[:, -1])
        z2 = z.clone()
        z2[:, : t - 2] += 5.0
        torch.testing.assert_close(pred(z2, c)[:, t], out[:, t])


def test_dropout_is_active_in_training_only():
    pred = _pred(dropout=0.5)
    _perturb_gates(pred)
    z, c = torch.randn(8, 3, 16), torch.randn(8, 3, 16)
    assert not torch.allclose(pred(z, c), pred(z, c))
    pred.eval()
    torch.testing.assert_close(pred(z, c), pred(z, c))


def test_mismatched_inputs_are_refused():
    with pytest.raises(ValueError, match=r"both \[\*, T, 16\]"):
        _pred()(torch.randn(2, 3, 16), torch.randn(2, 3, 8))


def test_bf16_cpu_attention_path_is_causal_and_close_to_fp32():
    pred = _pred()
    _perturb_gates(pred)
    pred.eval()
    z, c = torch.randn(4, 3, 16), torch.randn(4, 3, 16)
    ref = pred(z, c)
    z2 = z.clone()
    z2[:, 2] += 3.0
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out, out2 = pred(z, c), pred(z2, c)
    torch.testing.assert_close(out2[:, :2], out[:, :2])
    torch.testing.assert_close(out.float(), ref, atol=0.1, rtol=0.05)
