"""Layers depend one way (docs/design.md): evaluation and analysis read checkpoints through
``tclewm_rl.checkpoints`` and never import a trainer; old import paths still work."""

from __future__ import annotations

import json
import subprocess
import sys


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
