import dataclasses

import pytest

from tclewm_rl.modules import (
    PRESETS,
    EncoderConfig,
    PredictorConfig,
    WorldModelConfig,
    get_preset,
    make_world_model,
    parameter_count,
)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_build_and_roundtrip(name):
    cfg = get_preset(name)
    assert WorldModelConfig(**cfg.to_dict()) == cfg
    assert get_preset(name) is not get_preset(name)  # fresh copies, safe to edit
    wm = make_world_model(cfg)
    assert parameter_count(wm) > 0


def test_paper_preset_is_lewm_vit_tiny():
    cfg = get_preset("paper")
    e, p = cfg.encoder, cfg.predictor
    assert (e.width, e.depth, e.heads, e.latent_dim, e.proj_hidden) == (192, 12, 3, 192, 2048)
    assert (p.depth, p.heads, p.dim_head, p.mlp_dim, p.dropout, p.history) == (6, 16, 64, 2048, 0.1, 3)
    vit = make_world_model(cfg)["encoder"].module.vit
    # ViT-Tiny: ~5.5 M parameters (12 blocks x 12·192² weights, plus embeddings)
    assert 5.3e6 < parameter_count(vit) < 5.9e6


def test_cpu_is_the_small_default():
    cpu, paper = get_preset("cpu"), get_preset("paper")
    assert cpu.encoder.image_size == 64 and cpu.encoder.views == ("agentview", "wrist")
    assert parameter_count(make_world_model(cpu)) < parameter_count(make_world_model(paper)) / 5


@pytest.mark.parametrize(
    ("factory", "kwargs", "match"),
    [
        (EncoderConfig, {"image_size": 64, "patch_size": 14}, "image_size=64 is not divisible by"),
        (EncoderConfig, {"width": 100, "heads": 3}, "width=100 must be divisible by heads=3"),
        (EncoderConfig, {"depth": 0}, "depth=0 must be a positive int"),
        (EncoderConfig, {"views": ("agentview", "agentview")}, "distinct"),
        (PredictorConfig, {"dropout": 1.5}, "dropout=1.5"),
        (PredictorConfig, {"action_dim": 30}, "action_dim=30 must be a multiple of 7"),
        (PredictorConfig, {"history": 0}, "history=0"),
    ],
)
def test_validation_messages_show_the_value(factory, kwargs, match):
    with pytest.raises(ValueError, match=match):
        factory(**kwargs)


def test_unknown_preset_lists_choices():
    with pytest.raises(ValueError, match=r"choose one of \['cpu', 'paper'\]"):
        get_preset("huge")


def test_replace_revalidates():
    with pytest.raises(ValueError, match="patch_size=7"):
        dataclasses.replace(get_preset("cpu").encoder, patch_size=7)
    assert get_preset("cpu").predictor.frame_skip == 4
