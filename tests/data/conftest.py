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
