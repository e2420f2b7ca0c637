"""World-model training end to end on a small synthetic dataset in the real on-disk format."""

import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tclewm_rl import keys
from tclewm_rl.data import DemoDataset
from tclewm_rl.trainers.common import NonFiniteLossError
from tclewm_rl.trainers.world_model import TrainWMConfig, load_world_model, train_world_model

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, make_square_dataset) -> Path:
    return make_square_dataset(tmp_path_factory.mktemp("wm") / "data")


def _cfg(data: Path, out: Path, **kw) -> TrainWMConfig:
    base = dict(data=str(data), out=str(out), steps=6, batch_size=4, num_directions=64, log_every=1,
                val_every=3, val_batches=1, ckpt_every=3, progress=False, collect_if_missing=False,
                precision="fp32")  # fmt: skip
    return TrainWMConfig.from_preset("cpu", **{**base, **kw})


def test_train_writes_checkpoint_summary_and_logs(dataset, tmp_path):
    summary = train_world_model(_cfg(dataset, tmp_path / "run", method="tc"))
    assert summary["steps"] == 6
    assert {"loss_pred", "loss_sigreg", "var_persistent", "var_residual"} <= set(summary["final_train"])
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["method"] == "tc"
    scalars = list((tmp_path / "run" / "logs").rglob("train/loss_pred.csv"))
    assert scalars and len(scalars[0].read_text().splitlines()) == 6
    wm, meta = load_world_model(tmp_path / "run")
    assert meta["step"] == 6 and meta["train_config"]["method"] == "tc"
    td = DemoDataset.open(dataset).episode(0)[:4].unsqueeze(0)  # [1, T=4]
    td = td.select(keys.PIXELS_AGENTVIEW, keys.PIXELS_WRIST).set(keys.ACTION, torch.zeros(1, 4, 28))
    with torch.no_grad():
        out = wm(td)
    assert out[keys.LATENT].shape[:2] == (1, 4)


def test_resume_continues_identically(dataset, tmp_path):
    # Bit-identical resume needs a fixed thread count: the default thread governor follows the
    # free cores, and another thread count sums floats in another order (tclewm_rl.threads).
    straight = tmp_path / "straight"
    staged = tmp_path / "staged"
    train_world_model(_cfg(dataset, straight, threads=1))
    train_world_model(_cfg(dataset, staged, stop_after=3, threads=1))
    assert torch.load(staged / "checkpoint.pt", weights_only=False)["step"] == 3
    train_world_model(_cfg(dataset, staged, resume=True, threads=1))
    a = torch.load(straight / "checkpoint.pt", weights_only=False)["world_model"]
    b = torch.load(staged / "checkpoint.pt", weights_only=False)["world_model"]
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_existing_run_needs_resume_or_overwrite(dataset, tmp_path):
    train_world_model(_cfg(dataset, tmp_path / "run", steps=1))
    with pytest.raises(FileExistsError, match="--resume"):
        train_world_model(_cfg(dataset, tmp_path / "run", steps=1))
    with pytest.raises(ValueError, match="different config"):
        train_world_model(_cfg(dataset, tmp_path / "run", steps=2, lr=1e-2, resume=True))


def test_bad_datasets_are_refused(tmp_path, make_square_dataset):
    small = make_square_dataset(tmp_path / "small", size=32, episodes=4)
    with pytest.raises(ValueError, match="--image-size 64"):
        train_world_model(_cfg(small, tmp_path / "r1"))
    with pytest.raises(FileNotFoundError, match="collect_demos.py"):
        train_world_model(_cfg(tmp_path / "nothing", tmp_path / "r2"))


def test_non_finite_loss_stops_without_checkpoint(tmp_path, make_square_dataset):
    bad = make_square_dataset(tmp_path / "bad", episodes=4, bad=True)
    with pytest.raises(NonFiniteLossError, match="step 0"):
        train_world_model(_cfg(bad, tmp_path / "run"))
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_method_window_validation():
    with pytest.raises(ValueError, match="W = 1"):
        TrainWMConfig(window=1)
    with pytest.raises(ValueError, match="num_frames"):
        TrainWMConfig(window=8)


def test_cli_end_to_end_and_unknown_option(dataset, tmp_path):
    cmd = [sys.executable, str(ROOT / "examples" / "train_wm.py"), "--data", str(dataset), "--out",
           str(tmp_path / "cli"), "--steps", "2", "--batch-size", "4", "--num-directions", "32",
           "--no-progress", "--method", "raw", "--precision", "fp32"]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert (tmp_path / "cli" / "checkpoint.pt").exists()
    res = subprocess.run([*cmd, "--stpes", "3"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 1 and "error: unrecognized arguments: --stpes 3" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr  # one line, not the usage block


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_torchrun_two_ranks_gloo(dataset, tmp_path):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-addr",
           "127.0.0.1", "--master-port", str(_free_port()), str(ROOT / "examples" / "train_wm.py"),
           "--data", str(dataset),
           "--out", str(tmp_path / "ddp"), "--steps", "2", "--batch-size", "8", "--num-directions", "32",
           "--no-progress", "--precision", "fp32", "--threads", "1"]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((tmp_path / "ddp" / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["steps"] == 2


def test_long_clips_keep_predictor_context(dataset, tmp_path):
    # The W = 8 ablation: clips of T = 8 frames, TC window 8, predictor context still h = 3.
    summary = train_world_model(_cfg(dataset, tmp_path / "w8", steps=1, num_frames=8, window=8, frame_skip=2))
    assert summary["steps"] == 1
    _, meta = load_world_model(tmp_path / "w8")
    assert meta["model_config"]["predictor"]["history"] == 3


def test_fast_step_equals_the_eager_step(dataset, tmp_path):
    # Issue 12: from the same weights and batches the fast step (fused AdamW, diagnostics skipped
    # on unlogged steps) gives the eager step's losses and weights up to float rounding.
    from tclewm_rl.trainers.world_model import WorldModelTrainer

    ds = DemoDataset.open(dataset)
    runs = {}
    for fast in (False, True):
        tr = WorldModelTrainer(_cfg(dataset, tmp_path / str(fast), fast=fast), ds)
        w0 = {k: v.clone() for k, v in tr.world_model.state_dict().items()}
        torch.manual_seed(5)
        batches = [tr.train_sampler.sample() for _ in range(3)]
        outs = [tr.update(b, diagnostics=not fast or i == 2) for i, b in enumerate(batches)]
        runs[fast] = (outs, tr.world_model.state_dict(), tr)
    (eager, w_eager, tr_e), (fast, w_fast, tr_f) = runs[False], runs[True]
    assert tr_f.optimizer.defaults.get("fused") and not tr_e.optimizer.defaults.get("fused")
    assert "var_residual" not in fast[0].keys() and "var_residual" in fast[2].keys()
    for a, b in zip(eager, fast):
        for k in ("loss_pred", "loss_sigreg", "grad_norm"):
            torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(eager[2]["var_residual"], fast[2]["var_residual"], rtol=1e-4, atol=1e-6)
    # Adam moves a weight whose gradient is ~0 by up to lr on float rounding alone, so compare the
    # two updates as a whole: they agree to ~1e-4 of their size (a different maths would be ~1).
    diff = sum((w_eager[k].double() - w_fast[k].double()).square().sum() for k in w_eager)
    step = sum((w_eager[k].double() - w0[k].double()).square().sum() for k in w_eager)
    assert step > 0 and (diff / step).sqrt() < 1e-2


def test_first_step_time_is_reported_apart(dataset, tmp_path):
    summary = train_world_model(_cfg(dataset, tmp_path / "run", steps=3))
    assert summary["warmup_s"] > 0 and summary["steps_per_s"] > 0 and summary["fast"] is True
    assert "var_residual" in summary["final_train"]  # the last step logs its diagnostics


def test_a_failing_compile_falls_back_to_eager_with_one_warning(dataset, tmp_path, monkeypatch, caplog):
    from tclewm_rl.trainers.world_model import WorldModelTrainer

    def broken_compile(fn, **kw):
        def run(*a, **k):
            raise RuntimeError("no compiler here")

        return run

    monkeypatch.setattr(torch, "compile", broken_compile)
    ds = DemoDataset.open(dataset)
    outs = {}
    for comp in (False, True):
        tr = WorldModelTrainer(_cfg(dataset, tmp_path / str(comp), compile=comp), ds)
        torch.manual_seed(5)
        with caplog.at_level("WARNING"):
            outs[comp] = [tr.update(tr.train_sampler.sample()) for _ in range(2)]
    assert sum("torch.compile failed" in r.getMessage() for r in caplog.records) == 1
    assert tr._compiled is False and tr.warmup_s > 0
    for a, b in zip(outs[False], outs[True]):
        torch.testing.assert_close(a["loss_pred"], b["loss_pred"])
