"""The code examples of the README and of docs/ run as written.

A Python block marked ``<!-- readme-example: NAME -->`` (on the line before its opening fence), in
README.md or any docs/*.md page, is executed by :func:`test_marked_example_runs`; ``CHECKS`` adds
assertions about what some of them leave behind. A new marked block is picked up on its own.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
MARK = re.compile(r"<!-- readme-example: ([\w-]+) -->\s*```python\n(.*?)```", re.S)


def marked_examples() -> dict[str, tuple[Path, str]]:
    """NAME -> (page, code) of every marked block; a name used twice is an error."""
    found: dict[str, tuple[Path, str]] = {}
    for page in PAGES:
        for m in MARK.finditer(page.read_text()):
            assert m.group(1) not in found, f"readme-example {m.group(1)!r} is marked twice"
            found[m.group(1)] = (page, m.group(2))
    return found


def _check_losses(scope: dict) -> None:
    assert scope["z"].shape == (32, 4, 64)
    assert scope["loss"].requires_grad and bool(scope["loss"].isfinite())


def _check_benchmark(scope: dict) -> None:
    assert scope["list_suites"]() == ["spatial", "object", "goal", "long"]
    assert bool(scope["rollout"]["next", "success"][-1])  # the expert solves the task


CHECKS = {"losses": _check_losses, "benchmark": _check_benchmark}


def test_the_front_page_and_the_manual_have_their_examples():
    found = marked_examples()
    assert found["losses"][0] == README  # the losses in a user's own loop, on the front page
    assert set(CHECKS) <= set(found), f"examples {sorted(set(CHECKS) - set(found))} are no longer marked"


@pytest.mark.parametrize("name", sorted(marked_examples()))
def test_marked_example_runs(name):
    page, code = marked_examples()[name]
    scope: dict = {}
    exec(compile(code, str(page.relative_to(ROOT)), "exec"), scope)
    if name in CHECKS:
        CHECKS[name](scope)
