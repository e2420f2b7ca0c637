import pytest
import torch

from tclewm_rl.modules import Attention, ViT


def _vit(**kw):
    torch.manual_seed(0)
    args = dict(image_size=16, patch_size=4, width=32, depth=2, heads=4)
    args.update(kw)
    return ViT(**args)


@pytest.mark.parametrize("batch", [(), (3,), (2, 3), (2, 3, 2)])
def test_token_shapes_across_leading_dims(batch):
    vit = _vit()
    x = torch.randn(*batch, 3, 16, 16)
    assert vit(x).shape == (*batch, 1 + 16, 32)


def test_leading_dims_do_not_change_values():
    vit = _vit().eval()
    x = torch.randn(2, 3, 3, 16, 16)
    torch.testing.assert_close(vit(x), vit(x.flatten(0, 1)).view(2, 3, 17, 32))


def test_patchify_matches_conv2d_patch_embedding():
    vit = _vit()
    x = torch.randn(2, 3, 16, 16)
    w = vit.patch_embed.weight.view(32, 3, 4, 4)  # Linear over (C, p, p) == Conv2d kernel
    conv = torch.nn.functional.conv2d(x, w, vit.patch_embed.bias, stride=4)  # [2, 32, 4, 4]
    torch.testing.assert_close(vit.patch_embed(vit.patchify(x)), conv.flatten(2).transpose(1, 2))


def test_attention_maps_shape_rows_and_same_tokens():
    vit = _vit().eval()
    x = torch.randn(2, 5, 3, 16, 16)
    tokens, maps = vit(x, return_attention=True)
    assert len(maps) == 2
    for m in maps:
        assert m.shape == (2, 5, 4, 17, 17)
        assert (m >= 0).all()
        torch.testing.assert_close(m.sum(-1), torch.ones(2, 5, 4, 17))
    # the explicit (map) path and the default SDPA path compute the same tokens
    torch.testing.assert_close(tokens, vit(x), atol=1e-5, rtol=1e-5)


def test_causal_attention_ignores_future_tokens():
    torch.manual_seed(0)
    attn = Attention(16, heads=2, causal=True).eval()
    x = torch.randn(4, 6, 16)
    y = attn(x)
    x2 = x.clone()
    x2[:, 4:] += 10.0
    y2, probs = attn(x2, return_attention=True)
    torch.testing.assert_close(y2[:, :4], y[:, :4])
    assert not torch.allclose(y2[:, 4:], y[:, 4:])
    assert (probs.triu(1) == 0).all()


def test_bf16_cpu_path_matches_fp32():
    vit = _vit().eval()
    x = torch.randn(4, 3, 16, 16)
    ref = vit(x)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = vit(x)
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), ref, atol=0.1, rtol=0.05)


def test_bad_sizes_are_refused_with_the_reason():
    with pytest.raises(ValueError, match="not divisible by patch_size"):
        _vit(image_size=15)
    with pytest.raises(ValueError, match="divisible by heads"):
        _vit(heads=5)
    with pytest.raises(ValueError, match=r"expected images \[\*, 3, 16, 16\]"):
        _vit()(torch.randn(2, 3, 32, 32))
