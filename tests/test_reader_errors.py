"""Issue 41, cases 9-15: a damaged file is an ``error: ...`` with exit 1 (or a typed library error),
never a traceback: deep JSON, manifests of the wrong shape, bad planning records, malformed
weights-only checkpoints, an --out that is a file, unknown tasks under --plan, the class an unsafe
storage names, and dtypes resolved from an allow-list only."""

from __future__ import annotations

import importlib.util
import json
import re
import sys
from pathlib import Path

import pytest
import torch

from tclewm_rl.cli import run
from tclewm_rl.errors import TclewmError, UnreadableFileError, UnsafeFileError

ROOT = Path(__file__).resolve().parents[1]
DEEP = "[" * 100_000 + "]" * 100_000  # deeper than Python's recursion limit


def _main(path: str):
    spec = importlib.util.spec_from_file_location(Path(path).stem + "_under_test", ROOT / path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def _error(path: str, argv: list[str], capsys) -> str:
    """``path``'s ``main(argv)`` through ``cli.run``: ``error: ...`` on stderr, exit 1, no traceback."""
    with pytest.raises(SystemExit) as info:
        run(_main(path), argv)
    assert info.value.code == 1
    # from "error: " on its last line (a progress bar may have drawn on stderr before it, unterminated)
    full = capsys.readouterr().err
    assert "Traceback" not in full, full
    last = full.strip().splitlines()[-1] if full.strip() else ""
    assert "error: " in last, full
    err = last[last.index("error: ") :] + "\n"
    assert err.startswith("error: ") and "Traceback" not in err, err
    return err


@pytest.fixture
def small_dataset(tmp_path):
    sys.path.insert(0, str(ROOT / "tests" / "data"))
    from data_synth import make_episodes

    from tclewm_rl.data import DemoDataset

    ds = DemoDataset.create(
        tmp_path / "ds", capacity=200,
        info={"suite": "smoke", "tasks": ["a", "b"], "env_config": {"image_size": 16, "control_hz": 20.0}},
    )  # fmt: skip
    ds.append_episodes(make_episodes(3, image_size=16), status="complete")
    return Path(ds.path)


# ----------------------------------------------------------------------------------------------
# 9. JSON nested very deep
# ----------------------------------------------------------------------------------------------
def _archive(tmp_path: Path) -> tuple[Path, str]:
    from tclewm_rl.experiments.archive import archive_stages, closed_stages
    from tclewm_rl.experiments.stage_cache import StageCache

    cache = StageCache(tmp_path / "out")
    a = cache.run("demo", {"n": 1}, {}, lambda d, r: {"value": 1})
    archive_stages(tmp_path / "out", closed_stages(cache.graph), tmp_path / "arch")
    return tmp_path / "arch", f"demo-{a['key']}"


@pytest.mark.parametrize("which", ["archive.json", "done.json"])
def test_9_deep_json_in_an_archive_is_an_unreadable_file(tmp_path, which):
    import hashlib

    from tclewm_rl.experiments.archive import ARCHIVE_NAME, restore_stages

    arch, name = _archive(tmp_path)
    if which == "archive.json":
        (arch / ARCHIVE_NAME).write_text(DEEP)
    else:
        done = arch / "stages" / name / "done.json"
        done.write_text('{"outputs": ' + DEEP + "}")
        man = json.loads((arch / ARCHIVE_NAME).read_text())
        digest = hashlib.sha256(done.read_bytes()).hexdigest()
        man["stages"][name]["files"]["done.json"] = {"bytes": done.stat().st_size, "sha256": digest}
        (arch / ARCHIVE_NAME).write_text(json.dumps(man))
    with pytest.raises(UnreadableFileError, match="deeper than"):
        restore_stages(arch, tmp_path / "new")
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("reader", ["export_mcap", "export_lerobot", "train_wm"])
def test_9_a_deep_dataset_manifest_is_an_error(small_dataset, tmp_path, capsys, reader):
    (small_dataset / "manifest.json").write_text('{"format": "tclewm-demos", "x": ' + DEEP + "}")
    if reader == "train_wm":
        err = _error(
            "examples/train_wm.py", ["--data", str(small_dataset), "--out", str(tmp_path / "wm")], capsys
        )
        assert "deeper than" in err
        return
    from tclewm_rl.data import DatasetError, export_lerobot, export_mcap

    call = {
        "export_mcap": lambda: export_mcap(small_dataset, tmp_path / "x.mcap"),
        "export_lerobot": lambda: export_lerobot(small_dataset, tmp_path / "lr", progress=False),
    }[reader]
    with pytest.raises(DatasetError, match="deeper than"):
        call()


def test_9_readme_tables_refuses_deep_json(tmp_path, capsys):
    (tmp_path / "exp").mkdir()
    (tmp_path / "exp" / "results.json").write_text(DEEP)
    assert "deeper than" in _error("scripts/readme_tables.py", [str(tmp_path / "exp")], capsys)


def test_9_every_json_the_package_reads_goes_through_the_bounded_reader():
    """``json.load``/``json.loads`` only in safe_io (``json.loads(json.dumps(x))``, a deep copy of the
    package's own values, excepted): every file is read by ``read_json`` / ``parse_json``. Scripts
    that run without the package (stdlib only, e.g. scripts/gpu_bundle.py) are not its readers."""
    found = []
    for f in sorted([*(ROOT / "tclewm_rl").rglob("*.py"), *(ROOT / "examples").glob("*.py"),
                     *(ROOT / "scripts").glob("*.py")]):  # fmt: skip
        if f.name == "safe_io.py" or (f.parent.name == "scripts" and "tclewm_rl" not in f.read_text()):
            continue
        for i, line in enumerate(f.read_text().splitlines(), 1):
            if re.search(r"json\.loads?\((?!json\.dumps)", line.split("#", 1)[0]):
                found.append(f"{f.relative_to(ROOT)}:{i}")
    assert found == [], f"read JSON with tclewm_rl.safe_io.read_json / parse_json: {found}"


# ----------------------------------------------------------------------------------------------
# 10. a manifest of the wrong shape
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "damage, field",
    [
        ("list", "top level"),
        ("episodes", "episodes"),
        ("capacity", "capacity"),
        ("lengths", "episodes.lengths"),
    ],
)
def test_10_a_manifest_of_the_wrong_shape_names_the_field(small_dataset, damage, field):
    from tclewm_rl.data import DatasetError, DemoDataset

    m = json.loads((small_dataset / "manifest.json").read_text())
    if damage == "list":
        m = [1, 2]
    elif damage == "episodes":
        m["episodes"] = [1, 2]
    elif damage == "capacity":
        m["capacity"] = "200"
    else:
        m["episodes"]["lengths"] = ["20", None]
    (small_dataset / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=re.escape(field)) as info:
        DemoDataset.open(small_dataset)
    assert "manifest" in str(info.value) and "expected" in str(info.value)


# ----------------------------------------------------------------------------------------------
# 11. planning records that are not records
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("line", ["[1, 2]", '{"task": "x"}', '"just a string"', '{"k": "8", "task": 3}'])
def test_11_a_records_line_that_is_not_a_record_is_an_error(tmp_path, capsys, line):
    from tclewm_rl.planning.protocol import RECORDS_NAME, PlanConfig, record_settings

    out = tmp_path / "plan"
    out.mkdir()
    base = dict(suite="smoke", tasks=["pick_place_bowl"], ks=[8], pairs_per_task=1, methods=["noop"])
    settings = record_settings(PlanConfig(**base, out=str(out)))
    (out / RECORDS_NAME).write_text(json.dumps({"settings": settings}) + "\n" + line + "\n")
    before = (out / RECORDS_NAME).read_bytes()
    argv = ["--suite", "smoke", "--tasks", "pick_place_bowl", "--ks", "8", "--pairs-per-task", "1",
            "--methods", "noop", "--out", str(out), "--resume"]  # fmt: skip
    err = _error("examples/plan.py", argv, capsys)
    assert "line 2" in err and RECORDS_NAME in err
    assert (out / RECORDS_NAME).read_bytes() == before


# ----------------------------------------------------------------------------------------------
# 12. weights-only but malformed checkpoints
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("content", ["no-config", "bad-config", "bad-stats"])
def test_12_a_malformed_world_model_checkpoint_is_an_error(tmp_path, capsys, content):
    from tclewm_rl.checkpoints import WM_CHECKPOINT_FORMAT

    state = {"format": WM_CHECKPOINT_FORMAT, "step": 1, "train_config": {}, "dataset": None,
             "model_config": {"nonsense": 1}, "action_stats": {"mean": [0.0] * 28, "std": [1.0] * 28},
             "world_model": {}}  # fmt: skip
    if content == "no-config":
        del state["model_config"]
    elif content == "bad-stats":
        from tclewm_rl.modules.presets import WorldModelConfig  # noqa: F401 - a real config, bad stats

        state["model_config"] = {}
        state["action_stats"] = {"mean": "zero", "std": None}
    ckpt = tmp_path / "wm.pt"
    torch.save(state, ckpt)
    argv = ["--wm-checkpoint", str(ckpt), "--suite", "smoke", "--tasks", "pick_place_bowl", "--ks", "8",
            "--pairs-per-task", "1", "--out", str(tmp_path / "plan")]  # fmt: skip
    err = _error("examples/plan.py", argv, capsys)
    assert str(ckpt) in err and "checkpoint" in err


def test_12_a_bc_checkpoint_without_its_policy_is_an_error(tmp_path, capsys):
    from tclewm_rl.checkpoints import BC_CHECKPOINT_FORMAT

    ckpt = tmp_path / "bc.pt"
    torch.save({"format": BC_CHECKPOINT_FORMAT, "step": 3, "train_config": {}}, ckpt)
    argv = ["--policy", str(ckpt), "--suite", "smoke", "--out", str(tmp_path / "ev")]
    err = _error("examples/evaluate.py", argv, capsys)
    assert "'policy'" in err and str(ckpt) in err


# ----------------------------------------------------------------------------------------------
# 14. --out a file; unknown tasks under --plan; the class an unsafe storage names
# ----------------------------------------------------------------------------------------------
def test_14_an_out_that_is_a_file_is_said_so(tmp_path, capsys):
    out = tmp_path / "taken"
    out.write_text("a file, not a folder")
    argv = ["--suite", "smoke", "--tasks", "pick_place_bowl", "--ks", "8", "--pairs-per-task", "1",
            "--methods", "noop", "--out", str(out)]  # fmt: skip
    err = _error("examples/plan.py", argv, capsys)
    assert "Errno" not in err and "not a folder" in err and str(out) in err
    assert out.read_text() == "a file, not a folder"


def test_14_compare_refuses_an_unknown_task_before_listing_or_creating_stages(tmp_path, capsys):
    out = tmp_path / "cmp"
    argv = ["--suite", "smoke", "--tasks", "nosuchtask", "--plan", "--out", str(out)]
    err = _error("examples/compare.py", argv, capsys)
    assert "nosuchtask" in err and "pick_place_bowl" in err  # what is wrong, and the valid names
    assert not (out / "stages").exists()


def test_14_an_unsafe_storage_names_the_class_it_holds(tmp_path):
    from tensordict import TensorDict

    from tclewm_rl.safe_io import load_memmap

    TensorDict({"x": torch.zeros(2)}, [2]).memmap(tmp_path / "td")
    meta = json.loads((tmp_path / "td" / "meta.json").read_text())
    meta["_type"] = "<class 'tensordict.tensorclass.NonTensorStack'>"
    meta["_class"] = "tensordict:TensorDict"
    (tmp_path / "td" / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(UnsafeFileError, match="describes a tensordict.tensorclass.NonTensorStack"):
        load_memmap(tmp_path / "td")


# ----------------------------------------------------------------------------------------------
# 15. dtypes from an allow-list, never getattr(torch, name)
# ----------------------------------------------------------------------------------------------
def test_15_no_dtype_is_resolved_with_getattr_on_torch():
    found = []
    for f in sorted([*(ROOT / "tclewm_rl").rglob("*.py"), *(ROOT / "examples").glob("*.py")]):
        for i, line in enumerate(f.read_text().splitlines(), 1):
            code = line.split("#", 1)[0]
            if re.search(r"getattr\(\s*torch\s*,", code) and "``" not in code:
                found.append(f"{f.relative_to(ROOT)}:{i}")
    assert found == [], f"resolve dtypes with tclewm_rl.safe_io.torch_dtype instead: {found}"


def test_15_a_layout_naming_a_function_for_a_dtype_is_refused():
    from tensordict import TensorDict

    from tclewm_rl.collectors.demos import pad_privileged
    from tclewm_rl.modules.policy import FlowMatchingPolicy

    ep = TensorDict({}, [3])
    with pytest.raises(UnreadableFileError, match="'load' is not a torch dtype"):
        pad_privileged(ep, {"obj": {"shape": [3], "dtype": "load"}})
    with pytest.raises(TclewmError, match="not a torch dtype"):
        FlowMatchingPolicy(None, None, token_dtype="load")
