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


def test_modulations_one_per_token_equal_the_window_tensor():
    pred = _perturbed(2)
    z, c = torch.randn(4, 3, 16), torch.randn(4, 3, 16)
    mod = pred.modulations(c)  # [4, 3, depth, 6D]
    tokens = list(mod.unbind(1))
    assert torch.equal(pred.predict_next(z, tokens), pred.predict_next(z, mod))  # eager: stacked first
    n = torch.tensor([1, 2, 3, 3])
    assert torch.equal(pred.predict_next(z, tokens, n), pred.predict_next(z, mod, n))
    with pytest.raises(ValueError, match="one per token"):
        pred.predict_next(z, [t[:, :1] for t in tokens])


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


@pytest.mark.parametrize("depth", [1, 2, 3])
@pytest.mark.parametrize("P", [1, 2])
def test_a_prefix_every_row_shares_is_computed_once_with_the_same_result(depth, P):
    """Planning's case: the start's context is the same in every candidate's row. Computed once
    (shared=P), the result equals the per-row path and the full forward to float rounding."""
    from tclewm_rl.modules.predictor import shared_prefix

    pred = _perturbed(depth)
    B, h = 7, 3
    z, c = torch.randn(B, h, 16), torch.randn(B, h, 16)
    z[:, :P], c[:, :P] = z[:1, :P], c[:1, :P]  # the shared leading tokens
    assert shared_prefix(z, c) == P  # c stands in for the actions here
    mod = pred.modulations(c)
    shared = pred.predict_next(z, mod, shared=P)
    per_row = pred.predict_next(z, mod)
    torch.testing.assert_close(shared, per_row, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(shared, pred(z, c)[:, -1], rtol=1e-5, atol=1e-5)
    assert not torch.equal(shared[0], shared[1])  # the rows still differ where their tokens do
    pred.share_prefix = False  # the module's switch: the per-row path, whatever shared says
    assert torch.equal(pred.predict_next(z, mod, shared=P), per_row)
    # a promise the rows break shows: row 0's prefix is taken for every row
    z2 = z.clone()
    z2[1:, 0] += torch.randn(B - 1, 16)  # (a constant shift would vanish in the LayerNorm)
    pred.share_prefix = True
    assert shared_prefix(z2, c) == 0
    wrong = pred.predict_next(z2, mod, shared=P)
    assert torch.allclose(wrong, shared, atol=1e-6) and not torch.allclose(
        wrong, pred(z2, c)[:, -1], atol=1e-3
    )


def test_shared_prefix_counts_the_leading_tokens_every_row_shares():
    from tclewm_rl.modules.predictor import shared_prefix

    z, a = torch.randn(1, 3, 8).repeat(4, 1, 1), torch.randn(1, 3, 5).repeat(4, 1, 1)
    assert shared_prefix(z, a) == 2  # at most T - 1: the last token is what is computed
    assert shared_prefix(z[:1], a[:1]) == 0  # one row: nothing to share
    a2 = a.clone()
    a2[3, 1] += 1e-6  # the same latent with another action (a candidate's first block)
    assert shared_prefix(z, a2) == 1
    z2 = z.clone()
    z2[2, 0, 5] = 0.0
    assert shared_prefix(z2, a) == 0
    assert shared_prefix(z.reshape(2, 2, 3, 8), a.reshape(2, 2, 3, 5)) == 2  # any leading batch dims
    with pytest.raises(ValueError, match="must be"):
        shared_prefix(z, a[:, :2])


@pytest.mark.parametrize("n", [1, 2])
def test_rows_with_the_same_number_of_frames_skip_the_padding_with_the_same_result(n):
    """Every row holding n < h frames (an episode's first plan, expanded over the candidates):
    computed on the n frames alone, equal to the masked path the same rows take in a mixed batch;
    a shared prefix counted over the padded window loses the padding slots."""
    pred = _perturbed()
    B, h = 5, 3
    z, c = torch.randn(B, h, 16), torch.randn(B, h, 16)
    z[:, :2], c[:, :2] = z[:1, :2], c[:1, :2]  # padding and (for n = 2) the first frame: shared
    mod = pred.modulations(c)
    uniform = pred.predict_next(z, mod, torch.full((B, 1), n))
    mixed_n = torch.tensor([[n]] * B + [[3]])  # one full row forces the masked path for all
    mixed = pred.predict_next(torch.cat([z, z[:1]]), torch.cat([mod, mod[:1]]), mixed_n)[:B]
    torch.testing.assert_close(uniform, mixed, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(uniform, pred(z[:, h - n :], c[:, h - n :])[:, -1], rtol=1e-5, atol=1e-5)
    shared = pred.predict_next(z, mod, torch.full((B, 1), n), shared=2)
    torch.testing.assert_close(shared, uniform, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(pred.predict_next(z, mod, mixed_n[:B].clone(), shared=2), uniform)


def test_the_compiled_planning_path_equals_the_eager_one():
    """compile_planning: full windows, a shared prefix and short uniform contexts go through
    torch.compile with the eager outputs (to float rounding); masked rows stay eager; bad input is
    the same error; compile_planning(False) is eager again."""
    from tclewm_rl.modules.action_embed import ActionEmbedder
    from tclewm_rl.modules.predictor import ActionConditionedPredictor

    pred = _perturbed(2)
    net = ActionConditionedPredictor(ActionEmbedder(action_dim=28, embed_dim=16), pred).eval()
    B = 6
    z, a = torch.randn(B, 3, 16), torch.randn(B, 3, 28)
    z[:, :1], a[:, :1] = z[:1, :1], a[:1, :1]
    with torch.no_grad():
        mod = net.action_modulations(a)
        eager = {"full": net.predict_next(z, mod), "shared": net.predict_next(z, mod, shared=1),
                 "short": net.predict_next(z, mod, torch.full((B,), 2)),
                 "masked": net.predict_next(z, mod, torch.tensor([1, 2, 3, 3, 2, 1]))}  # fmt: skip
        assert net.compile_planning() is net and pred._compiled == {} and pred.planning_compiled
        cmod = net.action_modulations(a)
        torch.testing.assert_close(cmod, mod, rtol=1e-5, atol=1e-6)
        compiled = {"full": net.predict_next(z, cmod), "shared": net.predict_next(z, cmod, shared=1),
                    "short": net.predict_next(z, cmod, torch.full((B,), 2)),
                    "masked": net.predict_next(z, cmod, torch.tensor([1, 2, 3, 3, 2, 1]))}  # fmt: skip
        assert set(pred._compiled) == {"modulations", "full", "shared"}  # the masked path is not compiled
        for k in eager:
            torch.testing.assert_close(compiled[k], eager[k], rtol=1e-5, atol=1e-5)
        # the window's modulations one per token (the latent env's state): stacked inside the graph
        tokens = list(cmod.unbind(1))
        by_token = {"full": net.predict_next(z, tokens), "shared": net.predict_next(z, tokens, shared=1),
                    "short": net.predict_next(z, tokens, torch.full((B,), 2)),
                    "masked": net.predict_next(z, tokens, torch.tensor([1, 2, 3, 3, 2, 1]))}  # fmt: skip
        assert {"full_tokens", "shared_tokens"} <= set(pred._compiled)
        for k in eager:
            torch.testing.assert_close(by_token[k], eager[k], rtol=1e-5, atol=1e-5)
        with pytest.raises(ValueError, match="one per token"):
            net.predict_next(z, tokens[:2])
        with pytest.raises(ValueError, match="k stacked 7-D actions"):
            net.action_modulations(torch.randn(B, 3, 27))
        # a pickled (or deep-copied) compiled predictor leaves its graphs behind and compiles its own
        import pickle

        back = pickle.loads(pickle.dumps(net))
        assert back.predictor._compiled == {}
        torch.testing.assert_close(back.predict_next(z, cmod), eager["full"], rtol=1e-5, atol=1e-5)
        net.compile_planning(False)
        assert pred._compiled is None and torch.equal(net.predict_next(z, mod), eager["full"])
        assert not pred.planning_compiled


@pytest.mark.parametrize("Tk", [1, 2, 3, 4, 6])
def test_short_window_attention_equals_the_attention_kernel(Tk):
    from tclewm_rl.modules.predictor import _sdpa

    F = torch.nn.functional
    g = torch.Generator().manual_seed(Tk)
    q, k, v = (torch.randn(5, 2, Tk, 8, generator=g) for _ in range(3))
    ref = F.scaled_dot_product_attention(q, k, v, is_causal=Tk > 1)
    torch.testing.assert_close(_sdpa(q, k, v, causal=Tk > 1), ref, rtol=1e-5, atol=1e-6)
    last = q[:, :, -1:]  # the last query over every key
    torch.testing.assert_close(_sdpa(last, k, v), F.scaled_dot_product_attention(last, k, v))
    # a boolean mask per row (True: attend), as the left-padded path builds, each query sees itself
    mask = torch.rand(5, 1, Tk, Tk, generator=g) > 0.5
    mask |= torch.eye(Tk, dtype=torch.bool)
    ref = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    torch.testing.assert_close(_sdpa(q, k, v, mask), ref, rtol=1e-5, atol=1e-6)
    assert (_sdpa(q, k, v) - _sdpa(q, k, v, causal=True)).abs().max() > 1e-3 or Tk == 1  # the mask matters
