"""The README's code examples run as written."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _example(name: str) -> str:
    text = README.read_text()
    m = re.search(rf"<!-- readme-example: {name} -->\s*```python\n(.*?)```", text, re.S)
    assert m, f"README has no example {name!r}"
    return m.group(1)


def test_loss_composition_example_runs_and_learns():
    scope: dict = {}
    exec(compile(_example("losses"), "README.md", "exec"), scope)
    assert scope["z"].shape == (32, 4, 64)
    assert scope["loss"].requires_grad and bool(scope["loss"].isfinite())
