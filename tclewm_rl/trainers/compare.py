"""Deprecated: the comparison moved to :mod:`tclewm_rl.experiments` (issue 22).

This module re-exports its names, under their old names, for one release: the recipe and its
config from :mod:`tclewm_rl.experiments.comparison`, the stage cache and its locks from
:mod:`~tclewm_rl.experiments.stage_cache`, the scheduler from :mod:`~tclewm_rl.experiments.scheduler`,
the stages from :mod:`~tclewm_rl.experiments.stages`, the rows from
:mod:`~tclewm_rl.experiments.arms`, the presets and budget file from
:mod:`~tclewm_rl.experiments.presets`, and the results and report from
:mod:`~tclewm_rl.experiments.results` and :mod:`~tclewm_rl.experiments.report`. Import from those.
"""

from __future__ import annotations

import warnings

from tclewm_rl.experiments import arms, comparison, presets, report, results, scheduler, stage_cache, stages

warnings.warn(
    "tclewm_rl.trainers.compare moved to tclewm_rl.experiments (comparison, stage_cache, scheduler, stages, "
    "arms, presets, results, report); import from there, this alias goes in the next release",
    DeprecationWarning,
    stacklevel=2,
)

# old private name -> its public name in the experiments package
_RENAMED = {
    "_write_json_atomic": "write_json_atomic",
    "_StageLock": "StageLock",
    "_Job": "Job",
    "_run_jobs": "run_jobs",
    "_collect_stage": "collect_stage",
    "_wm_config": "wm_config",
    "_stage_precision": "stage_precision",
    "_wm_stage": "wm_stage",
    "_data_dir": "data_dir",
    "_bc_stage": "bc_stage",
    "_eval_stage": "eval_stage",
    "_analyze_stage": "analyze_stage",
    "_eval_counts": "eval_counts",
    "_native_bf16": "native_bf16",
    "_partner": "partner",
    "_aggregate": "aggregate",
    "_markdown": "markdown",
    "_stage_times_md": "stage_times_md",
    "_machines_md": "machines_md",
    "_report_stage": "report_stage",
    "_results_figure": "results_figure",
}
_MODULES = (comparison, stage_cache, scheduler, stages, arms, presets, results, report)

__all__ = sorted({n for m in _MODULES for n in m.__all__})


def __getattr__(name: str):
    new = _RENAMED.get(name, name)
    for m in _MODULES:
        if hasattr(m, new):
            return getattr(m, new)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r} (it moved to tclewm_rl.experiments)")
