"""A 2-rank DDP step on the real world model equals one process on the concatenated batch.

Two gloo ranks (forked), the real ``make_world_model`` network (tiny sizes, dropout 0 so that the
comparison is exact: dropout masks are per rank by design) wrapped by the trainer's
``wrap_data_parallel``, the real ``LeWMLoss`` (Raw and TC). Each rank also computes the
single-process reference on the whole batch (a one-rank process group, so SIGReg does not
all-reduce) and checks: the loss (DDP's mean of the per-rank prediction MSE + the global SIGReg),
the gradient of every parameter (after DDP's averaging) and the BatchNorm running statistics.
A control with plain DDP (per-rank BatchNorm, what the trainer did before) must differ, so the
comparison is sensitive to exactly what the fix changes.
"""

from __future__ import annotations

import os
import socket

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from tensordict import TensorDict
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from tclewm_rl import keys
from tclewm_rl.losses import LeWMLoss
from tclewm_rl.modules import EncoderConfig, PredictorConfig, WorldModelConfig, make_world_model
from tclewm_rl.modules.sync_batchnorm import GlobalBatchNorm1d, check_against_batchnorm
from tclewm_rl.trainers.common import shutdown_distributed, wrap_data_parallel

WORLD, B, T = 2, 8, 4
CFG = WorldModelConfig(
    EncoderConfig(image_size=16, patch_size=8, width=24, depth=1, heads=2, latent_dim=12, proj_hidden=32),
    PredictorConfig(depth=1, heads=2, dim_head=8, mlp_dim=32, proj_hidden=32, dropout=0.0),
)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _model() -> nn.Module:
    torch.manual_seed(0)  # the same initial weights on every rank and for the reference
    return make_world_model(CFG).train()


def _batch() -> TensorDict:
    """The global [B, T] batch; every rank builds it and keeps its shard."""
    g = torch.Generator().manual_seed(1)
    shape = (B, T, 3, 16, 16)
    pixels = {v: torch.randint(0, 256, shape, dtype=torch.uint8, generator=g) for v in CFG.encoder.views}
    action = torch.randn(B, T, CFG.predictor.action_dim, generator=g)
    return TensorDict({keys.PIXELS: pixels, keys.ACTION: action}, batch_size=[B, T])


def _loss(model, method, group=None) -> LeWMLoss:
    return LeWMLoss(model, method=method, num_directions=64, seed=11, group=group)


def _step(loss_fn, batch) -> torch.Tensor:
    out = loss_fn(batch)
    (out["loss_pred"] + out["loss_sigreg"]).backward()
    return out["loss_pred"].detach(), out["loss_sigreg"].detach()


def _bn_stats(model) -> dict[str, torch.Tensor]:
    return {k: v for k, v in model.state_dict().items() if "running_" in k or "num_batches" in k}


def _grad_error(model, ref) -> float:
    """Largest |grad - ref grad| over all parameters, relative to the largest |ref grad|."""
    pairs = [(p.grad, q.grad) for p, q in zip(model.parameters(), ref.parameters())]
    return max(float((g - h).abs().max()) for g, h in pairs) / max(float(h.abs().max()) for _, h in pairs)


def _check(method: str, rank: int, solo) -> None:
    full = _batch()
    shard = full[rank * B // WORLD : (rank + 1) * B // WORLD]

    # the reference: one process, the concatenated batch, plain BatchNorm1d
    ref = _model()
    ref_pred, ref_sig = _step(_loss(ref, method, group=solo), full)

    model = _model()
    ddp = wrap_data_parallel(model, torch.device("cpu"))
    assert sum(isinstance(m, GlobalBatchNorm1d) for m in model.modules()) == 2  # both projectors
    pred, sig = _step(_loss(ddp, method), shard)
    mean_pred = pred.clone()
    dist.all_reduce(mean_pred)  # DDP optimises the mean over ranks of the per-rank MSE
    mean_pred /= WORLD
    tol = dict(rtol=1e-4, atol=1e-6)  # fp32 (the model casts to it); sums in another order
    torch.testing.assert_close(mean_pred, ref_pred, **tol, msg=lambda m: f"{method} loss_pred: {m}")
    torch.testing.assert_close(sig, ref_sig, **tol, msg=lambda m: f"{method} loss_sigreg: {m}")
    # Tolerance relative to the largest gradient entry of the model: some gradients are
    # exactly 0 in exact arithmetic (a bias just before a BatchNorm) and hold fp32 noise.
    # Merely permuting the batch in one process moves gradients by ~2e-5 of that scale;
    # per-rank BatchNorm moves them by ~0.4.
    ref_params = dict(ref.named_parameters())
    scale = max(float(q.grad.abs().max()) for q in ref_params.values())
    for name, p in model.named_parameters():
        torch.testing.assert_close(
            p.grad, ref_params[name].grad, rtol=1e-4, atol=1e-4 * scale,
            msg=lambda m, n=name: f"{method} grad of {n}: {m}",
        )  # fmt: skip
    ref_stats = _bn_stats(ref)
    for name, buf in _bn_stats(model).items():
        torch.testing.assert_close(
            buf, ref_stats[name], **tol, msg=lambda m, n=name: f"{method} BatchNorm {n}: {m}"
        )

    # control: per-rank BatchNorm (plain DDP) is measurably different
    plain = _model()
    _step(_loss(DistributedDataParallel(plain), method), shard)
    err = _grad_error(plain, ref)
    assert err > 1e-2, f"{method}: per-rank BatchNorm changed the gradients by only {err:.1e}"


def _worker(rank: int, port: int) -> None:
    os.environ["MASTER_ADDR"], os.environ["MASTER_PORT"] = "127.0.0.1", str(port)
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=WORLD)
    check_against_batchnorm(rank, WORLD)  # unequal shards (5 + 3 rows), float64
    solo = [dist.new_group([r]) for r in range(WORLD)][rank]  # for the single-process reference
    for method in ("raw", "tc"):
        _check(method, rank, solo)  # returns with its DDP models freed
    del solo
    shutdown_distributed()  # gloo's teardown deadlock otherwise (see its docstring)


def test_two_rank_ddp_step_of_the_real_world_model_equals_the_concatenated_batch():
    # A worker's assertion is re-raised here (ProcessRaisedException). "fork" spares each worker
    # the re-import of torch + torchrl (see tests/losses/test_sigreg_distributed.py).
    mp.start_processes(_worker, args=(_free_port(),), nprocs=WORLD, join=True, start_method="fork")


def _nonfinite_worker(rank: int, port: int, data: str, out: str) -> None:
    """The real trainer under 2 ranks; rank 1's loss overflows. Both ranks must raise."""
    from tclewm_rl.data import DemoDataset
    from tclewm_rl.trainers.common import DistInfo, NonFiniteLossError
    from tclewm_rl.trainers.world_model import TrainWMConfig, WorldModelTrainer

    os.environ["MASTER_ADDR"], os.environ["MASTER_PORT"] = "127.0.0.1", str(port)
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=WORLD)
    cfg = TrainWMConfig.from_preset(
        "cpu", data=data, out=out, batch_size=4, num_directions=32, steps=2, threads=1, progress=False,
        collect_if_missing=False, precision="fp32",
    )  # fmt: skip
    trainer = WorldModelTrainer(cfg, DemoDataset.open(data), dist=DistInfo(rank, WORLD))
    trainer.update(trainer.train_sampler.sample())  # a finite step first: both ranks train
    if rank == 1:  # an overflow local to rank 1 (a NaN in the data would reach rank 0 too,
        # through the BatchNorm statistics pooled over ranks)
        forward = trainer.loss.forward

        def overflowing(td):
            out = forward(td)
            return out.set("loss_pred", out["loss_pred"] * float("inf"))

        trainer.loss.forward = overflowing
    try:
        trainer.update(trainer.train_sampler.sample())
    except NonFiniteLossError as e:
        assert ("on rank 1" if rank == 1 else "on another rank") in str(e), str(e)
    else:
        raise AssertionError(f"rank {rank} went on past a non-finite loss")
    del trainer
    shutdown_distributed()


def test_a_non_finite_loss_on_one_rank_stops_every_rank(tmp_path, make_square_dataset):
    """Before the fix, rank 1 raised alone and rank 0 waited forever in the gradient all-reduce."""
    import time

    data = make_square_dataset(tmp_path / "data", episodes=4, length=20)
    ctx = mp.start_processes(
        _nonfinite_worker, args=(_free_port(), str(data), str(tmp_path / "run")), nprocs=WORLD, join=False,
        start_method="fork",
    )  # fmt: skip
    deadline = time.monotonic() + 180
    while not ctx.join(timeout=5):
        if time.monotonic() > deadline:
            for p in ctx.processes:
                p.kill()
            raise AssertionError("a rank hung after the other's non-finite loss")
