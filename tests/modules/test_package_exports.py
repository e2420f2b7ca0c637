"""``tclewm_rl.modules`` exports the public names of its action-normalisation and oracle modules."""

from __future__ import annotations

import importlib

import pytest

import tclewm_rl.modules as M


@pytest.mark.parametrize("name", ["action_norm", "oracle"])
def test_public_names_are_exported(name):
    mod = importlib.import_module(f"tclewm_rl.modules.{name}")
    assert mod.__all__
    for attr in mod.__all__:
        assert attr in M.__all__, f"tclewm_rl.modules.__all__ lacks {name}.{attr}"
        assert getattr(M, attr) is getattr(mod, attr)


def test_all_names_resolve():
    assert len(set(M.__all__)) == len(M.__all__)
    assert [n for n in M.__all__ if not hasattr(M, n)] == []
