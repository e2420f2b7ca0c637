"""The installed console commands (``pyproject.toml`` ``[project.scripts]``): ``tclewm-train-wm``
is ``python examples/train_wm.py``, and so on for every example (:data:`COMMANDS`).

The examples stay the one place each command is written (short recipes over the package, as
``examples/`` in TorchRL and LeRobot): a console command loads its example's file from the source
checkout the package is installed from (``pip install -e .``, as the README sets up) and runs its
``main`` through :func:`tclewm_rl.cli.run`, so the two spellings take the same options and behave
alike. A non-editable install has no examples folder; the command then says so in one line.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

__all__ = ["COMMANDS", "example_path"]

COMMANDS: dict[str, str] = {
    "tclewm-collect-demos": "collect_demos",
    "tclewm-train-wm": "train_wm",
    "tclewm-train-bc": "train_bc",
    "tclewm-evaluate": "evaluate",
    "tclewm-plan": "plan",
    "tclewm-analyze": "analyze",
    "tclewm-compare": "compare",
    "tclewm-pilot-budget": "pilot_budget",
    "tclewm-export-mcap": "export_mcap",
    "tclewm-export-lerobot": "export_lerobot",
    "tclewm-import-demos": "import_demos",
    "tclewm-mc-analysis": "mc_analysis",
    "tclewm-render-contact-sheet": "render_contact_sheet",
}


def example_path(stem: str) -> Path:
    """``examples/<stem>.py`` of the checkout this package is installed from."""
    return Path(__file__).resolve().parents[1] / "examples" / f"{stem}.py"


def _run_example(stem: str) -> None:
    from tclewm_rl.cli import run

    path = example_path(stem)
    if not path.is_file():
        sys.stderr.write(
            f"error: this command runs examples/{stem}.py of a source checkout, and there is none at {path}; "
            f"install tclewm-rl from a clone (pip install -e .) or run python examples/{stem}.py there\n"
        )
        raise SystemExit(1)
    spec = importlib.util.spec_from_file_location(f"tclewm_rl_examples.{stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    run(module.main)


def _command(stem: str):
    def main() -> None:
        _run_example(stem)

    main.__name__ = main.__qualname__ = stem
    main.__doc__ = f"``{next(c for c, s in COMMANDS.items() if s == stem)}``: ``python examples/{stem}.py``."
    return main


# One function per command, named as its example (tclewm_rl.commands:train_wm): the entry points.
collect_demos = _command("collect_demos")
train_wm = _command("train_wm")
train_bc = _command("train_bc")
evaluate = _command("evaluate")
plan = _command("plan")
analyze = _command("analyze")
compare = _command("compare")
pilot_budget = _command("pilot_budget")
export_mcap = _command("export_mcap")
export_lerobot = _command("export_lerobot")
import_demos = _command("import_demos")
mc_analysis = _command("mc_analysis")
render_contact_sheet = _command("render_contact_sheet")
