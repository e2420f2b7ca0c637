"""Fixtures for tests/data: a small synthetic dataset on disk."""

from __future__ import annotations

import pytest
from data_synth import make_episodes


@pytest.fixture
def episodes():
    return make_episodes(8)


@pytest.fixture
def dataset(tmp_path, episodes):
    from tclewm_rl.data import DemoDataset

    ds = DemoDataset.create(
        tmp_path / "ds",
        capacity=1000,
        info={"suite": "toy", "tasks": ["a", "b"], "env_config": {"image_size": 16, "control_hz": 20.0}},
        val_fraction=0.25,
    )
    ds.append_episodes(episodes[:5])
    ds.append_episodes(episodes[5:], status="complete")
    return ds


@pytest.fixture(scope="session")
def collected_subset(tmp_path_factory):
    """A real tiny collection of a task subset that skips the suite's first tasks: ``smoke`` tasks 2
    and 0 (``close_drawer``, ``pick_place_bowl``), one demonstration each. Its task ids are registry
    indices, so ``manifest["tasks"][task_id]`` is wrong for both (out of range, and the other task)."""
    from tclewm_rl.collectors import CollectConfig, collect_demonstrations

    cfg = CollectConfig(
        suite="smoke",
        out=str(tmp_path_factory.mktemp("collected") / "demos"),
        tasks=["close_drawer", "pick_place_bowl"],
        demos_per_task=1,
        image_size=64,
        progress=False,
    )
    return collect_demonstrations(cfg)
