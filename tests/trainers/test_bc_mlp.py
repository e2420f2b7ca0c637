"""``--head mlp``: CortexBench's MLP head in the BC trainer, on the synthetic dataset and 2-step world
model of test_bc.py: training, the stacked-frame samples, the checkpoint's record, and the rebuilt
rollout policy (frame history through the frozen encoder) agreeing with the trained one."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from test_bc import make_dataset, make_wm

from tclewm_rl import keys
from tclewm_rl.checkpoints import load_bc_policy
from tclewm_rl.data import DemoDataset
from tclewm_rl.modules.mlp_policy import FRAME_EMBEDDINGS, MLPBCPolicy
from tclewm_rl.modules.policy import ActionChunkExecutor
from tclewm_rl.trainers.bc import BCTrainer, TrainBCConfig, train_bc


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("bc_mlp")
    data = make_dataset(root / "data")
    return {"root": root, "data": data, "wm": make_wm(data, root / "wm")}


def _cfg(setup, out, **kw) -> TrainBCConfig:
    base = dict(wm_checkpoint=str(setup["wm"]), data=str(setup["data"]), out=str(out), steps=6, batch_size=8,
                log_every=1, val_every=3, val_batches=1, ckpt_every=3, progress=False, precision="fp32",
                cache_dir=str(setup["root"] / "cache"), eval_rollouts=0, head="mlp")  # fmt: skip
    return TrainBCConfig.from_preset("cpu", **{**base, **kw})


def test_mlp_samples_stack_the_last_three_frames(setup, tmp_path):
    trainer = BCTrainer(_cfg(setup, tmp_path / "run"), DemoDataset.open(setup["data"]))
    assert isinstance(trainer.policy, MLPBCPolicy) and trainer.policy.frames == 3
    data = trainer.data
    ds = DemoDataset.open(setup["data"])
    start = int(ds.episode_offsets[1])
    batch = data.get(torch.tensor([start, start + 1, start + 5]))
    emb = batch[FRAME_EMBEDDINGS]  # [3, K=3, D]
    assert emb.shape[:2] == (3, 3)
    torch.testing.assert_close(emb[0], data.inputs[start].expand(3, -1))  # first frame fills the history
    torch.testing.assert_close(emb[1], data.inputs[[start, start, start + 1]])
    torch.testing.assert_close(emb[2], data.inputs[[start + 3, start + 4, start + 5]])
    assert batch[keys.ACTION].shape == (3, 7) and batch[keys.ACTION_CHUNK].shape == (3, 1, 7)
    # in_dim = 3 frames x (2 views x CLS width) + the dataset's proprio (ee_pos: 3)
    assert trainer.policy.head.in_dim == 3 * data.inputs.shape[-1] + 3


def test_mlp_trains_records_its_head_and_reloads_for_rollouts(setup, tmp_path):
    summary = train_bc(_cfg(setup, tmp_path / "run"))
    assert summary["steps"] == 6 and "action_mse" in summary["final_val"]
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert state["policy"]["head_kind"] == "mlp" and state["train_config"]["head"] == "mlp"
    assert state["policy"]["hparams"]["hidden"] == [256, 256, 256]
    policy, meta = load_bc_policy(tmp_path / "run")
    assert policy.horizon == 1 and meta["env"]["action_dim"] == 7
    # the rebuilt policy, fed one frame per step, acts as the trained one on the stacked embeddings
    trainer = BCTrainer(_cfg(setup, tmp_path / "again", resume=False), DemoDataset.open(setup["data"]))
    trainer.policy.head.load_state_dict(state["policy"]["head"])
    ds = DemoDataset.open(setup["data"])
    ep, start = ds.episode(2), int(ds.episode_offsets[2])
    actor = ActionChunkExecutor(policy)
    for t in range(5):
        obs = TensorDict(
            {keys.PIXELS: ep[keys.PIXELS][t : t + 1].to_dict(), keys.EE_POS: ep[keys.EE_POS][t : t + 1],
             keys.IS_INIT: torch.tensor([[t == 0]])}, [1],
        )  # fmt: skip
        rolled = actor(obs)[keys.ACTION]
        trained = trainer.policy(trainer.data.get(torch.tensor([start + t])))[keys.ACTION]
        torch.testing.assert_close(rolled, trained, atol=1e-4, rtol=1e-4)
    # evaluation's actor (chunk executor + per-rollout seeding) takes the MLP checkpoint too
    from tclewm_rl.collectors.evaluate import EVAL_SLOT, make_bc_actor

    eval_actor = make_bc_actor(str(tmp_path / "run"))
    obs = TensorDict(
        {keys.PIXELS: ep[keys.PIXELS][:1].to_dict(), keys.EE_POS: ep[keys.EE_POS][:1],
         keys.IS_INIT: torch.tensor([[True]]), EVAL_SLOT: torch.zeros(1, dtype=torch.long)}, [1],
    )  # fmt: skip
    assert eval_actor(obs)[keys.ACTION].shape == (1, 7)


def test_dit_stays_the_default_and_mlp_refuses_the_oracle(setup, tmp_path):
    assert TrainBCConfig(wm_checkpoint="w").head == "dit"
    with pytest.raises(ValueError, match="head='mlp'"):
        TrainBCConfig(head="mlp", encoder="oracle", data="d")
    with pytest.raises(ValueError, match="head="):
        TrainBCConfig(head="transformer", wm_checkpoint="w")
