import pytest
import torch
from tensordict import TensorDict

from tclewm_rl import keys
from tclewm_rl.modules import AdaLNZeroBlock, make_encoder_module, make_world_model


def _perturb_gates(module):
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, AdaLNZeroBlock):
                m.modulation[-1].weight.normal_(0, 0.1)


def test_world_model_writes_documented_keys(tiny_cfg, make_window):
    wm = make_world_model(tiny_cfg)
    td = make_window(tiny_cfg, B=3, T=4)
    out = wm(td)
    assert out[keys.LATENT].shape == (3, 4, 12)
    assert out[keys.PRED_LATENT].shape == (3, 4, 12)
    assert keys.CLS_TOKENS not in out.keys() and keys.PATCH_TOKENS not in out.keys()
    assert set(wm.in_keys) == {keys.PIXELS_AGENTVIEW, keys.PIXELS_WRIST, keys.ACTION}
    assert set(wm.out_keys) == {keys.LATENT, keys.PRED_LATENT}


def test_with_tokens_and_plain_modules_agree(tiny_cfg, make_window):
    torch.manual_seed(0)
    wm = make_world_model(tiny_cfg, with_tokens=True).eval()
    td = make_window(tiny_cfg, B=2, T=4)
    out = wm(td.clone(False))
    assert out[keys.CLS_TOKENS].shape == (2, 4, 2, 24)
    assert out[keys.PATCH_TOKENS].shape == (2, 4, 2, 4, 24)
    enc, pred = wm["encoder"].module, wm["predictor"].module
    z, cls, _ = enc(td[keys.PIXELS_AGENTVIEW], td[keys.PIXELS_WRIST])
    torch.testing.assert_close(out[keys.LATENT], z)
    torch.testing.assert_close(out[keys.CLS_TOKENS], cls)
    torch.testing.assert_close(out[keys.PRED_LATENT], pred(z, td[keys.ACTION]))


def test_encoder_module_on_single_frames_and_shared_weights(tiny_cfg, make_window):
    wm = make_world_model(tiny_cfg)
    frozen = make_encoder_module(tiny_cfg.encoder, with_tokens=True, encoder=wm["encoder"].module)
    assert frozen.module is wm["encoder"].module
    td = make_window(tiny_cfg, B=5, T=1)[:, 0]  # batch [B]
    out = frozen(td)
    assert out[keys.LATENT].shape == (5, 12)
    assert out[keys.PATCH_TOKENS].shape == (5, 2, 4, 24)


def test_gradients_reach_every_parameter(tiny_cfg, make_window):
    torch.manual_seed(0)
    wm = make_world_model(tiny_cfg)
    _perturb_gates(wm)  # at init the zero gates block the predictor blocks' inner weights
    out = wm(make_window(tiny_cfg, B=4, T=4))
    z, zp = out[keys.LATENT], out[keys.PRED_LATENT]
    ((zp[:, :-1] - z[:, 1:]).square().mean() + z.square().mean()).backward()
    missing = [n for n, p in wm.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing, f"no gradient reached {missing}"


def test_inputs_not_mutated(tiny_cfg, make_window):
    wm = make_world_model(tiny_cfg)
    td = make_window(tiny_cfg)
    before = td.clone()
    wm(td)
    for key in (keys.PIXELS_AGENTVIEW, keys.PIXELS_WRIST, keys.ACTION):
        assert torch.equal(td[key], before[key])


def test_bf16_autocast_forward_backward(tiny_cfg, make_window):
    torch.manual_seed(0)
    wm = make_world_model(tiny_cfg).eval()
    td = make_window(tiny_cfg)
    ref = wm(td.clone(False))
    wm.train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = wm(td.clone(False))
        loss = (out[keys.PRED_LATENT][:, :-1].float() - out[keys.LATENT][:, 1:].float()).square().mean()
    loss.backward()
    assert torch.isfinite(loss)
    assert all(torch.isfinite(p.grad).all() for p in wm.parameters() if p.grad is not None)
    wm.eval()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = wm(td.clone(False))
    torch.testing.assert_close(out[keys.LATENT].float(), ref[keys.LATENT], atol=0.15, rtol=0.1)


def test_preset_by_name_and_missing_key_error(tiny_cfg, make_window):
    wm = make_world_model(tiny_cfg)
    td = make_window(tiny_cfg).exclude(keys.ACTION)
    with pytest.raises(KeyError):
        wm(td)
    assert isinstance(make_world_model("cpu")["encoder"].module.vit.width, int)


def test_wrong_image_size_names_the_fix(tiny_cfg, make_window):
    wm = make_world_model(tiny_cfg)
    px = torch.zeros(2, 4, 3, 32, 32, dtype=torch.uint8)
    td = TensorDict(
        {keys.PIXELS: {"agentview": px, "wrist": px}, keys.ACTION: torch.zeros(2, 4, 28)}, batch_size=[2, 4]
    )
    with pytest.raises(ValueError, match="image_size=32"):
        wm(td)
