"""Distributed SIGReg on 2 CPU processes (gloo): value and gradients equal the single-process ones.

Each worker builds the same global batch, keeps its own shard, and compares what the distributed
loss gives with the single-process formula evaluated on the whole batch (``all_reduce=False``).
"""

from __future__ import annotations

import os
import socket

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from tclewm_rl.losses import (
    LeWMLoss,
    SIGRegLoss,
    prediction_mse,
    sample_directions,
    sigreg_statistic,
    temporal_residual,
    window_mean,
)

WORLD = 2


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _close(a, b, what, rtol=1e-10, atol=1e-12):
    torch.testing.assert_close(a, b, rtol=rtol, atol=atol, msg=lambda m: f"{what}: {m}")


def _sigreg_part(rank: int) -> None:
    """Unequal shards (5 + 3 samples); rank 1 starts with another seed and adopts rank 0's."""
    g = torch.Generator().manual_seed(0)
    z_full = torch.randn(8, 4, 6, generator=g, dtype=torch.float64) * 1.3 + 0.2
    shard = slice(0, 5) if rank == 0 else slice(5, 8)
    for target in ("latent", "residual"):
        z = z_full[shard].clone().requires_grad_()
        loss = SIGRegLoss(target, num_directions=32, seed=123 if rank == 0 else 999)
        value = loss(latent=z)[0]
        value.backward()
        assert loss.seed == 123 and loss.step == 1

        ref_z = z_full.clone().requires_grad_()
        x = temporal_residual(ref_z, 4) if target == "residual" else ref_z
        a = sample_directions(6, 32, seed=123, step=0, dtype=torch.float64)
        ref = sigreg_statistic(x.transpose(0, 1), a, all_reduce=False)
        ref.backward()
        _close(value, ref, f"{target} value")
        # DDP convention: the local gradient is world_size x dL/dz_shard (DDP then averages).
        _close(z.grad / WORLD, ref_z.grad[shard], f"{target} input gradient")


class _WorldModel(nn.Module):
    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.encoder = nn.Linear(5, 6).double()
        self.predictor = nn.Linear(6, 6).double()

    def forward(self, obs):
        z = self.encoder(obs)
        return z, self.predictor(z)


def _ddp_part(rank: int) -> None:
    """DDP-wrapped encoder + predictor, LeWMLoss (pred + 0.09 SIGReg): parameter gradients."""
    g = torch.Generator().manual_seed(1)
    obs_full = torch.randn(8, 4, 5, generator=g, dtype=torch.float64)
    shard = slice(4 * rank, 4 * rank + 4)
    for method in ("raw", "tc"):
        model = _WorldModel()
        ddp = DistributedDataParallel(model)
        loss_fn = LeWMLoss(method=method, num_directions=16, seed=5)
        z, z_hat = ddp(obs_full[shard])
        out = loss_fn(latent=z, pred_latent=z_hat)
        out = dict(zip(loss_fn.out_keys, out))
        (out["loss_pred"] + out["loss_sigreg"]).backward()

        ref_model = _WorldModel()
        z_r, z_hat_r = ref_model(obs_full)
        a = sample_directions(6, 16, seed=5, step=0, dtype=torch.float64)
        r = temporal_residual(z_r, 4)
        ep_z = sigreg_statistic(z_r.transpose(0, 1), a, all_reduce=False)
        ep_r = sigreg_statistic(r.transpose(0, 1), a, all_reduce=False)
        target = ep_r if method == "tc" else ep_z
        ref_loss = prediction_mse(z_hat_r, z_r) + 0.09 * target
        ref_loss.backward()

        _close(out["loss_sigreg"], 0.09 * target, f"{method} loss_sigreg")
        for (name, p), p_ref in zip(model.named_parameters(), ref_model.parameters()):
            _close(p.grad, p_ref.grad, f"{method} grad of {name}")
        # diagnostics are global too
        zd = z_r.detach()
        _close(out["ep_latent"], ep_z.detach().float(), "ep_latent", rtol=1e-6, atol=1e-7)
        _close(out["ep_residual"], ep_r.detach().float(), "ep_residual", rtol=1e-6, atol=1e-7)
        var_p = window_mean(zd, 4).reshape(-1, 6).var(0, unbiased=False).mean().float()
        _close(out["var_persistent"], var_p, "var_persistent", rtol=1e-5, atol=1e-7)


def _td_world_model() -> TensorDictSequential:
    torch.manual_seed(0)
    enc = TensorDictModule(nn.Linear(5, 6).double(), in_keys=["observation"], out_keys=["latent"])
    pred = TensorDictModule(nn.Linear(6, 6).double(), in_keys=["latent"], out_keys=["pred_latent"])
    return TensorDictSequential(enc, pred)


def _world_model_mode_part(rank: int) -> None:
    """LeWMLoss(DDP(TensorDictSequential)) on [B, T] tensordicts: parameter gradients."""
    g = torch.Generator().manual_seed(2)
    obs_full = torch.randn(8, 4, 5, generator=g, dtype=torch.float64)
    wm = _td_world_model()
    loss_fn = LeWMLoss(DistributedDataParallel(wm), method="tc", num_directions=16, seed=3)
    batch = TensorDict(observation=obs_full[4 * rank : 4 * rank + 4], batch_size=[4, 4])
    out = loss_fn(batch)
    (out["loss_pred"] + out["loss_sigreg"]).backward()

    ref_wm = _td_world_model()
    td = ref_wm(TensorDict(observation=obs_full, batch_size=[8, 4]))
    a = sample_directions(6, 16, seed=3, step=0, dtype=torch.float64)
    r = temporal_residual(td["latent"], 4)
    ref = prediction_mse(td["pred_latent"], td["latent"]) + 0.09 * sigreg_statistic(
        r.transpose(0, 1), a, all_reduce=False
    )
    ref.backward()
    _close(
        out["loss_sigreg"].detach(),
        0.09 * sigreg_statistic(r.detach().transpose(0, 1), a, all_reduce=False),
        "tc",
    )
    for (name, p), p_ref in zip(wm.named_parameters(), ref_wm.parameters()):
        _close(p.grad, p_ref.grad, f"world-model mode grad of {name}")


def _worker(rank: int, port: int) -> None:
    os.environ["MASTER_ADDR"] = "127.0.0.1"
    os.environ["MASTER_PORT"] = str(port)
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=WORLD)
    try:
        _sigreg_part(rank)
        _ddp_part(rank)
        _world_model_mode_part(rank)
    finally:
        dist.destroy_process_group()


def test_two_process_gloo_matches_single_process_on_the_concatenated_batch():
    # Any assertion failing in a worker is re-raised here (ProcessRaisedException). "fork" spares
    # each worker the ~10 s re-import of torch + torchrl that "spawn" costs on this 2-core machine;
    # torch resets its intra-op thread pool after fork and the workers use one thread.
    mp.start_processes(_worker, args=(_free_port(),), nprocs=WORLD, join=True, start_method="fork")
