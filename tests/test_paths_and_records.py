"""Issue 41, cases 1-4: every path a file names stays inside its folder (links followed, checked
again at the moment of use), tried as an attacker would. Each test builds the crafted file, runs the
real reader or script, and checks the refusal, that nothing was written outside its folder and
that nothing was lost."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

from tclewm_rl.cli import run
from tclewm_rl.errors import TclewmError, UnreadableFileError, UnsafeFileError
from tclewm_rl.experiments.archive import ARCHIVE_NAME, archive_stages, closed_stages, restore_stages
from tclewm_rl.experiments.stage_cache import DONE_NAME, StageCache

ROOT = Path(__file__).resolve().parents[1]


def _files(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (links not followed) and its bytes: what 'nothing lost' compares."""
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and not p.is_symlink()
    }


def _user_error(main, argv, capsys) -> str:
    """``run(main, argv)`` must end in ``error: ...`` and exit 1; returns the message."""
    with pytest.raises(SystemExit) as info:
        run(main, argv)
    assert info.value.code == 1
    # from "error: " on its last line (a progress bar may have drawn on stderr before it, unterminated)
    full = capsys.readouterr().err
    assert "Traceback" not in full, full
    last = full.strip().splitlines()[-1] if full.strip() else ""
    assert "error: " in last, full
    err = last[last.index("error: ") :] + "\n"
    assert err.startswith("error: "), err
    return err


# ----------------------------------------------------------------------------------------------
# 1. scripts/export_results.py follows every path of a run's results.json
# ----------------------------------------------------------------------------------------------
def _stage(root: Path, name: str, stage: str, outputs: dict) -> str:
    d = root / "stages" / name
    d.mkdir(parents=True)
    rec = {"stage": stage, "key": name.split("-")[1], "label": name, "config": {}, "inputs": {},
           "outputs": outputs, "seconds": 1.0, "finished": "2026-12-18T00:00:00Z", "machine": {}}  # fmt: skip
    (d / DONE_NAME).write_text(json.dumps(rec))
    return os.path.relpath(d, root)


def _eval_results(d: Path) -> None:
    recs = [{"task": "t0", "init_state": i, "success": i % 2 == 0} for i in range(4)]
    (d / "results.json").write_text(json.dumps({"config": {"tasks": ["t0"]}, "rollouts": recs}))


def _run_dir(tmp_path: Path, suite: str = "goal") -> Path:
    """A finished comparison's run directory (two arms, one suite, one seed each) that exports."""
    run_dir = tmp_path / "run"
    runs = {"collect": _stage(run_dir, "collect-00", "collect", {}), "eval": {}}
    for lab in ("raw", "tc"):
        rel = _stage(run_dir, f"eval-{lab}", "eval", {"results": "results.json"})
        _eval_results(run_dir / rel)
        runs["eval"][f"{lab}/seed0"] = rel
    comp = {"suites": [suite], "runs": {suite: runs}, "config": {},
            "variants": [{"label": "raw", "method": "raw"}, {"label": "tc", "method": "tc"}],
            "statistics": {"comparisons": [{"a": "tc", "b": "raw"}]}}  # fmt: skip
    (run_dir / "results.json").write_text(json.dumps(comp))
    return run_dir


def _export_main():
    import importlib.util

    spec = importlib.util.spec_from_file_location("export_results", ROOT / "scripts" / "export_results.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


@pytest.mark.parametrize(
    "attack", ["suite", "absolute-collect", "eval-path", "label-slash", "planning-group"]
)
def test_1_export_results_refuses_paths_that_leave_the_run_or_dest(tmp_path, capsys, attack):
    run_dir = _run_dir(tmp_path)
    # what an attacker points at: a finished-looking stage outside the run
    outside = tmp_path / "outside" / "evalstage"
    outside.mkdir(parents=True)
    (outside / DONE_NAME).write_text(json.dumps({"stage": "eval", "key": "x", "outputs": {}}))
    _eval_results(outside)
    comp = json.loads((run_dir / "results.json").read_text())
    runs = comp["runs"]["goal"]
    if attack == "suite":
        comp["suites"] = ["../../victim/x"]
        comp["runs"] = {"../../victim/x": runs}
    elif attack == "absolute-collect":
        runs["collect"] = str(outside)
    elif attack == "eval-path":
        runs["eval"]["tc/seed0"] = "../outside/evalstage"
    elif attack == "label-slash":
        runs["eval"]["../../victim/seed0"] = runs["eval"].pop("tc/seed0")
        comp["variants"][1]["label"] = "../../victim"
    elif attack == "planning-group":
        comp["planning"] = {"ks": [20], "groups": ["../../victim"], "runs": {"../../victim": {
            "baselines": runs["eval"]["tc/seed0"]}}, "by_k": {"20": {"comparisons": []}}}  # fmt: skip
    (run_dir / "results.json").write_text(json.dumps(comp))
    before = _files(tmp_path)
    dest = tmp_path / "results" / "exp"
    err = _user_error(_export_main(), [str(run_dir), str(dest)], capsys)
    assert "leads out of" in err or "not a name" in err, err
    assert not dest.exists() and not (tmp_path / "victim").exists()  # nothing written anywhere
    assert _files(tmp_path) == before  # and nothing lost


@pytest.mark.parametrize("suite", ["goal", "smoke/pick_place_bowl"])  # the single-task setting's strata
def test_1_export_results_still_exports_a_clean_run(tmp_path, suite):
    run_dir = _run_dir(tmp_path, suite)
    dest = tmp_path / "results" / "exp"
    assert _export_main()([str(run_dir), str(dest)]) == str(dest / "results.json")
    assert (dest / "rollouts" / suite / "tc-seed0.json").is_file()


# ----------------------------------------------------------------------------------------------
# 2. archives: a link at any component, a stage directory that links out, a file changed mid-copy
# ----------------------------------------------------------------------------------------------
def _archive(tmp_path: Path) -> tuple[Path, str]:
    root = tmp_path / "out"
    cache = StageCache(root)
    a = cache.run("demo", {"n": 1}, {}, lambda d, r: {"value": 1})
    (Path(a["dir"]) / "summary.json").write_text('{"value": 1}')
    arch = tmp_path / "arch"
    archive_stages(root, closed_stages(cache.graph), arch)
    return arch, f"demo-{a['key']}"


def _relist(arch: Path, name: str, rel: str, content: bytes) -> None:
    man = json.loads((arch / ARCHIVE_NAME).read_text())
    man["stages"][name]["files"][rel] = {"bytes": len(content), "sha256": hashlib.sha256(content).hexdigest()}
    (arch / ARCHIVE_NAME).write_text(json.dumps(man))


def test_2_an_archived_file_under_a_linked_folder_is_refused(tmp_path):
    arch, name = _archive(tmp_path)
    secret = tmp_path / "secret"
    secret.mkdir()
    (secret / "x.json").write_bytes(b'{"secret": 1}')
    (arch / "stages" / name / "sub").symlink_to(secret)
    _relist(arch, name, "sub/x.json", b'{"secret": 1}')
    new = tmp_path / "new"
    with pytest.raises(UnsafeFileError, match="symbolic link"):
        restore_stages(arch, new)
    assert not new.exists()


def test_2_an_archived_stage_directory_that_links_out_is_refused(tmp_path):
    arch, name = _archive(tmp_path)
    elsewhere = tmp_path / "elsewhere"
    os.replace(arch / "stages" / name, elsewhere)  # the stage's files, intact, but outside the archive
    (arch / "stages" / name).symlink_to(elsewhere)
    new = tmp_path / "new"
    with pytest.raises(UnsafeFileError, match="symbolic link"):
        restore_stages(arch, new)
    assert not new.exists()


def test_2_a_file_changed_between_its_check_and_its_copy_is_not_restored(tmp_path, monkeypatch):
    from tclewm_rl.experiments import archive

    arch, name = _archive(tmp_path)
    real_check = archive._check_archived_stage

    def check_then_change(root, n, entry):  # the race: the file changes right after its check
        files = real_check(root, n, entry)
        (root / "stages" / n / "summary.json").write_text('{"value": 666}')
        return files

    monkeypatch.setattr(archive, "_check_archived_stage", check_then_change)
    new = tmp_path / "new"
    with pytest.raises(UnreadableFileError, match="SHA-256"):
        restore_stages(arch, new)
    assert not (new / "stages" / name / DONE_NAME).exists()  # the stage is not restored...
    assert not (new / "stages" / name / "summary.json").exists()  # ...nor its changed file put in place


# ----------------------------------------------------------------------------------------------
# 3. datasets: a storage file that links out; memmaps read-only where the library only reads
# ----------------------------------------------------------------------------------------------
@pytest.fixture
def small_dataset(tmp_path):
    import sys

    sys.path.insert(0, str(ROOT / "tests" / "data"))
    from data_synth import make_episodes

    from tclewm_rl.data import DemoDataset

    ds = DemoDataset.create(
        tmp_path / "ds", capacity=200,
        info={"suite": "toy", "tasks": ["a", "b"], "env_config": {"image_size": 16, "control_hz": 20.0}},
    )  # fmt: skip
    ds.append_episodes(make_episodes(3, image_size=16), status="complete")
    return Path(ds.path)


def test_3_a_dataset_storage_file_linking_out_is_refused(small_dataset, tmp_path):
    from tclewm_rl.data import DatasetError, DemoDataset, export_mcap

    storage = small_dataset / "storage"
    target = storage / "action.memmap"
    victim = tmp_path / "victim.bin"
    victim.write_bytes(b"S" * target.stat().st_size)
    target.unlink()
    target.symlink_to(victim)
    for call in (
        lambda: DemoDataset.open(small_dataset),
        lambda: export_mcap(small_dataset, tmp_path / "x.mcap"),
    ):
        with pytest.raises(DatasetError, match="symbolic link"):
            call()
    assert not (tmp_path / "x.mcap").exists()
    assert victim.read_bytes() == b"S" * target.stat().st_size  # nothing written into it


def test_3_a_dataset_opened_for_reading_maps_its_files_read_only(small_dataset):
    from tclewm_rl.data import DemoDataset

    before = _files(small_dataset / "storage")
    ds = DemoDataset.open(small_dataset)
    ds.storage._storage["action"][0] = 7.0  # a bug in a reader (or a resume gone wrong) writing into the map
    assert _files(small_dataset / "storage") == before  # never reaches the file: mapped read-only
    # resuming a collection opens it writable, and only then may write
    assert DemoDataset.open(small_dataset, writable=True).storage._storage["action"].numpy().flags.writeable


# ----------------------------------------------------------------------------------------------
# 4. HDF5 import: external links, external storage and virtual datasets
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["external-storage", "external-link", "virtual"])
def test_4_hdf5_import_refuses_data_from_outside_the_file(tmp_path, kind):
    h5py = pytest.importorskip("h5py")
    import sys

    sys.path.insert(0, str(ROOT / "tests" / "data"))
    from test_hdf5_import import write_libero_file

    from tclewm_rl.data import import_hdf5, read_hdf5_demos

    path = write_libero_file(tmp_path / "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5")
    secret = tmp_path / "secret.raw"
    with h5py.File(path, "a") as f:
        obs = f["data/demo_0/obs"]
        n = obs["joint_states"].shape[0]
        del obs["joint_states"]
        if kind == "external-storage":
            secret.write_bytes(np.arange(n * 7, dtype=np.float64).tobytes())
            obs.create_dataset(
                "joint_states", shape=(n, 7), dtype=np.float64, external=[(str(secret), 0, n * 56)]
            )
        elif kind == "external-link":
            with h5py.File(tmp_path / "other.h5", "w") as g:
                g["js"] = np.zeros((n, 7))
            obs["joint_states"] = h5py.ExternalLink(str(tmp_path / "other.h5"), "/js")
        else:
            with h5py.File(tmp_path / "other.h5", "w") as g:
                g["js"] = np.zeros((n, 7))
            layout = h5py.VirtualLayout(shape=(n, 7), dtype=np.float64)
            layout[:] = h5py.VirtualSource(str(tmp_path / "other.h5"), "js", shape=(n, 7))
            obs.create_virtual_dataset("joint_states", layout)
    with pytest.raises(UnsafeFileError, match="joint_states") as info:
        read_hdf5_demos(path, image_size=16)
    assert isinstance(info.value, TclewmError)
    out = tmp_path / "imported"
    with pytest.raises(UnsafeFileError, match="joint_states"):
        import_hdf5([path], out, image_size=16)
    assert not (out / "manifest.json").exists()
