"""Layers depend one way (docs/design.md): evaluation and analysis read checkpoints through
``tclewm_rl.checkpoints`` and never import a trainer; the experiments sit above trainers and analysis
and nothing below imports them; old import paths still work."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "tclewm_rl"
# the deprecated aliases of the moved comparison and pilot (issue 22), kept for one release
EXPERIMENT_ALIASES = {"trainers/compare.py", "trainers/pilot.py", "trainers/__init__.py"}


def _modules_after_import(*modules: str) -> list[str]:
    """The ``tclewm_rl`` modules a fresh interpreter holds after importing ``modules``."""
    code = (
        "import json, sys\n"
        + "".join(f"import {m}\n" for m in modules)
        + "print(json.dumps(sorted(m for m in sys.modules if m.startswith('tclewm_rl'))))"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout.splitlines()[-1])


def test_evaluation_and_analysis_import_no_trainer():
    loaded = _modules_after_import("tclewm_rl.collectors.evaluate", "tclewm_rl.analysis.report")
    assert "tclewm_rl.collectors.evaluate" in loaded and "tclewm_rl.analysis.report" in loaded
    assert [m for m in loaded if m.startswith("tclewm_rl.trainers")] == []


def test_checkpoints_and_config_sit_below_collectors_analysis_and_trainers():
    loaded = _modules_after_import("tclewm_rl.checkpoints", "tclewm_rl.config", "tclewm_rl.cli")
    above = ("tclewm_rl.trainers", "tclewm_rl.collectors", "tclewm_rl.analysis", "tclewm_rl.data")
    assert [m for m in loaded if m.startswith(above)] == []


def test_old_public_names_are_the_moved_ones():
    from tclewm_rl import checkpoints, config
    from tclewm_rl.modules.action_norm import StackedActionStandardizer
    from tclewm_rl.modules.oracle import OracleStateHead, StateFeatures
    from tclewm_rl.trainers import bc, common, token_cache, world_model

    assert bc.load_bc_policy is checkpoints.load_bc_policy
    assert bc.build_frozen_encoder is checkpoints.build_frozen_encoder
    assert (bc.OracleStateHead, bc.StateFeatures) == (OracleStateHead, StateFeatures)
    assert world_model.load_world_model is checkpoints.load_world_model
    assert world_model.build_world_model is checkpoints.build_world_model
    assert world_model.StackedActionStandardizer is StackedActionStandardizer
    assert common.load_checkpoint is checkpoints.load_checkpoint
    assert common.save_checkpoint is checkpoints.save_checkpoint
    assert common.config_field is config.config_field and common.resolve_device is config.resolve_device
    assert token_cache.file_digest is checkpoints.file_digest


def test_experiments_sit_above_trainers_and_analysis_and_nothing_below_imports_them():
    below = [
        "tclewm_rl.trainers", "tclewm_rl.trainers.bc", "tclewm_rl.trainers.world_model", "tclewm_rl.analysis",
        "tclewm_rl.analysis.report", "tclewm_rl.analysis.stats", "tclewm_rl.collectors",
        "tclewm_rl.collectors.evaluate", "tclewm_rl.data", "tclewm_rl.envs", "tclewm_rl.modules",
        "tclewm_rl.losses", "tclewm_rl.checkpoints", "tclewm_rl.cli",
    ]  # fmt: skip
    loaded = _modules_after_import(*below)
    assert [m for m in loaded if m.startswith("tclewm_rl.experiments")] == []
    # and no module below names them in an import, even one inside a function (the aliases aside)
    offenders = []
    for f in sorted(PACKAGE.rglob("*.py")):
        rel = f.relative_to(PACKAGE).as_posix()
        if rel.startswith("experiments/") or rel in EXPERIMENT_ALIASES:
            continue
        for node in ast.walk(ast.parse(f.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            names += [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            offenders += [f"{rel}: {n}" for n in names if n.startswith("tclewm_rl.experiments")]
    assert offenders == []
    # the experiments do use the layers below them
    loaded = _modules_after_import("tclewm_rl.experiments")
    assert "tclewm_rl.experiments.comparison" in loaded and "tclewm_rl.experiments.pilot" in loaded


def test_the_moved_comparison_and_pilot_keep_their_old_import_paths_for_one_release():
    import warnings

    from tclewm_rl import experiments
    from tclewm_rl.experiments import comparison, pilot, scheduler, stage_cache, stages

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import tclewm_rl.trainers as trainers
        import tclewm_rl.trainers.compare as old_compare
        import tclewm_rl.trainers.pilot as old_pilot

        assert old_compare.CompareConfig is comparison.CompareConfig is experiments.CompareConfig
        assert old_compare.run_comparison is comparison.run_comparison
        assert old_compare.StageCache is stage_cache.StageCache
        assert old_compare.stage_key is stage_cache.stage_key
        # the old private names the pilot and the tests used, under their new public names
        assert old_compare._wm_config is stages.wm_config
        assert old_compare._StageLock is stage_cache.StageLock
        assert old_compare._run_jobs is scheduler.run_jobs
        assert old_compare.plan_markdown is scheduler.plan_markdown
        assert old_pilot.PilotConfig is pilot.PilotConfig and old_pilot.run_pilot is pilot.run_pilot
        assert trainers.CompareConfig is comparison.CompareConfig
    # importing an old path warns (in a fresh interpreter, where it is imported for the first time)
    for old in ("tclewm_rl.trainers.compare", "tclewm_rl.trainers.pilot"):
        res = subprocess.run(
            [sys.executable, "-W", "error::DeprecationWarning", "-c", f"import {old}"],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert res.returncode != 0 and "moved to tclewm_rl.experiments" in res.stderr, res.stderr[-2000:]


def test_planning_sits_above_modules_and_collectors_and_below_experiments():
    loaded = _modules_after_import("tclewm_rl.planning", "tclewm_rl.planning.protocol")
    assert "tclewm_rl.planning.latent_env" in loaded
    assert [m for m in loaded if m.startswith(("tclewm_rl.trainers", "tclewm_rl.experiments"))] == []
    below = _modules_after_import(
        "tclewm_rl.modules", "tclewm_rl.losses", "tclewm_rl.collectors.evaluate", "tclewm_rl.checkpoints"
    )
    assert [m for m in below if m.startswith("tclewm_rl.planning")] == []


def test_model_loss_and_planning_parts_name_no_simulator_in_their_imports():
    # A GPU machine without MuJoCo or dm_control imports these (scripts/gpu_check.sh, issue 42):
    # none of the modules they load may import tclewm_rl.envs, mujoco or dm_control at import time
    # (inside a function is fine: only the simulator's users call it). torchrl itself imports MuJoCo
    # where it is installed and skips it where not, so that is checked here on our side, and for
    # real without the simulator in tests/test_gpu_bundle.py's slow test.
    loaded = _modules_after_import(
        "tclewm_rl.modules", "tclewm_rl.losses", "tclewm_rl.planning", "tclewm_rl.planning.mpc",
        "tclewm_rl.checkpoints", "tclewm_rl.modules.sync_batchnorm",
    )  # fmt: skip
    assert "tclewm_rl.planning.latent_env" in loaded and "tclewm_rl.losses.lewm" in loaded
    assert [m for m in loaded if m.startswith("tclewm_rl.envs")] == []
    offenders = []
    for mod in loaded:
        path = PACKAGE.parent / (mod.replace(".", "/") + ".py")
        path = path if path.is_file() else path.with_suffix("") / "__init__.py"
        for node in ast.parse(path.read_text()).body:  # module level only
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            names += [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            offenders += [f"{mod}: {n}" for n in names if n.split(".")[0] in ("mujoco", "dm_control")]
    assert offenders == []
