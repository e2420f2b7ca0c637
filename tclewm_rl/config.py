"""Typed configs shared by every layer: dataclass fields with ``--help`` texts, the dataclass <->
CLI mapping, and the ``device`` option.

Kept below collectors, data, analysis and trainers (it imports none of them), so that evaluation
and analysis configs use the same helpers as training without importing a trainer.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "config_field",
    "config_parser",
    "config_from_args",
    "resolve_device",
    "cpu_supports_bf16",
    "machine_info",
    "describe_machine",
]


def config_field(default, help_: str, **kw):
    """A dataclass field with a ``--help`` text (read by :func:`config_parser`)."""
    return dataclasses.field(default=default, metadata={"help": help_}, **kw)


def config_parser(cls, *, description: str = "", skip: Sequence[str] = ()) -> argparse.ArgumentParser:
    """An ``argparse`` parser with one ``--option`` per field of dataclass ``cls``
    (:func:`tclewm_rl.cli.config_parser`, which this is: kept here for the callers that import it).

    Help texts come from each field's ``metadata["help"]``; defaults are shown but parsed as
    ``None`` so that :func:`config_from_args` can tell "given on the command line" from "default"
    (presets fill the rest). Unknown options are errors (:class:`tclewm_rl.cli.UsageError`).
    """
    from tclewm_rl.cli import config_parser as build

    return build(cls, description=description, skip=skip)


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


def _cpuinfo() -> str:
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""


def cpu_supports_bf16() -> bool:
    """Whether this CPU has native bf16 matrix units (AMX-BF16 or AVX512-BF16).

    Without them, bf16 autocast on CPU is emulated and far slower than fp32 (a cpu-preset encoder
    step: 9 s against 0.7 s on a 2-core AVX2 AMD EPYC), so ``precision="auto"`` only picks bf16
    where these flags are present.
    """
    flags = _cpuinfo()
    return any(f in flags for f in (" amx_bf16", " avx512_bf16"))


def machine_info(device: str | torch.device = "cpu") -> dict[str, Any]:
    """What a timing or a precision choice depends on: CPU model, vector ISA, bf16 matrix units,
    cores, torch version and, for a CUDA ``device``, the GPU. Stored with every stage of the
    comparison and the pilot, so wall times from different machines are never mixed unlabelled.

    Examples:
        >>> sorted(machine_info())
        ['bf16_matmul', 'cores', 'cpu', 'gpu', 'isa', 'torch']
    """
    model = next(
        (line.split(":", 1)[1].strip() for line in _cpuinfo().splitlines() if line.startswith("model name")),
        platform.processor() or platform.machine(),
    )
    dev = resolve_device(device)
    return {
        "cpu": model,
        "isa": torch.backends.cpu.get_cpu_capability(),
        "bf16_matmul": cpu_supports_bf16(),
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "torch": torch.__version__,
        "gpu": torch.cuda.get_device_name(dev) if dev.type == "cuda" else None,
    }


def describe_machine(info: dict[str, Any]) -> str:
    """One line for a report: ``"AMD EPYC, 2 cores, AVX2, no bf16 matrix units, torch 2.13.0+cpu"``."""
    bf16 = "bf16 matrix units" if info.get("bf16_matmul") else "no bf16 matrix units"
    gpu = f", GPU {info['gpu']}" if info.get("gpu") else ""
    cpu, cores, isa, torch_v = (info.get(k) for k in ("cpu", "cores", "isa", "torch"))
    return f"{cpu}, {cores} cores, {isa}, {bf16}{gpu}, torch {torch_v}"
