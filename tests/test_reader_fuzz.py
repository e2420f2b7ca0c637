"""Issue 41: every reader of a file the package trusts nothing about, fuzzed. Each file kind (dataset
manifest, memmap meta, stage record, archive manifest, planning records, results file, a comparison's
results read by the export, checkpoint dict) starts as a real file the package wrote, then is cut
short, has bytes flipped, has a value replaced by one of another type, or has a value nested very
deep. Every reader must then either read it or raise a user error (what ``cli.run`` prints as
``error: ...`` with exit 1: a :class:`~tclewm_rl.errors.TclewmError` or the ``ValueError`` /
``FileNotFoundError`` family), never another exception, never hang, and never write outside its
output folder.

Seeded and bounded: the default run tries a few cases of each mutation per kind (seconds); the
``slow`` run tries many more."""

from __future__ import annotations

import hashlib
import json
import random
import shutil
import signal
import sys
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import pytest
import torch

from tclewm_rl.cli import USER_ERRORS

ROOT = Path(__file__).resolve().parents[1]
MODES = ("truncate", "flip", "wrong-type", "deep")
FAST, SLOW = 3, 40  # cases per mode and kind
CASE_SECONDS = 20  # a reader that takes longer on a small file hangs


@contextmanager
def _deadline(seconds: int, what: str):
    def fail(*_):
        raise TimeoutError(f"{what} took longer than {seconds} s (a hang)")

    old = signal.signal(signal.SIGALRM, fail)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


# ----------------------------------------------------------------------------------------------
# mutations
# ----------------------------------------------------------------------------------------------
def _paths(value, prefix=()):
    """Every (path, value) inside a JSON value."""
    yield prefix, value
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _paths(v, (*prefix, i))


def _replace(value, path, new):
    if not path:
        return new
    value[path[0]] = _replace(value[path[0]], path[1:], new)
    return value


_OTHERS = [None, True, -1, 2**70, 1.5, float("nan"), "", "x/../..", "/etc/passwd", [], [1, 2], {}, {"a": [1]}]


def mutate(data: bytes, mode: str, rng: random.Random) -> bytes:
    """``data`` (a JSON file, one JSON value per line for .jsonl) changed the ``mode`` way."""
    if mode == "truncate":
        return data[: rng.randrange(len(data))]
    if mode == "flip":
        out = bytearray(data)
        for _ in range(rng.randint(1, 4)):
            out[rng.randrange(len(out))] = rng.randrange(256)
        return bytes(out)
    try:  # one JSON value (a pretty-printed file), else one per line (.jsonl)
        lines = [json.dumps(json.loads(data))]
    except ValueError:
        lines = data.decode().splitlines()
    i = rng.randrange(len(lines))
    value = json.loads(lines[i])
    path, _ = rng.choice(list(_paths(value)))
    if mode == "wrong-type":
        lines[i] = json.dumps(_replace(value, path, rng.choice(_OTHERS)))
    else:  # deep: spliced in as text (json cannot build what is too deep to parse)
        depth = rng.choice([200, 5_000, 100_000])
        deep = "[" * depth + "]" * depth
        lines[i] = json.dumps(_replace(value, path, "@@DEEP@@")).replace('"@@DEEP@@"', deep)
    return ("\n".join(lines) + "\n").encode()


def _snapshot(folder: Path, skip: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).digest()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and not p.is_symlink() and skip not in p.parents
    }


def fuzz(
    base: Path,
    target: Path,
    reader: Callable[[], object],
    out: Path,
    n: int,
    seed: int,
    *,
    fresh: bool = True,
    ignore: tuple[Path, ...] = (),
) -> dict:
    """Mutate ``target`` ``n`` times per mode and run ``reader`` on each (``out``: the only folder it
    may write, emptied first with ``fresh``); the outcomes counted. Nothing under ``base`` but
    ``out`` and ``target`` may change."""
    rng = random.Random(seed)
    original = target.read_bytes()
    outcomes = {"read": 0, "user error": 0}
    skip = [str(p.relative_to(base)) for p in (target, *ignore)]
    reader()  # the file as the package wrote it reads (else every mutation would be refused anyway)
    try:
        for mode in MODES:
            for case in range(n):
                target.write_bytes(mutate(original, mode, rng))
                if fresh and out.exists():
                    shutil.rmtree(out)
                before = {k: v for k, v in _snapshot(base, out).items() if k not in skip}
                what = f"{target.name} ({mode} #{case})"
                with _deadline(CASE_SECONDS, what):
                    try:
                        reader()
                        outcomes["read"] += 1
                    except USER_ERRORS as e:
                        assert str(e), what  # an error that says something
                        outcomes["user error"] += 1
                    except Exception as e:  # noqa: BLE001 - the test's point
                        pytest.fail(f"{what}: {type(e).__name__}: {e} (not an error: message)")
                after = {k: v for k, v in _snapshot(base, out).items() if k not in skip}
                changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))
                assert not changed, f"{what} wrote outside its output folder {out}: {changed}"
    finally:
        target.write_bytes(original)
    assert outcomes["user error"] > 0  # the mutations do reach the checks
    return outcomes


# ----------------------------------------------------------------------------------------------
# the real files
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """One real file of each kind, made by the package itself."""
    sys.path.insert(0, str(ROOT / "tests" / "data"))
    from data_synth import make_episodes

    from tclewm_rl.data import DemoDataset
    from tclewm_rl.experiments.archive import archive_stages, closed_stages
    from tclewm_rl.experiments.stage_cache import StageCache

    root = tmp_path_factory.mktemp("fuzz")
    ds = DemoDataset.create(
        root / "ds", capacity=100,
        info={"suite": "smoke", "tasks": ["a", "b"], "env_config": {"image_size": 16, "control_hz": 20.0}},
    )  # fmt: skip
    ds.append_episodes(make_episodes(2, image_size=16), status="complete")
    cache = StageCache(root / "run")
    a = cache.run("demo", {"n": 1}, {}, lambda d, r: {"data": "data", "n": [1, 2], "nested": {"x": "y.json"}})
    (Path(a["dir"]) / "summary.json").write_text('{"value": 1, "list": [1.5, "a"]}')
    archive_stages(root / "run", closed_stages(cache.graph), root / "arch")
    return {"root": root, "ds": root / "ds", "stage": Path(a["dir"]), "arch": root / "arch"}


@pytest.fixture(params=["fast", pytest.param("slow", marks=pytest.mark.slow)])
def n(request):
    return FAST if request.param == "fast" else SLOW


def test_fuzz_dataset_manifest(made, n):
    from tclewm_rl.data import DemoDataset, export_mcap

    out = made["root"] / "mcap-out"

    def read():
        DemoDataset.open(made["ds"])
        out.mkdir(exist_ok=True)
        export_mcap(made["ds"], out / "x.mcap")

    fuzz(made["root"], made["ds"] / "manifest.json", read, out, n, 1)


def test_fuzz_memmap_meta(made, n):
    from tclewm_rl.data import DemoDataset

    meta = made["ds"] / "storage" / "meta.json"
    fuzz(made["root"], meta, lambda: DemoDataset.open(made["ds"]), made["root"] / "nothing", n, 2)


def test_fuzz_stage_record(made, n):
    from tclewm_rl.experiments.stage_cache import StageCache, read_record

    run = made["root"] / "run"

    def read():  # the record alone, then the cache that trusts it (its --out is the only folder it writes)
        read_record(made["stage"] / "done.json", run)
        StageCache(run).run("demo", {"n": 1}, {}, lambda d, r: {"again": 1})

    done = made["stage"] / "done.json"
    keep = done.read_bytes()
    try:
        fuzz(made["root"], done, read, run, n, 3, fresh=False)
    finally:
        done.write_bytes(keep)


def test_fuzz_archive_manifest(made, n):
    from tclewm_rl.experiments.archive import ARCHIVE_NAME, restore_stages

    out = made["root"] / "restored"
    fuzz(made["root"], made["arch"] / ARCHIVE_NAME, lambda: restore_stages(made["arch"], out), out, n, 4)


def test_fuzz_archived_record(made, n):
    from tclewm_rl.experiments.archive import ARCHIVE_NAME, restore_stages

    name = made["stage"].name
    done, man_path = made["arch"] / "stages" / name / "done.json", made["arch"] / ARCHIVE_NAME
    man0, out = man_path.read_bytes(), made["root"] / "restored"

    def read():  # the manifest's digest follows the damaged record: only the record's own checks stand
        man = json.loads(man0)
        digest = hashlib.sha256(done.read_bytes()).hexdigest()
        man["stages"][name]["files"]["done.json"] = {"bytes": done.stat().st_size, "sha256": digest}
        man_path.write_text(json.dumps(man))
        restore_stages(made["arch"], out)

    try:  # the reader itself rewrites the manifest: that one change is allowed
        fuzz(made["root"], done, read, out, n, 5, ignore=(man_path,))
    finally:
        man_path.write_bytes(man0)


def test_fuzz_planning_records(tmp_path, n):
    from tclewm_rl.planning.protocol import RECORDS_NAME, PlanConfig, read_records, record_settings

    settings = record_settings(PlanConfig(suite="smoke", methods=["noop"]))
    rec = {"task": "t", "init_state": 0, "t0": 3, "k": 8, "method": "noop", "success": True, "steps": 8,
           "solved_at_start": False, "wall_s": 0.5}  # fmt: skip
    path = tmp_path / RECORDS_NAME
    lines = [{"settings": settings}, rec, {**rec, "init_state": 1}]
    path.write_text("".join(json.dumps(x) + "\n" for x in lines))

    def read():
        for r in read_records(path, settings).values():
            int(r["k"]), str(r["task"]), int(r["init_state"]), bool(r["success"])  # what the protocol uses

    fuzz(tmp_path, path, read, tmp_path / "nothing", n, 6)


def test_fuzz_results_file(tmp_path, n):
    from tclewm_rl.analysis.results_files import load_results, marked_block

    exp = next(p for p in sorted((ROOT / "results").iterdir()) if (p / "results.json").is_file())
    shutil.copytree(exp, tmp_path / exp.name)

    def read():  # what scripts/readme_tables.py does with it
        marked_block(load_results(tmp_path / exp.name))

    fuzz(tmp_path, tmp_path / exp.name / "results.json", read, tmp_path / "nothing", n, 7)


def test_fuzz_comparison_results_read_by_the_export(tmp_path, n):
    from test_paths_and_records import _run_dir

    from tclewm_rl.analysis.results_files import export_comparison

    run_dir = _run_dir(tmp_path)
    dest = tmp_path / "dest"
    fuzz(tmp_path, run_dir / "results.json", lambda: export_comparison(run_dir, dest), dest, n, 8)
    evaluation = run_dir / "stages" / "eval-tc" / "results.json"
    fuzz(tmp_path, evaluation, lambda: export_comparison(run_dir, dest), dest, n, 9)


def _tiny_wm_checkpoint(path: Path) -> dict:
    from tclewm_rl.checkpoints import WM_CHECKPOINT_FORMAT, build_world_model, save_checkpoint
    from tclewm_rl.modules.presets import EncoderConfig, PredictorConfig, WorldModelConfig

    mc = WorldModelConfig(
        EncoderConfig(image_size=16, patch_size=8, width=16, depth=1, heads=2, latent_dim=16, proj_hidden=32),
        PredictorConfig(depth=1, heads=2, dim_head=8, mlp_dim=32, proj_hidden=32),
    )
    wm = build_world_model(mc, torch.zeros(28), torch.ones(28))
    state = {"format": WM_CHECKPOINT_FORMAT, "step": 1, "train_config": {}, "model_config": mc.to_dict(),
             "world_model": wm.state_dict(), "dataset": {"path": "x"},
             "action_stats": {"mean": [0.0] * 28, "std": [1.0] * 28}}  # fmt: skip
    save_checkpoint(path, state)
    return state


def test_fuzz_checkpoint_dict(tmp_path, n):
    from tclewm_rl.checkpoints import load_world_model

    path = tmp_path / "wm.pt"
    state = _tiny_wm_checkpoint(path)
    load_world_model(path)  # the real file loads
    original = path.read_bytes()
    plain = json.loads(json.dumps({k: v for k, v in state.items() if k != "world_model"}))
    rng = random.Random(10)
    outcomes = {"read": 0, "user error": 0}
    for case in range(len(MODES) * n):
        bad = tmp_path / f"bad{case}.pt"
        mode = MODES[case % len(MODES)]
        if mode == "truncate":
            bad.write_bytes(original[: rng.randrange(len(original))])
        elif mode == "flip":
            data = bytearray(original)
            for _ in range(rng.randint(1, 8)):
                data[rng.randrange(len(data))] = rng.randrange(256)
            bad.write_bytes(bytes(data))
        else:  # the dict: a field of another type or missing, or a value nested deep
            mutated = json.loads(json.dumps(plain))
            p, _ = rng.choice(list(_paths(mutated))[1:])
            if mode == "deep":
                # as deep as torch.save can write (it recurses): beyond what any checkpoint holds
                _replace(mutated, p, json.loads("[" * 150 + "]" * 150))
            elif rng.random() < 0.3:
                parent = mutated
                for k in p[:-1]:
                    parent = parent[k]
                del parent[p[-1]]
            else:
                _replace(mutated, p, rng.choice(_OTHERS))
            torch.save({**mutated, "world_model": state["world_model"]}, bad)
        with _deadline(CASE_SECONDS, f"checkpoint case {case} ({mode})"):
            try:
                load_world_model(bad)
                outcomes["read"] += 1
            except USER_ERRORS:
                outcomes["user error"] += 1
            except Exception as e:  # noqa: BLE001 - the test's point
                pytest.fail(
                    f"checkpoint case {case} ({mode}): {type(e).__name__}: {e} (not an error: message)"
                )
    assert outcomes["user error"] > 0
