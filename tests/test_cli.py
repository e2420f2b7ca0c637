"""Bad input to an example ends in ``error: <message>`` and exit status 1 without a traceback
(``tclewm_rl.cli.run``, used by every example); a real bug keeps its traceback."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNKNOWN_SUITE = "error: unknown suite 'nosuch'; valid suites: ['spatial', 'object', 'goal', 'long']"


def _run(*cmd, timeout=240) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run(list(map(str, cmd)), capture_output=True, text=True, timeout=timeout, env=env)


def _example(script: str, *args) -> subprocess.CompletedProcess:
    return _run(sys.executable, ROOT / "examples" / script, *args)


def _assert_user_error(res: subprocess.CompletedProcess, expected: str) -> None:
    assert res.returncode == 1, res.stderr[-3000:]
    assert expected in res.stderr, res.stderr[-3000:]
    assert "Traceback" not in res.stderr, res.stderr[-3000:]


def test_export_mcap_of_a_missing_dataset(tmp_path):
    res = _example("export_mcap.py", tmp_path / "nodata", "--out", tmp_path / "x.mcap")
    _assert_user_error(res, f"error: no dataset at {tmp_path / 'nodata'}")


def test_collect_demos_unknown_suite(tmp_path):
    _assert_user_error(
        _example("collect_demos.py", "--suite", "nosuch", "--out", tmp_path / "d"), UNKNOWN_SUITE
    )


def test_train_wm_unknown_suite(tmp_path):
    res = _example("train_wm.py", "--suite", "nosuch", "--data", tmp_path / "d", "--out", tmp_path / "run")
    _assert_user_error(res, UNKNOWN_SUITE)


def test_a_real_bug_keeps_its_traceback():
    code = "from tclewm_rl.cli import run\ndef main(argv):\n    {}['missing']\nrun(main)\n"
    res = _run(sys.executable, "-c", code, timeout=60)
    assert res.returncode == 1 and "Traceback" in res.stderr and "KeyError: 'missing'" in res.stderr


def test_user_errors_are_the_package_errors_and_bad_values():
    from tclewm_rl.cli import USER_ERRORS, run
    from tclewm_rl.errors import TclewmError, UnknownNameError

    assert issubclass(UnknownNameError, TclewmError) and issubclass(UnknownNameError, KeyError)
    assert str(UnknownNameError("unknown task 'x'")) == "unknown task 'x'"  # not quoted like KeyError
    from tclewm_rl.data import DatasetError
    from tclewm_rl.envs import list_tasks
    from tclewm_rl.trainers.common import NonFiniteLossError

    assert issubclass(DatasetError, TclewmError) and issubclass(NonFiniteLossError, TclewmError)
    with pytest.raises(UnknownNameError, match="unknown suite 'nosuch'"):
        list_tasks("nosuch")
    assert not issubclass(KeyError, USER_ERRORS) and not issubclass(TypeError, USER_ERRORS)

    def bug(argv):
        raise TypeError("a bug")

    with pytest.raises(TypeError, match="a bug"):
        run(bug)


def test_every_example_ends_through_the_shared_front_door():
    scripts = sorted((ROOT / "examples").glob("*.py"))
    assert scripts
    for f in scripts:
        text = f.read_text()
        # one line, or a parenthesised list over several (as ruff wraps a long one)
        imported = re.search(r"^from tclewm_rl\.cli import (\([^)]*\)|[^\n]*)", text, re.M)
        imports_run = imported and re.search(r"\brun\b", imported.group(1))
        assert imports_run and 'if __name__ == "__main__":\n    run(main)' in text, f
