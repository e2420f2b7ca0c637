"""The installed console commands (tclewm_rl.commands): one per example, declared in pyproject.toml,
each running its example's main."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import tomllib

from tclewm_rl.commands import COMMANDS, example_path

ROOT = Path(__file__).resolve().parents[1]


def test_every_example_has_a_declared_command():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts == {c: f"tclewm_rl.commands:{s}" for c, s in COMMANDS.items()}
    assert sorted(COMMANDS.values()) == sorted(p.stem for p in (ROOT / "examples").glob("*.py"))
    assert all(example_path(s).is_file() for s in COMMANDS.values())


def test_a_command_runs_its_example():
    code = (
        "import sys\n"
        "from tclewm_rl.commands import export_mcap, train_bc\n"
        "sys.argv = ['tclewm-train-bc', '--help']\n"
        "try:\n    train_bc()\nexcept SystemExit as e:\n    print('exit', e.code)\n"
        "sys.argv = ['tclewm-export-mcap', '--out', 'x.mcap']\n"
        "export_mcap()\n"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert res.stdout.startswith("usage: tclewm-train-bc") and "exit 0" in res.stdout, res.stdout[:500]
    assert "frames per step (default: 64, the cpu preset)" in " ".join(res.stdout.split())
    assert res.returncode == 1 and res.stderr.startswith("error: --data DIR is required"), res.stderr
