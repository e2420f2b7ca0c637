"""The comparison's presets, and the pilot's ``budget.json`` that the ``decisive`` preset reads.

``cpu`` and ``paper`` fix their protocol here (:data:`COMPARE_PRESETS`); ``decisive`` takes its
demonstrations per task, WM / BC steps and precision from the budget file the pilot
(:mod:`tclewm_rl.experiments.pilot`) wrote, by default the project's own
(``tclewm_rl/experiments/decisive_budget.json``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from tclewm_rl.safe_io import read_json

__all__ = [
    "BUDGET_FORMAT",
    "BUDGET_KEYS",
    "COMPARE_PRESETS",
    "DECISIVE_BUDGET",
    "MODEL_PRESETS",
    "budget_precision",
    "parse_budget_file",
    "read_budget",
]

# Defaults per preset for what CompareConfig leaves unset (None). ``paper``: the paper's protocol
# (50 demos per task, 50 init states x 3 evaluation seeds; WM/BC steps from their own presets).
# ``cpu``: small enough that one suite x 3 seeds runs stage by stage on a 2-core CPU (about 2.5 h
# here), so BC gets 3,000 steps instead of the standalone BC cpu preset's 20,000 (6 x 20 min more).
# ``decisive``: the comparison of issue 14, on the cpu model sizes. Its demonstrations per task and
# WM / BC steps are not set here: they are read from the budget.json that the pilot
# (examples/pilot_budget.py, :mod:`tclewm_rl.experiments.pilot`) writes after choosing the smallest
# budget at which a trained encoder beats a random one (see README). 20 init states per task give
# 200 rollouts per policy per 10-task suite, 600 per method per suite over 3 seeds.
COMPARE_PRESETS: dict[str, dict[str, Any]] = {
    "cpu": dict(demos_per_task=10, rollouts_per_task=10, eval_seeds=1, bc_steps=3000, precision="auto"),
    "paper": dict(demos_per_task=50, rollouts_per_task=50, eval_seeds=3, bc_steps=None, precision="auto"),
    # decisive: precision too comes from the budget file (the concrete precision the pilot trained
    # in), so the comparison trains as the pilot that chose its budget did; --precision overrides.
    "decisive": dict(rollouts_per_task=20, eval_seeds=1),
}
MODEL_PRESETS = {"cpu": "cpu", "paper": "paper", "decisive": "cpu"}  # model sizes per compare preset
BUDGET_KEYS: tuple[str, ...] = ("demos_per_task", "wm_steps", "bc_steps")  # what the pilot chooses
BUDGET_FORMAT = "tclewm-rl/pilot-budget/1"
# The budget.json of the project's own pilot (README, "Choosing the budget"), shipped with the
# package: the decisive preset's default when no --budget is given.
DECISIVE_BUDGET = Path(__file__).with_name("decisive_budget.json")


def _budget_file(path: str | os.PathLike) -> dict:
    """The parsed record of a pilot's ``budget.json``, with its format checked."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(
            f"budget file {str(p)!r} does not exist; run the pilot first (examples/pilot_budget.py "
            "--out DIR writes DIR/budget.json) and pass that file"
        )
    rec = read_json(p, shape=dict, what="budget file", hint="pass the budget.json the pilot wrote")
    if rec.get("format") != BUDGET_FORMAT:
        raise ValueError(f"{p} is not a pilot budget file (expected format {BUDGET_FORMAT!r})")
    return rec


def _budget_of(rec: dict, path) -> dict[str, int]:
    bad = {k: rec.get(k) for k in BUDGET_KEYS if not (isinstance(rec.get(k), int) and rec[k] >= 1)}
    if bad:
        raise ValueError(f"budget file {path}: {bad} must be integers >= 1 (keys {list(BUDGET_KEYS)})")
    return {k: int(rec[k]) for k in BUDGET_KEYS}


def _precision_of(rec: dict, path) -> str | None:
    prec = rec.get("precision")
    p = prec.get("wm") if isinstance(prec, dict) else prec
    if p is None:
        return None
    if p not in ("fp32", "bf16"):
        raise ValueError(f"budget file {path}: precision {prec!r} must be 'fp32' or 'bf16' (or absent)")
    return p


def read_budget(path: str | os.PathLike) -> dict[str, int]:
    """The budget (``demos_per_task``, ``wm_steps``, ``bc_steps``) of a pilot's ``budget.json``."""
    return _budget_of(_budget_file(path), path)


def budget_precision(path: str | os.PathLike) -> str | None:
    """The world model's concrete training precision in the pilot that wrote ``path`` (``"fp32"`` or
    ``"bf16"``), or None for a budget file that does not record it."""
    rec = _budget_file(path)
    _budget_of(rec, path)  # the same checks and errors
    return _precision_of(rec, path)


def parse_budget_file(path: str | os.PathLike) -> tuple[dict[str, int], str | None, dict]:
    """One reading of a pilot's ``budget.json``: (budget, the WM's concrete precision or None, the whole
    record), every part checked."""
    rec = _budget_file(path)
    return _budget_of(rec, path), _precision_of(rec, path), rec
