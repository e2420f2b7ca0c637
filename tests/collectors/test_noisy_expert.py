"""The DART-style noisy-expert option of the demonstration collector (off by default)."""

import pytest
import torch

from tclewm_rl import keys as K
from tclewm_rl.collectors import CollectConfig, collect_demonstrations
from tclewm_rl.collectors.demos import ActionNoise, make_expert_policy

SUITE, TASK = "smoke", "pick_place_bowl"


def test_action_noise_moves_the_motion_dims_only_and_is_seeded():
    a = torch.zeros(50, 7)
    a[:, 6] = 1.0
    out = ActionNoise(0.3, seed=1)(a)
    assert torch.equal(out[:, 6], a[:, 6])
    assert 0.2 < float(out[:, :6].std()) < 0.4 and bool((out.abs() <= 1).all())
    assert torch.equal(ActionNoise(0.3, seed=1)(a), out)
    assert not torch.equal(ActionNoise(0.3, seed=2)(a), out)


def test_off_by_default_the_expert_is_unchanged():
    assert CollectConfig().action_noise == 0.0
    assert make_expert_policy(SUITE, TASK, 0).__class__.__name__ == "TensorDictModule"  # no noise stage
    with pytest.raises(ValueError, match="action_noise"):
        CollectConfig(action_noise=-0.1)


def test_noisy_collection_records_the_noise_and_executes_noisy_actions(tmp_path):
    # the scripted experts tolerate little noise (pick_place_bowl, 4 seeds: 4/4 at std 0, 3/4 at
    # 0.05, 1/4 at 0.1); failed episodes are dropped and counted, as for the clean expert
    kw = dict(suite=SUITE, tasks=[TASK], demos_per_task=1, image_size=64, progress=False, seed=3)
    clean = collect_demonstrations(CollectConfig(out=str(tmp_path / "clean"), **kw))
    noisy = collect_demonstrations(CollectConfig(out=str(tmp_path / "noisy"), action_noise=0.05, **kw))
    assert "action_noise" not in clean.manifest["collection"]["config"]
    assert noisy.manifest["collection"]["config"]["action_noise"] == 0.05
    assert noisy.num_episodes == 1 and noisy.manifest["status"] == "complete"
    a_clean, a_noisy = clean.episode(0)[K.ACTION], noisy.episode(0)[K.ACTION]
    # the same seeds: the first step's expert action is the same, the executed one is perturbed
    assert not torch.allclose(a_clean[0, :6], a_noisy[0, :6])
    assert torch.equal(a_clean[0, 6], a_noisy[0, 6])
