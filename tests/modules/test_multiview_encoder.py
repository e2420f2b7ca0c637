import pytest
import torch

from tclewm_rl.modules import IMAGENET_MEAN, IMAGENET_STD, make_encoder


@pytest.fixture
def encoder(tiny_cfg):
    torch.manual_seed(0)
    return make_encoder(tiny_cfg.encoder)


def _views(*batch, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randint(0, 256, (*batch, 3, 16, 16), dtype=torch.uint8, generator=g) for _ in range(2)]


@pytest.mark.parametrize("batch", [(5,), (3, 4), (2, 3, 2)])
def test_shapes_across_batch_layouts(encoder, batch):
    z, cls, patches = encoder(*_views(*batch))
    assert z.shape == (*batch, 12)
    assert cls.shape == (*batch, 2, 24)
    assert patches.shape == (*batch, 2, 4, 24)
    assert encoder(*_views(*batch), return_tokens=False).shape == (*batch, 12)


def test_stacked_and_per_view_inputs_agree(encoder):
    encoder.eval()
    a, w = _views(3, 4)
    z1, cls1, p1 = encoder(a, w)
    z2, cls2, p2 = encoder(torch.stack([a, w], dim=-4))
    torch.testing.assert_close(z1, z2)
    torch.testing.assert_close(cls1, cls2)
    torch.testing.assert_close(p1, p2)


def test_weights_shared_across_views_swapping_views_swaps_cls(encoder):
    encoder.eval()
    a, w = _views(6)
    _, cls, patches = encoder(a, w)
    z_sw, cls_sw, patches_sw = encoder(w, a)
    torch.testing.assert_close(cls_sw, cls.flip(-2))
    torch.testing.assert_close(patches_sw, patches.flip(-3))
    # and the CLS halves are what the projector sees: the latent changes with the view order
    z, _, _ = encoder(a, w)
    assert not torch.allclose(z, z_sw)


def test_imagenet_normalisation_inside_and_float_input(encoder):
    encoder.eval()
    a, w = _views(2)
    x = encoder.normalize(a)
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    torch.testing.assert_close(x, (a.float() / 255 - mean) / std)
    torch.testing.assert_close(encoder(a, w)[0], encoder(a.float() / 255, w.float() / 255)[0])
    assert "pixel_mean" in encoder.state_dict() and "pixel_std" in encoder.state_dict()


def test_inputs_not_mutated(encoder):
    a, w = _views(2, 3)
    a0, w0 = a.clone(), w.clone()
    encoder(a, w)[0].sum().backward()
    assert torch.equal(a, a0) and torch.equal(w, w0)


def test_batchnorm_over_all_leading_dims_and_eval_is_per_sample(encoder):
    a, w = _views(3, 4)
    z = encoder(a, w)[0]  # train mode: BatchNorm pools the 12 rows of [3, 4]
    torch.testing.assert_close(z, encoder(a.flatten(0, 1), w.flatten(0, 1))[0].view(3, 4, -1))
    encoder.eval()
    torch.testing.assert_close(encoder(a, w)[0][0], encoder(a[:1], w[:1])[0][0])


def test_attention_maps_per_view(encoder):
    maps = encoder.attention_maps(*_views(2, 3))
    assert len(maps) == 2
    assert maps[0].shape == (2, 3, 2, 2, 5, 5)  # [B, T, V, heads, N, N]
    torch.testing.assert_close(maps[-1].sum(-1), torch.ones(2, 3, 2, 2, 5))


def test_wrong_view_count_is_refused(encoder):
    a, _ = _views(3)  # one view [3, 3, H, W] is not a stacked [*, V=2, 3, H, W] either
    with pytest.raises(ValueError, match="expected 2 view tensors"):
        encoder(a)
    with pytest.raises(ValueError, match="same shape"):
        encoder(a, a[:2])
    with pytest.raises(TypeError, match="uint8 or floating"):
        encoder(a.long(), a.long())
