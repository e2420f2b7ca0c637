"""Typed configs shared by every layer: dataclass fields with ``--help`` texts, the dataclass <->
CLI mapping, and the ``device`` option.

Kept below collectors, data, analysis and trainers (it imports none of them), so that evaluation
and analysis configs use the same helpers as training without importing a trainer.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import typing
from collections.abc import Mapping, Sequence
from typing import Any

import torch

__all__ = ["config_field", "config_parser", "config_from_args", "resolve_device"]


def config_field(default, help_: str, **kw):
    """A dataclass field with a ``--help`` text (read by :func:`config_parser`)."""
    return dataclasses.field(default=default, metadata={"help": help_}, **kw)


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
