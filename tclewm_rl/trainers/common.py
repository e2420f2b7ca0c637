"""Pieces every training loop here shares: precision, devices, distributed set-up, schedules,
atomic checkpoints with RNG state (for bit-identical resume), loggers and a typed-config CLI.

Kept free of any model or dataset so that world-model and BC training (and a user's own loop)
reuse them unchanged.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import math
import os
import random
import sys
import tempfile
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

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
]


# ----------------------------------------------------------------------------------------------
# Devices and precision
# ----------------------------------------------------------------------------------------------
def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """``"auto"`` → CUDA when available (the local rank's GPU under torchrun), else CPU.

    Examples:
        >>> resolve_device("cpu")
        device(type='cpu')
    """
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        return torch.device("cpu")
    try:
        dev = torch.device(device)
    except RuntimeError as e:
        raise ValueError(f"{device=} is not a torch device; use 'auto', 'cpu' or 'cuda[:N]'") from e
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{device=} asked for CUDA but torch.cuda.is_available() is False; use 'cpu'")
    return dev


def cpu_supports_bf16() -> bool:
    """Whether this CPU has native bf16 matrix units (AMX-BF16 or AVX512-BF16).

    Without them, bf16 autocast on CPU is emulated and slower than fp32, so ``precision="auto"``
    only picks bf16 where these flags are present.
    """
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return any(f in flags for f in (" amx_bf16", " avx512_bf16"))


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
class NonFiniteLossError(RuntimeError):
    """Raised when a loss turns NaN/inf; training stops and no checkpoint is written."""


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rng_state() -> dict[str, Any]:
    """All global RNG states (python, numpy, torch CPU and CUDA) for a checkpoint."""
    state = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping[str, Any]) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: str | os.PathLike, state: Mapping[str, Any]) -> Path:
    """Write ``state`` with ``torch.save`` atomically: a temporary file in the same folder, fsync,
    then ``os.replace``. A kill at any moment leaves either the old checkpoint or the new one,
    never a truncated file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(dict(state), f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def load_checkpoint(path: str | os.PathLike, *, map_location="cpu") -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint`, with a clear error when it is missing
    or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist; check the path or train one first")
    try:
        # Our checkpoints hold configs, RNG states and numpy arrays, not only tensors.
        return torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # noqa: BLE001 - re-raised with context
        raise ValueError(
            f"checkpoint {str(path)!r} could not be read ({type(e).__name__}: {e}); it may be truncated "
            "or not a tclewm-rl checkpoint"
        ) from e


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
def _field_type(tp):
    """Map a dataclass annotation to (argparse type, nargs, choices)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union or (origin is not None and type(None) in args):
        non_none = [a for a in args if a is not type(None)]
        return _field_type(non_none[0])
    if origin is typing.Literal:
        return type(args[0]), None, list(args)
    if origin in (list, tuple, Sequence):
        inner = args[0] if args else str
        return inner, "+", None
    return tp, None, None


def config_parser(cls, *, description: str = "", skip: Sequence[str] = ()) -> argparse.ArgumentParser:
    """An ``argparse`` parser with one ``--option`` per field of dataclass ``cls``.

    Help texts come from each field's ``metadata["help"]``; defaults are shown but parsed as
    ``None`` so that :func:`config_from_args` can tell "given on the command line" from "default"
    (presets fill the rest). Unknown options are errors (argparse's own behaviour).
    """
    p = argparse.ArgumentParser(
        description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter, allow_abbrev=False
    )
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.init:
            continue
        tp, nargs, choices = _field_type(hints[f.name])
        default = f.default if f.default is not dataclasses.MISSING else None
        if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            default = f.default_factory()  # type: ignore[misc]
        help_ = f.metadata.get("help", "") + (f" (default: {default})" if default is not None else "")
        kw = dict(default=None, help=help_, dest=f.name)
        if tp is bool:
            kw.update(action=argparse.BooleanOptionalAction)  # --flag / --no-flag
        else:
            kw.update(type=tp)
            if nargs:
                kw["nargs"] = nargs
            if choices:
                kw["choices"] = choices
        p.add_argument("--" + f.name.replace("_", "-"), **kw)
    # ArgumentDefaultsHelpFormatter would print "(default: None)"; we put the real default in help.
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    return p


def config_from_args(base, args: argparse.Namespace | Mapping[str, Any]):
    """Return ``base`` (a dataclass instance, e.g. a preset) with the options that were given
    replaced; ``__post_init__`` validation runs again on the result."""
    given = vars(args) if isinstance(args, argparse.Namespace) else dict(args)
    names = {f.name for f in dataclasses.fields(base)}
    overrides = {}
    for k, v in given.items():
        if v is None:
            continue
        if k not in names:
            raise ValueError(f"unknown config key {k!r}; valid keys: {sorted(names)}")
        cur = getattr(base, k)
        if isinstance(cur, tuple) and isinstance(v, list):
            v = tuple(v)
        overrides[k] = v
    return dataclasses.replace(base, **overrides)


CHECKPOINT_NAME = "checkpoint.pt"
SUMMARY_NAME = "summary.json"


def config_field(default, help_: str, **kw):
    """A dataclass field with a ``--help`` text (read by :func:`config_parser`)."""
    return dataclasses.field(default=default, metadata={"help": help_}, **kw)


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


def setup_logging(level: int = logging.INFO) -> None:
    """Console logging for the example scripts (the library itself only creates loggers)."""
    logging.basicConfig(
        level=level,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )
