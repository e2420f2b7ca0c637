"""Pieces every training loop here shares: precision, devices, distributed set-up, schedules,
RNG state for checkpoints (for bit-identical resume), loggers and the run directory. Checkpoint
files and the typed-config CLI live below the trainers (:mod:`tclewm_rl.checkpoints`,
:mod:`tclewm_rl.config`) and are re-exported here.

Kept free of any model or dataset so that world-model and BC training (and a user's own loop)
reuse them unchanged.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import random
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

# Moved below trainers (evaluation and analysis use them too); re-exported here for old imports.
from tclewm_rl.checkpoints import CHECKPOINT_NAME, load_checkpoint, save_checkpoint
from tclewm_rl.cli import setup_logging
from tclewm_rl.config import (
    config_field,
    config_from_args,
    config_parser,
    cpu_supports_bf16,  # noqa: F401  (re-exported)
    resolve_device,
)
from tclewm_rl.errors import TclewmError

log = logging.getLogger(__name__)

__all__ = [
    "NonFiniteLossError",
    "autocast",
    "cpu_supports_bf16",
    "resolve_device",
    "resolve_precision",
    "warmup_cosine",
    "save_checkpoint",
    "load_checkpoint",
    "rng_state",
    "set_rng_state",
    "seed_everything",
    "DistInfo",
    "finite_on_all_ranks",
    "init_distributed",
    "shutdown_distributed",
    "wrap_data_parallel",
    "make_logger",
    "config_parser",
    "config_from_args",
    "setup_logging",
    "CHECKPOINT_NAME",
    "SUMMARY_NAME",
    "config_field",
    "prepare_run_dir",
    "TrainConfig",
    "check_resume_config",
    "save_if_finite",
    "run_training_loop",
    "LoopResult",
]


# ----------------------------------------------------------------------------------------------
# Devices and precision
# ----------------------------------------------------------------------------------------------
def resolve_precision(precision: str, device: torch.device) -> str:
    """``"auto"`` → ``"bf16"`` on CUDA with bf16 support or on a CPU with AMX/AVX512-BF16, else
    ``"fp32"``. Explicit ``"fp32"``/``"bf16"`` are returned as given (bf16 on an unsupported CUDA
    device is refused).

    Examples:
        >>> resolve_precision("fp32", torch.device("cpu"))
        'fp32'
    """
    if precision not in ("auto", "fp32", "bf16"):
        raise ValueError(f"{precision=} must be one of 'auto', 'fp32', 'bf16'")
    if device.type == "cuda":
        ok = torch.cuda.is_bf16_supported()
    else:
        ok = cpu_supports_bf16()
    if precision == "auto":
        return "bf16" if ok else "fp32"
    if precision == "bf16" and device.type == "cuda" and not ok:
        raise ValueError(f"{precision=} but {device} has no bf16 support; use --precision fp32")
    return precision


def autocast(device: torch.device, precision: str):
    """Context manager: bf16 autocast on ``device`` when ``precision == "bf16"``, else a no-op.

    Parameters stay fp32 (mixed precision); losses should be computed in fp32.
    """
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


# ----------------------------------------------------------------------------------------------
# Schedules
# ----------------------------------------------------------------------------------------------
def warmup_cosine(total_steps: int, warmup_frac: float = 0.01, min_ratio: float = 0.0):
    """LR multiplier: linear warm-up over ``warmup_frac`` of the steps, then cosine decay to
    ``min_ratio``. Use with ``torch.optim.lr_scheduler.LambdaLR``.

    Examples:
        >>> f = warmup_cosine(100, 0.1)
        >>> round(f(0), 2), round(f(10), 2), round(f(100), 2)
        (0.1, 1.0, 0.0)
    """
    if total_steps < 1:
        raise ValueError(f"{total_steps=} must be >= 1")
    if not 0.0 <= warmup_frac < 1.0:
        raise ValueError(f"{warmup_frac=} must be in [0, 1)")
    warmup = max(1, int(round(warmup_frac * total_steps)))

    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = min(1.0, (step - warmup) / max(1, total_steps - warmup))
        return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))

    return f


# ----------------------------------------------------------------------------------------------
# Reproducibility and checkpoints
# ----------------------------------------------------------------------------------------------
class NonFiniteLossError(TclewmError, RuntimeError):
    """Raised when a loss turns NaN/inf; training stops and no checkpoint is written."""


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rng_state() -> dict[str, Any]:
    """All global RNG states (python, numpy, torch CPU and CUDA) for a checkpoint, as tensors and
    plain Python values (so that the checkpoint loads with ``weights_only=True``)."""
    version, internal, gauss_next = random.getstate()
    np_state = np.random.get_state(legacy=False)  # {"bit_generator", "state": {"key", "pos"}, ...}
    state = {
        "python": {"version": version, "state": list(internal), "gauss_next": gauss_next},
        "numpy": {
            "bit_generator": np_state["bit_generator"],
            "key": torch.from_numpy(np_state["state"]["key"].astype(np.int64)),
            "pos": int(np_state["state"]["pos"]),
            "has_gauss": int(np_state["has_gauss"]),
            "gauss": float(np_state["gauss"]),
        },
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore the RNG states of :func:`rng_state`."""
    py = state["python"]
    random.setstate((py["version"], tuple(py["state"]), py["gauss_next"]))
    n = state["numpy"]
    np.random.set_state(
        {
            "bit_generator": n["bit_generator"],
            "state": {"key": n["key"].numpy().astype(np.uint32), "pos": n["pos"]},
            "has_gauss": n["has_gauss"],
            "gauss": n["gauss"],
        }
    )
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# ----------------------------------------------------------------------------------------------
# Distributed
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed(device: torch.device) -> DistInfo:
    """Initialise ``torch.distributed`` from torchrun's environment (``RANK``, ``WORLD_SIZE``,
    ``LOCAL_RANK``); gloo on CPU, NCCL on CUDA. Without those variables: single process."""
    import torch.distributed as dist

    if "WORLD_SIZE" not in os.environ or int(os.environ["WORLD_SIZE"]) <= 1:
        return DistInfo()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    info = DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)))
    log.info("distributed: rank %d/%d (local %d)", info.rank, info.world_size, info.local_rank)
    return info


def finite_on_all_ranks(x: torch.Tensor, dist_info: DistInfo) -> bool:
    """Whether ``x`` is finite on every rank (one all-reduce under torchrun; local otherwise).

    A rank that stops alone on a non-finite loss would leave the others waiting forever in the
    backward's gradient all-reduce; deciding together makes every rank raise at the same step.
    """
    finite = bool(torch.isfinite(x).all())
    if not dist_info.enabled:
        return finite
    import torch.distributed as dist

    flag = torch.tensor([1.0 if finite else 0.0], device=x.device)
    dist.all_reduce(flag, op=dist.ReduceOp.MIN)
    return bool(flag.item() > 0)


def wrap_data_parallel(model: torch.nn.Module, device: torch.device):
    """``DistributedDataParallel(model)`` whose BatchNorms pool their batch statistics over ranks.

    DDP alone averages gradients, which makes a step equal the single-process step on the
    concatenated batch only for per-sample losses with equal per-rank batch sizes. BatchNorm in
    training mode is not per-sample: it would normalise each rank's shard by its own statistics.
    So every ``BatchNorm1d`` of ``model`` is first swapped, in place, for
    :class:`~tclewm_rl.modules.sync_batchnorm.GlobalBatchNorm1d` (global mean/variance through an
    autograd-aware all-reduce; works under gloo on CPU, where ``torch.nn.SyncBatchNorm`` refuses
    CPU tensors). Parameters and state-dict keys are unchanged. Dropout masks stay per rank.
    """
    from torch.nn.parallel import DistributedDataParallel

    from tclewm_rl.modules.sync_batchnorm import convert_sync_batchnorm

    model = convert_sync_batchnorm(model)
    return DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)


def shutdown_distributed() -> None:
    """Tear down ``torch.distributed`` at the end of a run, without gloo's teardown deadlock.

    Call it after the last reference to the ``DistributedDataParallel`` model is gone (``del`` the
    trainer that holds it first). The order matters: DDP's ``Reducer`` holds a reference to the
    process group, and when that is the *last* reference, ``~ProcessGroupGloo`` joins its worker
    threads inside the Reducer's deallocation with the GIL held, while a worker thread may still
    be freeing a finished collective whose tensors need the GIL: a deadlock (seen here in about 1
    of 30 two-rank runs, always after training had finished). Freed while the group is still
    registered, the Reducer drops just one reference; the last one then goes in
    ``destroy_process_group``, whose destructor releases the GIL.

    Examples:
        >>> shutdown_distributed()  # not distributed: nothing to do
    """
    import gc

    import torch.distributed as dist

    gc.collect()  # a reference cycle may still hold the DDP model
    if dist.is_available() and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


# ----------------------------------------------------------------------------------------------
# Logging
# ----------------------------------------------------------------------------------------------
def make_logger(kind: str, out_dir: str | os.PathLike, exp_name: str, state_dict=None):
    """A TorchRL logger (``csv`` default, ``tensorboard`` optional, ``none`` for no logger)."""
    from torchrl.record.loggers import get_logger

    if kind in ("none", "", None):
        return None
    if kind not in ("csv", "tensorboard", "wandb", "mlflow"):
        raise ValueError(f"logger {kind=} is not supported; use 'csv', 'tensorboard' or 'none'")
    kwargs = {}
    if kind == "tensorboard":
        try:
            import tensorboard  # noqa: F401
        except ImportError as e:
            raise ImportError("--logger tensorboard needs: pip install 'tclewm-rl[tensorboard]'") from e
    return get_logger(
        kind, logger_name=str(out_dir), experiment_name=exp_name, state_dict=state_dict, **kwargs
    )


# ----------------------------------------------------------------------------------------------
# Typed config <-> CLI
# ----------------------------------------------------------------------------------------------
SUMMARY_NAME = "summary.json"


class TrainConfig:
    """What the training configs share (mixed into ``TrainWMConfig`` and ``TrainBCConfig``).

    A subclass is a dataclass with the fields ``preset``, ``lr``, ``resume`` and ``overwrite``,
    names its presets in ``PRESETS`` and calls :meth:`_check` from its ``__post_init__``.
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {}

    @classmethod
    def from_preset(cls, preset: str = "cpu", **overrides):
        """The preset's training defaults, then ``overrides``."""
        if preset not in cls.PRESETS:
            raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(cls.PRESETS)}")
        return cls(preset=preset, **{**cls.PRESETS[preset], **overrides})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def _check(self, *, at_least_1: Sequence[str] = (), at_least_0: Sequence[str] = ()) -> None:
        """The preset exists, the named fields are >= 1 / >= 0, lr > 0, not both resume and overwrite."""
        if self.preset not in self.PRESETS:
            raise ValueError(f"preset={self.preset!r} must be one of {sorted(self.PRESETS)}")
        for bound, names in ((1, at_least_1), (0, at_least_0)):
            for name in names:
                if getattr(self, name) < bound:
                    raise ValueError(f"{name}={getattr(self, name)} must be >= {bound}")
        if not self.lr > 0:
            raise ValueError(f"lr={self.lr} must be > 0")
        if self.resume and self.overwrite:
            raise ValueError("resume=True and overwrite=True contradict each other; pick one")


def prepare_run_dir(out: str | os.PathLike, *, resume: bool, overwrite: bool) -> Path:
    """Create the run directory ``out``; refuse to silently replace a run or resume a missing one."""
    out = Path(out)
    ckpt = out / CHECKPOINT_NAME
    if resume:
        if not ckpt.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt}; start a new run without --resume")
    elif ckpt.exists() and not overwrite:
        raise FileExistsError(
            f"{out} already holds a run ({ckpt.name}); pass --resume to continue it or --overwrite to "
            "replace it"
        )
    out.mkdir(parents=True, exist_ok=True)
    return out


# ----------------------------------------------------------------------------------------------
# The loop both trainers run
# ----------------------------------------------------------------------------------------------
def check_resume_config(saved: TrainConfig, cfg: TrainConfig, fields: Sequence[str]) -> None:
    """Refuse ``--resume`` where a field that shapes the run differs from the checkpoint's."""
    changed = {k: (getattr(saved, k), getattr(cfg, k)) for k in fields}
    changed = {k: v for k, v in changed.items() if v[0] != v[1]}
    if changed:
        raise ValueError(f"--resume with a different config than the checkpoint's: {changed} (saved, given)")


def save_if_finite(path: Path, module: torch.nn.Module, step: int, state: dict[str, Any]) -> None:
    """Write ``state`` to ``path`` unless a parameter of ``module`` is NaN / inf (then raise, so that a
    diverged run never replaces its last good checkpoint)."""
    for name, p in module.named_parameters():
        if not torch.isfinite(p).all():
            raise NonFiniteLossError(f"parameter {name} is not finite at step {step}; checkpoint not written")
    save_checkpoint(path, state)


@dataclasses.dataclass
class LoopResult:
    """What :func:`run_training_loop` measured: the last step's outputs, the wall time of this session
    and the steady rate (the first step of a session pays compilation / warm-up, so it is left out)."""

    last: Any
    wall_s: float
    steady_steps_per_s: float | None


def run_training_loop(
    trainer,
    cfg,
    *,
    sample,
    update,
    ckpt_path: Path,
    desc: str,
    postfix,
    is_main: bool = True,
) -> LoopResult:
    """Step ``trainer`` from its current step to ``cfg.steps`` (or ``cfg.stop_after`` more), logging every
    ``cfg.log_every``, validating every ``cfg.val_every`` and checkpointing every ``cfg.ckpt_every`` and
    at the last step; the loop of world-model and BC training alike.

    ``sample()`` returns a batch and ``update(batch, log_now)`` runs one step and returns its outputs
    (``log_now``: this step's outputs will be logged). ``postfix(outputs)`` gives the progress bar's
    fields. Only the main rank (``is_main``) logs, shows progress and writes checkpoints; every rank
    validates (validation may be collective).
    """
    from tclewm_rl.progress import progress_bar
    from tclewm_rl.threads import ThreadGovernor

    t0 = time.perf_counter()
    bar = progress_bar(
        total=cfg.steps, initial=trainer.step, disable=not (cfg.progress and is_main), desc=desc, unit="step"
    )
    last = None
    sample_s = step_s = 0.0
    stop_at = cfg.steps if cfg.stop_after <= 0 else min(cfg.steps, trainer.step + cfg.stop_after)
    steady_s, steady_n = 0.0, 0
    governor = ThreadGovernor.for_run(cfg.threads)  # threads follow the free cores (tclewm_rl.threads)
    logger = trainer.logger if is_main else None
    while trainer.step < stop_at:
        governor.poll()
        nxt = trainer.step + 1
        log_now = nxt % cfg.log_every == 0 or nxt in (cfg.steps, stop_at)
        ts = time.perf_counter()
        batch = sample()
        tu = time.perf_counter()
        first = trainer.warmup_s is None
        last = update(batch, log_now)
        te = time.perf_counter()
        sample_s += tu - ts
        step_s += te - tu
        if not first:
            steady_s, steady_n = steady_s + te - tu, steady_n + 1
        step = trainer.step
        if is_main and (step % cfg.log_every == 0 or step == cfg.steps):
            if logger is not None:
                for k, v in last.items():
                    logger.log_scalar(f"train/{k}", float(v), step=step)
                logger.log_scalar("train/lr", trainer.scheduler.get_last_lr()[0], step=step)
                logger.log_scalar("time/sample_s", sample_s / cfg.log_every, step=step)
                logger.log_scalar("time/update_s", step_s / cfg.log_every, step=step)
            bar.set_postfix(**postfix(last))
            sample_s = step_s = 0.0
        if cfg.val_every and step % cfg.val_every == 0 and step < cfg.steps:
            val = trainer.validate()
            if logger is not None:
                for k, v in val.items():
                    logger.log_scalar(f"val/{k}", v, step=step)
        if is_main and (step % cfg.ckpt_every == 0 or step == stop_at):
            trainer.save(ckpt_path)
        bar.update(1)
    bar.close()
    return LoopResult(last, time.perf_counter() - t0, steady_n / steady_s if steady_s > 0 else None)
