"""The GPU check on a machine that reaches no package index (issue 42): ``scripts/gpu_bundle.py``
gathers the wheels, ``scripts/gpu_check.sh`` installs what is missing with ``--no-index`` and runs.

The end-to-end test builds the bundle (it needs PyPI once, so it is ``slow`` and ``network``: not in
the default run, whose result must not hang on an index) and runs the check in a fresh virtual
environment that holds only torch and numpy, as a GPU machine without torchrl does. The other
tests need no network: the install step on a wheel made here, the requirement closure, and the
summary files.
"""

from __future__ import annotations

import doctest
import hashlib
import importlib.metadata as md
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "gpu_bundle.py"
HERE = f"{sys.version_info.major}.{sys.version_info.minor}"


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(cmd, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=kw.pop("timeout", 300), **kw)


def _clean_env(**extra) -> dict:
    """This process's environment without PYTHONPATH (which points at this checkout's packages)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return env | extra


# ----------------------------------------------------------------------------------------------
# no network
# ----------------------------------------------------------------------------------------------
def test_the_requirement_closure_finds_what_a_wheel_needs_and_the_bundle_lacks():
    bundle = _load(SCRIPT, "gpu_bundle")
    failures, tried = doctest.testmod(bundle)
    assert tried >= 3 and failures == 0
    # the real shape of torchrl's metadata: a pre-release floor for torch, ranges for tensordict
    wheels = {
        "torchrl": (
            "0.15.0",
            ["torch>=2.11.0a0", "pyvers>=0.2.3", "tensordict<0.16.0,>=0.15.2", "packaging"],
        ),
        "tensordict": ("0.15.7", ["typing_extensions>=4.0; python_version < '3.11'", "pyvers<0.3.0,>=0.2.0"]),
        "pyvers": ("0.2.3", []),
    }
    assert bundle.unmet_requirements(wheels, {"torch", "numpy"}, "3.12") == ["torchrl: packaging"]
    assert bundle.unmet_requirements(wheels, {"torch", "numpy"}, "3.10") == [
        'tensordict: typing_extensions>=4.0; python_version < "3.11"',
        "torchrl: packaging",
    ]


def _make_wheel(folder: Path, name: str, version: str, body: str) -> Path:
    """A real, minimal wheel (PEP 427): one module, its dist-info and a RECORD."""
    path = folder / f"{name}-{version}-py3-none-any.whl"
    files = {
        f"{name}.py": body,
        f"{name}-{version}.dist-info/METADATA": f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n",
        f"{name}-{version}.dist-info/WHEEL": "Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\n"
        "Tag: py3-none-any\n",
    }
    record = f"{name}-{version}.dist-info/RECORD"
    with zipfile.ZipFile(path, "w") as z:
        for arc, text in files.items():
            z.writestr(arc, text)
        z.writestr(record, "".join(f"{arc},,\n" for arc in [*files, record]))
    return path


def _manifest(folder: Path, wheels: list[tuple[Path, str, str, str]], python_version: str = HERE) -> None:
    entries = [
        {
            "file": p.name,
            "name": n,
            "version": v,
            "module": m,
            "why": "test",
            "bytes": p.stat().st_size,
            "sha256": hashlib.sha256(p.read_bytes()).hexdigest(),
        }
        for p, n, v, m in wheels
    ]
    manifest = {"python_version": python_version, "platforms": ["any"], "total_bytes": 0, "wheels": entries}
    (folder / "manifest.json").write_text(json.dumps(manifest))


def test_install_puts_only_what_is_missing_into_the_site_folder_without_an_index(tmp_path):
    bundle, site = tmp_path / "bundle", tmp_path / "site"
    bundle.mkdir()
    probe = _make_wheel(bundle, "tclewmprobe", "1.0", "VALUE = 42\n")
    # packaging is installed here at some version: the bundle's entry at that same version is skipped
    have = md.version("packaging")
    fake_packaging = _make_wheel(bundle, "packaging", have, "")
    _manifest(
        bundle,
        [(probe, "tclewmprobe", "1.0", "tclewmprobe"), (fake_packaging, "packaging", have, "packaging")],
    )
    res = _run([sys.executable, str(SCRIPT), "install", "--bundle", str(bundle), "--site", str(site)])
    assert res.returncode == 0, res.stderr
    assert (
        f"packaging    {have} (this machine's)" in res.stdout
        and "tclewmprobe  1.0 from the bundle" in res.stdout
    )
    assert sorted(p.name for p in site.iterdir() if p.name != "bin") == [
        "tclewmprobe-1.0.dist-info",
        "tclewmprobe.py",
    ]
    code = "import tclewmprobe; print(tclewmprobe.VALUE)"
    assert _run([sys.executable, "-c", code], env=_clean_env(PYTHONPATH=str(site))).stdout.strip() == "42"


def test_install_unpacks_the_wheels_where_the_interpreter_has_no_pip(tmp_path):
    # a real interpreter without pip: a venv made --without-pip (it sees none of this machine's packages)
    _run([sys.executable, "-m", "venv", "--without-pip", str(tmp_path / "venv")]).check_returncode()
    python = tmp_path / "venv" / "bin" / "python"
    bundle, site = tmp_path / "bundle", tmp_path / "site"
    bundle.mkdir()
    probe = _make_wheel(bundle, "tclewmprobe", "1.0", "VALUE = 42\n")
    _manifest(bundle, [(probe, "tclewmprobe", "1.0", "tclewmprobe")])
    res = _run(
        [str(python), str(SCRIPT), "install", "--bundle", str(bundle), "--site", str(site)], env=_clean_env()
    )
    assert res.returncode == 0 and "unpacked 1 wheels" in res.stdout and "no pip" in res.stdout, res.stderr
    res = _run(
        [str(python), "-c", "import tclewmprobe; print(tclewmprobe.VALUE)"],
        env=_clean_env(PYTHONPATH=str(site)),
    )
    assert res.stdout.strip() == "42"


def test_unpacking_refuses_a_wheel_that_needs_pip_or_leads_outside_the_site(tmp_path):
    bundle = _load(SCRIPT, "gpu_bundle")
    site = tmp_path / "site"
    site.mkdir()
    for entry, why in (
        ("tclewmprobe-1.0.data/scripts/run", "which needs pip"),
        ("../evil.py", "leads outside"),
    ):
        path = tmp_path / "w.whl"
        with zipfile.ZipFile(path, "w") as z:
            z.writestr("tclewmprobe.py", "VALUE = 1\n")
            z.writestr(entry, "x")
        assert why in bundle.unpack_wheel(path, site)
        assert list(site.iterdir()) == [] and not (tmp_path / "evil.py").exists()  # nothing written


def test_install_refuses_a_changed_wheel_another_python_and_a_missing_manifest(tmp_path):
    bundle, site = tmp_path / "bundle", tmp_path / "site"
    bundle.mkdir()
    probe = _make_wheel(bundle, "tclewmprobe", "1.0", "VALUE = 42\n")
    _manifest(bundle, [(probe, "tclewmprobe", "1.0", "tclewmprobe")])
    _make_wheel(bundle, "tclewmprobe", "1.0", "VALUE = 43\n")  # the file changed after the manifest
    res = _run([sys.executable, str(SCRIPT), "install", "--bundle", str(bundle), "--site", str(site)])
    assert res.returncode == 1 and "error: " in res.stderr and "sha256 differs" in res.stderr
    assert not site.exists()
    _manifest(bundle, [(probe, "tclewmprobe", "1.0", "tclewmprobe")], python_version="3.99")
    res = _run([sys.executable, str(SCRIPT), "install", "--bundle", str(bundle), "--site", str(site)])
    assert res.returncode == 1 and f"is for CPython 3.99, this is {HERE}" in res.stderr
    assert f"--python-version {HERE}" in res.stderr and not site.exists()
    res = _run(
        [sys.executable, str(SCRIPT), "install", "--bundle", str(tmp_path / "none"), "--site", str(site)]
    )
    assert res.returncode == 1 and "gpu_bundle.py build" in res.stderr


def test_build_refuses_a_folder_that_is_not_a_bundle_and_a_bad_python_version(tmp_path):
    (tmp_path / "notes.txt").write_text("keep me")
    res = _run([sys.executable, str(SCRIPT), "build", "--dest", str(tmp_path)])
    assert res.returncode == 1 and "is not a bundle" in res.stderr
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]  # nothing lost, nothing added
    res = _run(
        [sys.executable, str(SCRIPT), "build", "--dest", str(tmp_path / "b"), "--python-version", "312"]
    )
    assert res.returncode == 1 and "expected major.minor" in res.stderr and not (tmp_path / "b").exists()


# ----------------------------------------------------------------------------------------------
# end to end: needs PyPI once (pip download); pip's own cache makes a rerun cheap
# ----------------------------------------------------------------------------------------------
def _distribution_closure(roots: list[str]) -> list[md.Distribution]:
    """``roots`` and what they require here (markers evaluated), recursively."""
    from packaging.requirements import Requirement

    seen, todo, out = set(), list(roots), []
    while todo:
        name = re.sub(r"[-_.]+", "-", todo.pop()).lower()
        if name in seen:
            continue
        seen.add(name)
        dist = md.distribution(name)
        out.append(dist)
        for line in dist.requires or []:
            req = Requirement(line)
            if req.marker is None or req.marker.evaluate({"extra": ""}):
                todo.append(req.name)
    return out


def make_torch_numpy_venv(venv: Path) -> Path:
    """A virtual environment without system packages in which only torch, numpy and what they
    themselves require (sympy, jinja2, ...: what a GPU machine's torch also brings) can be imported.

    The cheapest honest way: not a copy of torch (hundreds of MB and minutes on shared cores) but a
    folder of symlinks to exactly those distributions' top-level entries (read from their RECORD) and
    their dist-info, on the venv's path through one ``.pth`` file. Anything else installed here,
    torchrl and MuJoCo among them, stays invisible. Returns the venv's python."""
    _run([sys.executable, "-m", "venv", str(venv)], timeout=300).check_returncode()
    linked = venv / "linked"
    linked.mkdir()
    for dist in _distribution_closure(["torch", "numpy"]):
        tops = {Path(str(f)).parts[0] for f in dist.files or [] if not str(f).startswith("..")}
        for top in sorted(tops - {"__pycache__"}):
            src = Path(dist.locate_file(top))
            if src.exists() and not top.endswith(".pth") and not (linked / top).exists():
                (linked / top).symlink_to(src)
    python = venv / "bin" / "python"
    purelib = _run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout
    (Path(purelib.strip()) / "linked_torch_numpy.pth").write_text(f"{linked}\n")
    return python


def _build(dest: Path, python_version: str) -> dict:
    res = _run(
        [sys.executable, str(SCRIPT), "build", "--dest", str(dest), "--python-version", python_version]
    )
    print(res.stdout)
    assert res.returncode == 0, res.stderr
    return json.loads((dest / "manifest.json").read_text())


def _python312() -> str | None:
    """A CPython 3.12 that runs here, if any (a pyenv shim on PATH may name one that is not selected)."""
    found = [
        shutil.which("python3.12"),
        *sorted(map(str, Path.home().glob(".pyenv/versions/3.12*/bin/python3.12"))),
    ]
    for cand in filter(None, found):
        res = subprocess.run(
            [cand, "-c", "import sys; print(sys.version_info[:2])"], capture_output=True, text=True
        )
        if res.returncode == 0 and res.stdout.strip() == "(3, 12)":
            return cand
    return None


@pytest.mark.slow
@pytest.mark.network
def test_gpu_check_runs_from_the_bundle_in_a_venv_with_only_torch_and_numpy(tmp_path):
    # the bundle a GPU machine gets (CPython 3.12) and the one for this interpreter, to run here
    # (torchrl's wheel is built per CPython version; the rest are the same files)
    for version in sorted({"3.12", HERE}):
        manifest = _build(tmp_path / f"bundle-{version}", version)
        total = manifest["total_bytes"]
        print(f"bundle for CPython {version}: {total / 2**20:.2f} MiB")
        assert total == sum(e["bytes"] for e in manifest["wheels"]) < 32 * 2**20
        assert {e["name"] for e in manifest["wheels"]} >= {"torchrl", "tensordict", "pyvers", "hoptorch"}
        assert not {"torch", "numpy", "mujoco", "dm-control"} & {e["name"] for e in manifest["wheels"]}
    bundle = tmp_path / f"bundle-{HERE}"
    # the GPU machines' bundle installs with a real CPython 3.12's pip, where one is here (no torch
    # needed to install; importing torchrl would need it)
    py312 = _python312()
    if py312 is None:
        print("no CPython 3.12 on this machine: the 3.12 bundle was built and sized, not installed")
    else:
        site312 = tmp_path / "site-3.12"
        res = _run(
            [
                str(py312),
                str(SCRIPT),
                "install",
                "--bundle",
                str(tmp_path / "bundle-3.12"),
                "--site",
                str(site312),
            ],
            env=_clean_env(),
        )
        assert res.returncode == 0, res.stdout + res.stderr
        assert len(list(site312.glob("torchrl/_torchrl.cpython-312-*.so"))) == 1
        assert {p.name.split("-")[0] for p in site312.glob("*.dist-info")} == {
            "torchrl",
            "tensordict",
            "pyvers",
            "hoptorch",
            "cloudpickle",
            "packaging",
        }

    python = make_torch_numpy_venv(tmp_path / "venv")
    env = _clean_env(PATH=f"{python.parent}{os.pathsep}{os.environ['PATH']}", MUJOCO_GL="egl")
    probe = (
        "import importlib.util as u, torch, numpy; print(sorted(m for m in ('torchrl', 'tensordict', "
        "'mujoco', 'dm_control', 'tclewm_rl', 'packaging') if u.find_spec(m)))"
    )
    res = _run(["python3", "-c", probe], env=env, cwd=tmp_path)
    assert res.returncode == 0 and res.stdout.strip() == "[]", res.stdout + res.stderr

    # the package's model, loss and planning parts import without a simulator (issue 42, must show)
    site = tmp_path / "site"
    res = _run(["python3", str(SCRIPT), "install", "--bundle", str(bundle), "--site", str(site)], env=env)
    assert res.returncode == 0, res.stderr
    code = (
        "import sys, tclewm_rl.modules, tclewm_rl.losses, tclewm_rl.planning, tclewm_rl.planning.mpc; "
        "print(sorted(m for m in ('mujoco', 'dm_control') if m in sys.modules))"
    )
    res = _run(["python3", "-c", code], env=env | {"PYTHONPATH": f"{ROOT}{os.pathsep}{site}"}, cwd=tmp_path)
    assert res.returncode == 0 and res.stdout.strip() == "[]", res.stderr[-3000:]

    out = tmp_path / "gpu-check"
    res = _run(
        ["bash", str(ROOT / "scripts" / "gpu_check.sh"), "--out", str(out)],
        env=env | {"TCLEWM_GPU_BUNDLE": str(bundle)},
        timeout=1200,
    )
    print(res.stdout[-6000:])
    assert res.returncode == 3, res.stdout[-3000:] + res.stderr[-3000:]  # 3: nothing failed, no CUDA device
    site_used = re.search(r"goes into (\S+)", res.stdout).group(1)
    assert not Path(site_used).exists()  # the temporary site folder is removed at exit
    summary = json.loads((out / "gpu_check.json").read_text())
    checks = summary["checks"]
    deps = checks["dependencies"]
    assert deps["status"] == "ok" and deps["versions"]["torch"]["from"] == "machine"
    assert {deps["versions"][d]["from"] for d in ("torchrl", "tensordict", "pyvers", "hoptorch")} == {
        "bundle"
    }
    assert deps["simulator"] == {"mujoco": None, "dm-control": None} and deps["cuda"]["devices"] == []
    for name in ("cpu_equals_cuda", "speed", "planning"):
        assert checks[name]["status"] == "skipped" and "no CUDA device" in checks[name]["why"], checks[name]
    assert (
        0 < checks["cpu_equals_cuda"]["cpu"]["loss_pred"] < 10
        and checks["cpu_equals_cuda"]["cpu"]["grad_norm"] > 0
    )
    assert {(p["kind"], p["batch"], p["precision"]) for p in checks["speed"]["points"]} == {
        ("wm", 2, "fp32"),
        ("bc", 2, "fp32"),
    }
    assert (
        checks["global_batchnorm"]["status"] == "skipped" and checks["global_batchnorm"]["gloo_cpu"] == "ok"
    )
    assert checks["planning"]["plan_diff"] <= 1e-3 and checks["planning"]["actor_state_on"] == ["cpu"]
    assert checks["simulator"]["status"] == "skipped" and "not installed" in checks["simulator"]["why"]
    assert summary["simulator_modules_imported"] == [] and summary["exit_code"] == 3
    md_text = (out / "gpu_check.md").read_text()
    assert "no CUDA device: CPU only" in md_text and "| 5. latent planning on the GPU | skipped |" in md_text
