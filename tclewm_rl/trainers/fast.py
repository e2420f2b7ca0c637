"""The fast training step shared by the world-model and BC trainers.

What it changes against the plain eager step, and why (measured on this project's 2-core AMX CPU
with ``benchmarks/train_step.py``, which prints both paths side by side):

- **Fused AdamW** (``torch.optim.AdamW(fused=True)``): one kernel over all parameters instead of
  a chain of ``foreach`` ops. Same update rule; the results differ only by float rounding.
- **Diagnostics only on logged steps**: :class:`~tclewm_rl.losses.LeWMLoss`'s diagnostics (the
  variance allocation and one more SIGReg evaluation) are skipped on steps nothing logs.
- **Optional ``torch.compile``** of the plain networks (``compile=True``). Off by default: on the
  2-core CPU, compiling one ViT block took about 3 minutes under load and ran no faster than eager
  (torch 2.13); on a GPU it may pay. A compile that fails falls back to eager with one warning,
  and the compile time is reported apart from the step time (``warmup_s``).

The plain eager step (``fast=False``) stays for comparison and debugging; from the same weights
and batches both give the same losses up to float rounding (``tests/trainers/test_fast_step.py``).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable

import torch
from torch import nn

log = logging.getLogger(__name__)

__all__ = ["make_adamw", "compile_modules", "uncompile_modules"]


def make_adamw(
    params: Iterable[nn.Parameter], *, lr: float, weight_decay: float, fast: bool
) -> torch.optim.AdamW:
    """AdamW, fused when ``fast`` and the parameters' device supports it (else the default)."""
    params = list(params)
    if fast:
        try:
            return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, fused=True)
        except (RuntimeError, ValueError, TypeError) as e:  # e.g. a device without a fused kernel
            log.warning("fused AdamW unavailable (%s); using the default implementation", e)
    return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)


def compile_modules(modules: Iterable[nn.Module]) -> bool:
    """``torch.compile`` each module in place (``nn.Module.compile``: state_dict keys unchanged).

    Compilation itself happens at the first call; a failure there is caught by the trainer, which
    calls :func:`uncompile_modules` and goes on eagerly. Returns False (with one warning) when
    ``torch.compile`` is not usable here at all.
    """
    modules = list(modules)
    try:
        for m in modules:
            m.compile(dynamic=False)
    except Exception as e:  # noqa: BLE001 - any failure means: run eagerly
        uncompile_modules(modules)
        log.warning("torch.compile unavailable (%s: %s); training eagerly", type(e).__name__, e)
        return False
    return True


def uncompile_modules(modules: Iterable[nn.Module]) -> None:
    """Undo :func:`compile_modules` (back to the eager forward)."""
    for m in modules:
        m._compiled_call_impl = None
