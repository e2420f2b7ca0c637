"""Experiments: the recipes that compose every stage of the package, their stage cache and reports.

The layer above ``trainers``, ``analysis``, ``collectors`` and ``planning`` (nothing below imports
it):

- :mod:`~tclewm_rl.experiments.comparison`: Raw LeWM vs TC-LeWM end to end (``examples/compare.py``),
  :class:`CompareConfig` and :func:`run_comparison`;
- :mod:`~tclewm_rl.experiments.pilot`: the budget pilot that chooses the decisive comparison's budget
  (``examples/pilot_budget.py``);
- :mod:`~tclewm_rl.experiments.stages`: the cached stages both recipes share (collect, wm, bc, eval,
  analyze);
- :mod:`~tclewm_rl.experiments.stage_cache`: the content-addressed stage directories, their locks
  and keys (:func:`stage_key`);
- :mod:`~tclewm_rl.experiments.scheduler`: the order the stages run in, shared by processes, and the
  ``--plan`` table;
- :mod:`~tclewm_rl.experiments.arms`, :mod:`~tclewm_rl.experiments.presets`: the rows of a
  comparison, its presets and the pilot's budget file;
- :mod:`~tclewm_rl.experiments.results`, :mod:`~tclewm_rl.experiments.report`: the numbers and
  tables, and the report stage that writes ``results.json`` / ``results.md``.
"""

# torchrl.envs, imported below, imports MuJoCo, which fixes its GL backend then (tclewm_rl.gl).
from tclewm_rl.gl import default_headless_gl

default_headless_gl()

from tclewm_rl.experiments.comparison import (  # noqa: E402
    COMPARE_PRESETS,
    STAGES,
    Baseline,
    CompareConfig,
    Variant,
    make_baselines,
    make_variants,
    run_comparison,
)
from tclewm_rl.experiments.pilot import PilotConfig, run_pilot  # noqa: E402
from tclewm_rl.experiments.stage_cache import StageCache, stage_key  # noqa: E402

__all__ = [
    "COMPARE_PRESETS",
    "STAGES",
    "Baseline",
    "CompareConfig",
    "PilotConfig",
    "StageCache",
    "Variant",
    "make_baselines",
    "make_variants",
    "run_comparison",
    "run_pilot",
    "stage_key",
]
