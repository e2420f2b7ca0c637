"""The library leaves the process alone: importing tclewm_rl (every subpackage) and running a library
training step (world model and BC) change no environment variable, no torch thread count, and leave
no thread behind; every package the code imports is a declared dependency."""

from __future__ import annotations

import ast
import json
import os
import re
import subprocess
import sys
from importlib.metadata import packages_distributions
from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parents[1]


def _python(code: str, **env) -> str:
    base = {k: v for k, v in os.environ.items() if not k.startswith(("GOMP_", "OMP_"))}
    base["PYTHONPATH"] = os.pathsep.join([str(ROOT), base.get("PYTHONPATH", "")])
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env={**base, **env}, timeout=600
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return res.stdout


SNAPSHOT = (
    "def snapshot():\n"
    "    return {'env': dict(os.environ), 'threads': torch.get_num_threads(),\n"
    "            'alive': sorted(t.name for t in threading.enumerate())}\n"
)


def test_imports_and_training_steps_leave_env_threads_and_thread_list_alone(tmp_path):
    from tests.trainers.test_bc import make_dataset

    data = make_dataset(tmp_path / "data")
    code = (
        "import importlib, json, os, pkgutil, threading\n"
        "import torch\n"
        "torch.set_num_threads(1)  # the user's own choice, which the library must keep\n"
        + SNAPSHOT
        + "before = snapshot()\n"
        "import tclewm_rl\n"
        "for m in pkgutil.iter_modules(tclewm_rl.__path__):\n"
        "    importlib.import_module('tclewm_rl.' + m.name)\n"
        "imported = snapshot()\n"
        "from tclewm_rl.trainers.bc import TrainBCConfig, train_bc\n"
        "from tclewm_rl.trainers.world_model import TrainWMConfig, train_world_model\n"
        f"root = {str(tmp_path)!r}\n"
        "train_world_model(TrainWMConfig.from_preset('cpu', data=root + '/data', out=root + '/wm', steps=3,\n"
        "    batch_size=4, num_directions=32, collect_if_missing=False, precision='fp32', val_every=0))\n"
        "trained_wm = snapshot()\n"
        "train_bc(TrainBCConfig.from_preset('cpu', wm_checkpoint=root + '/wm', out=root + '/bc', steps=3,\n"
        "    batch_size=8, precision='fp32', eval_rollouts=0, val_every=0, cache_dir=root + '/cache'))\n"
        "print(json.dumps([before, imported, trained_wm, snapshot()]))\n"
    )
    # the rendering backend chosen beforehand, as tclewm_rl.envs would default it (tested below)
    out = _python(code, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl")
    before, *after = json.loads(out.splitlines()[-1])
    assert data.exists() and before["threads"] == 1
    for step, snap in zip(("import", "world-model training", "BC training"), after):
        changed = {
            k for k in before["env"].keys() | snap["env"].keys() if before["env"].get(k) != snap["env"].get(k)
        }
        assert not changed, f"{step} changed the environment: {sorted(changed)}"
        assert snap["threads"] == 1, f"{step} changed torch's thread count to {snap['threads']}"
        assert snap["alive"] == before["alive"], f"{step} left threads behind: {snap['alive']}"


def test_the_rendering_backend_defaults_only_where_unset_and_only_before_mujoco_loads():
    # MuJoCo fixes its GL backend when it is imported: each subpackage either leaves MUJOCO_GL alone
    # and does not load MuJoCo, or sets it (to egl, where unset) before MuJoCo loads (tclewm_rl.gl).
    import pkgutil

    import tclewm_rl

    hook = (
        "import importlib.abc, os, sys\n"
        "seen = []\n"
        "class Watch(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'mujoco' and not seen:\n"
        "            seen.append(os.environ.get('MUJOCO_GL'))\n"
        "sys.meta_path.insert(0, Watch())\n"
    )
    clean = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    loaders = []
    show = "print(seen, os.environ.get('MUJOCO_GL'), os.environ.get('PYOPENGL_PLATFORM'))"
    for m in [m for m in pkgutil.iter_modules(tclewm_rl.__path__) if m.ispkg or m.name in ("cli", "config")]:
        code = hook + f"import tclewm_rl.{m.name}\n{show}"
        res = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
            env={**clean, "PYTHONPATH": str(ROOT)},
        )  # fmt: skip
        assert res.returncode == 0, res.stderr[-2000:]
        line = res.stdout.strip().splitlines()[-1]
        assert line in ("[] None None", "['egl'] egl egl"), f"tclewm_rl.{m.name}: {line}"
        loaders += [m.name] if line != "[] None None" else []
    assert {"envs", "data", "collectors"} <= set(loaders) and not {"cli", "config", "modules"} & set(loaders)
    code = "import os, tclewm_rl.envs\nprint(os.environ['MUJOCO_GL'], os.environ['PYOPENGL_PLATFORM'])"
    assert _python(code, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa").split() == ["osmesa", "osmesa"]


# ----------------------------------------------------------------------------------------------
# Every package the code imports is declared
# ----------------------------------------------------------------------------------------------
def _imports(path: Path) -> dict[str, bool]:
    """Top-level module names ``path`` imports -> whether some import of it is at module level
    (not inside a function, a class body or a ``try`` that handles its absence)."""
    tree = ast.parse(path.read_text())
    found: dict[str, bool] = {}

    def visit(node, top: bool):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import | ast.ImportFrom):
                if isinstance(child, ast.ImportFrom) and (child.level or not child.module):
                    continue
                names = [a.name for a in child.names] if isinstance(child, ast.Import) else [child.module]
                for n in names:
                    found[n.split(".")[0]] = found.get(n.split(".")[0], False) or top
            elif isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Try | ast.If):
                visit(child, False)  # lazy, guarded or conditional: may be an optional extra
            else:
                visit(child, top)

    visit(tree, True)
    return found


def _declared() -> tuple[set[str], set[str]]:
    """(core dependencies, optional extras' dependencies) of pyproject.toml, as normalised names."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    name = lambda req: re.split(r"[\s<>=!~;\[]", req, maxsplit=1)[0].lower().replace("_", "-")  # noqa: E731
    extras = {name(r) for reqs in project.get("optional-dependencies", {}).values() for r in reqs}
    return {name(r) for r in project["dependencies"]}, extras


# Installed beside the declared dependencies, not through them, each for its reason; imported only
# where used (inside a function), never at module level.
INSTALLED_APART = {
    "metaworld": "its mujoco==3.3.0 pin conflicts with ours: scripts/setup.sh installs it with --no-deps "
    "after the [metaworld] extra (pyproject.toml, docs/metaworld.md)",
}


def test_every_imported_package_is_a_declared_dependency():
    core, extras = _declared()
    dists = packages_distributions()  # module name -> the installed distributions that provide it
    local = {"tclewm_rl", "tests", "examples", "benchmarks", "scripts", "conftest"}
    missing = {}
    for path in sorted([*ROOT.glob("tclewm_rl/**/*.py"), *ROOT.glob("examples/*.py")]):
        for module, top in _imports(path).items():
            if module in sys.stdlib_module_names or module in local or module == "__future__":
                continue
            if module in INSTALLED_APART and not top:
                continue
            provided = {d.lower().replace("_", "-") for d in dists.get(module, [module])}
            allowed = core if top else core | extras
            if not provided & allowed:
                missing.setdefault(module, []).append(str(path.relative_to(ROOT)))
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"
