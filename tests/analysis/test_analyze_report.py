"""examples/analyze.py and tclewm_rl.analysis.report end to end: a tiny synthetic dataset in the real
on-disk format, two world models (raw, tc) trained for 2 steps by the real trainer."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from tclewm_rl import keys
from tclewm_rl.analysis.report import (
    ReportConfig,
    analyze_checkpoints,
    attention_frames,
    encode_frames,
    load_encoder,
    select_episodes,
)
from tclewm_rl.analysis.variance import variance_allocation
from tclewm_rl.data import DemoDataset
from tclewm_rl.losses.sigreg import ep_null_mean
from tclewm_rl.trainers.world_model import TrainWMConfig, train_world_model

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "examples" / "analyze.py"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
LEN = 32


def _episode(task: int, size: int, gen: torch.Generator, *, proprio=True, grasp=True) -> TensorDict:
    # A square drifting across the image with a brightness ramp; the robot quantities are functions
    # of what is drawn (position -> ee, brightness -> gripper, both -> joints), so they are decodable.
    n = LEN
    start = torch.randint(0, size - 10, (2,), generator=gen).float()
    vel = torch.rand(2, generator=gen) * 1.2 - 0.6
    t = torch.arange(n).float()
    pos = (start + vel * t[:, None] + 2 * torch.sin(t[:, None] / 5)).clamp(0, size - 10)  # [n, 2]
    bright = 0.35 + 0.6 * (t / (n - 1)) ** (1.0 + task)  # [n]
    px = torch.full((n, 3, size, size), 20, dtype=torch.uint8)
    for i in range(n):
        y, x = pos[i].round().long().tolist()
        px[i, task % 3, y : y + 10, x : x + 10] = int(255 * bright[i])
        px[i, :, y + 3 : y + 7, x + 3 : x + 7] = 255
    td = {
        keys.ACTION: torch.rand(n, 7, generator=gen) * 2 - 1,
        keys.TASK_ID: torch.full((n,), task, dtype=torch.long),
        keys.PIXELS_AGENTVIEW: px,
        keys.PIXELS_WRIST: px.flip(-1),
        (keys.NEXT, keys.DONE): torch.arange(n).eq(n - 1).unsqueeze(-1),
    }
    if proprio:
        feats = torch.stack([pos[:, 0] / size, pos[:, 1] / size, bright], -1)  # [n, 3]
        td[keys.EE_POS] = feats @ torch.tensor([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 0.2]])
        td[keys.GRIPPER_QPOS] = 0.04 * torch.stack([bright, bright], -1)
        td[keys.JOINT_POS] = torch.sin(feats @ torch.randn(3, 7, generator=gen))
    if grasp:
        td[(keys.NEXT, keys.GRASPED)] = (bright > 0.7).unsqueeze(-1)
    return TensorDict(td, [n])


def make_dataset(path: Path, *, size: int = 64, episodes: int = 12, **kw) -> Path:
    gen = torch.Generator().manual_seed(0)
    ds = DemoDataset.create(path, capacity=episodes * LEN, info={"suite": "synthetic"}, val_fraction=0.2)
    ds.append_episodes(
        [_episode(i % 2, size, gen, **kw) for i in range(episodes)],
        episode_info=[{"task": f"task_{i % 2}"} for i in range(episodes)],
    )
    return path


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("analyze")
    data = make_dataset(root / "data")
    ckpts = []
    for method in ("raw", "tc"):
        cfg = TrainWMConfig.from_preset(
            "cpu", data=str(data), out=str(root / method), method=method, steps=2, batch_size=4,
            num_directions=32, val_every=0, logger="none", progress=False, collect_if_missing=False,
            precision="fp32",
        )  # fmt: skip
        train_world_model(cfg)
        ckpts.append(root / method)
    return root, data, ckpts


def _run(*args):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True, timeout=240, env=env
    )


def test_cli_end_to_end_report(setup, tmp_path):
    root, data, (raw, tc) = setup
    out = tmp_path / "rep"
    res = _run("--checkpoint", raw, "--checkpoint", tc, "--data", data, "--out", out, "--no-progress",
               "--ep-num-proj", "64", "--attention-episodes", "2", "--threads", "1")  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["format"] == "tclewm-rl/analysis-report/2"
    assert rep["labels"] == ["raw", "tc"] and rep["delta"] == {"a": "raw", "b": "tc"}
    assert rep["checkpoints"]["tc"]["method"] == "tc" and rep["checkpoints"]["raw"]["step"] == 2
    assert rep["data"]["frames"] == 12 * LEN and not rep["data"]["subsampled"]
    assert rep["data"]["tasks"] == {"0": "task_0", "1": "task_1"}
    keys_ = {m["key"] for m in rep["metrics"]}
    for lab in ("raw", "tc"):
        s = rep["scalars"][lab]
        assert keys_ == set(s)
        for k in ("variance/consecutive/var_residual", "variance/training_stride/var_residual",
                  "attribution/trajectory", "decodability/ee/state", "decodability/gripper/acceleration",
                  "decodability/joints/velocity", "ep/loss_1e2", "norms/dim_normalised_mean"):  # fmt: skip
            assert isinstance(s[k], float), (lab, k)
        va = rep["details"][lab]["variance_allocation"]
        assert va["consecutive"]["frame_skip"] == 1 and va["training_stride"]["frame_skip"] == 4
        assert va["consecutive"]["var_total"] == pytest.approx(
            va["consecutive"]["var_mean"] + va["consecutive"]["var_residual"], rel=1e-6
        )
        shares = rep["details"][lab]["content_attribution"]["shares"]
        assert sum(shares.values()) == pytest.approx(1.0, abs=1e-6)
        # the ANOVA's remainder is "unexplained" (was "residual", confusable with r = z - z_bar)
        assert list(shares) == ["task", "progress", "trajectory", "unexplained"]
        assert isinstance(s["attribution/unexplained"], float) and "attribution/residual" not in s
        # EP at N = the checkpoint's training batch size (4 here), recorded with its source
        assert rep["checkpoints"][lab]["train_batch_size"] == 4
        ep = rep["details"][lab]["ep"]["batch"]
        assert ep["batch_size"] == 4 == s["ep/batch_size"]
        assert ep["batch_size_source"] == "checkpoint training batch size"
        assert ep["null_loss_1e2"] == pytest.approx(100 * ep_null_mean() / 4)
        # Brightness is drawn in the images: even a 2-step encoder decodes the gripper state.
        assert s["decodability/gripper/state"] > 0.9, s
    d = rep["deltas"]["ep/loss_1e2"]
    assert d == pytest.approx(rep["scalars"]["tc"]["ep/loss_1e2"] - rep["scalars"]["raw"]["ep/loss_1e2"])
    # Grasp flags present: rollout at the grasp moment, one episode per task.
    assert [a["moment"] for a in rep["attention"]] == ["grasp", "grasp"]
    assert sorted(a["task"] for a in rep["attention"]) == [0, 1]
    md = (out / "report.md").read_text()
    for title in ("## Variance allocation", "## Content attribution", "## Linear decodability",
                  "## EP loss of the full latent", "## Latent norms", "## Per-task 3-D PCA",
                  "## Attention rollout", "N = 4 (raw), 4 (tc) frames per batch",
                  "each checkpoint's training batch size", "| unexplained share |",
                  "Δ (tc − raw)"):  # fmt: skip
        assert title in md, title
    f = rep["figures"]
    figs = [f["summary"], f["norm_histograms"], *f["task_pca"].values(), *f["attention"]]
    assert len(figs) == 6
    for name in figs:
        assert f"]({name})" in md
        assert (out / name).read_bytes().startswith(PNG_MAGIC)


def test_library_subsample_labels_and_missing_grasp(setup, tmp_path):
    root, data, (raw, _) = setup
    nograsp = make_dataset(tmp_path / "nograsp", episodes=6, grasp=False)
    rep = analyze_checkpoints(
        [raw], nograsp, tmp_path / "one", labels=["Raw LeWM"], max_frames=5 * LEN, ep_num_proj=32,
        ep_batch_size=64, attention_episodes=1, progress=False,
    )  # fmt: skip
    assert rep["labels"] == ["Raw LeWM"] and rep["deltas"] is None and rep["delta"] is None
    ep = rep["details"]["Raw LeWM"]["ep"]["batch"]
    assert (ep["batch_size"], ep["batch_size_source"]) == (64, "ep_batch_size option")
    assert rep["data"]["subsampled"] and rep["data"]["frames"] <= 5 * LEN and rep["data"]["episodes"] == 5
    assert rep["attention"][0]["moment"] == "middle" and rep["attention"][0]["frame"] == LEN // 2
    assert any("middle frame" in n for n in rep["notes"])
    assert any("was trained on" in n and str(data) in n for n in rep["notes"])
    md = (tmp_path / "one" / "report.md").read_text()
    assert "Δ (" not in md and "task_pca_Raw_LeWM.png" in md
    # The numbers are those of the library functions on the frozen encoder's latents of those frames.
    ds = DemoDataset.open(nograsp)
    eps = rep["data"]["episode_ids"]
    rows = torch.cat([ds.episode_offsets[e] + torch.arange(int(ds.episode_lengths[e])) for e in eps])
    z = encode_frames({"a": load_encoder(raw).encoder}, ds.data, rows, keys.CAMERAS, progress=False)["a"]
    va = variance_allocation(z, ds.data[keys.EPISODE][rows], ds.data[keys.STEP][rows])
    got = rep["details"]["Raw LeWM"]["variance_allocation"]["consecutive"]
    assert (
        got["var_residual"] == pytest.approx(va.var_residual, rel=1e-5) and got["n_windows"] == 5 * LEN // 4
    )
    with pytest.raises(TypeError, match="unknown report options"):
        analyze_checkpoints([raw], nograsp, tmp_path / "x", max_frame=10)


def test_bad_inputs_give_clear_errors(setup, tmp_path):
    root, data, (raw, tc) = setup
    with pytest.raises(FileNotFoundError, match=r"'.*nope' does not exist.*examples/train_wm.py"):
        analyze_checkpoints([raw, tmp_path / "nope"], data, tmp_path / "o0", progress=False)
    assert not (tmp_path / "o0").exists()  # refused before any work
    small = make_dataset(tmp_path / "small", size=32, episodes=4)
    with pytest.raises(ValueError, match=r"64x64 px.*32x32 px.*--image-size 64"):
        analyze_checkpoints([raw], small, tmp_path / "o1", progress=False)
    noprop = make_dataset(tmp_path / "noprop", episodes=4, proprio=False)
    with pytest.raises(ValueError, match=r"lacks the proprio keys \['proprio/ee_pos'"):
        analyze_checkpoints([raw], noprop, tmp_path / "o2", progress=False)
    with pytest.raises(ValueError, match="2 labels"):
        analyze_checkpoints([raw], data, tmp_path / "o3", labels=["a", "b"])
    with pytest.raises(ValueError, match="window=1"):
        ReportConfig(window=1)


def test_select_episodes_is_task_balanced_and_whole():
    lengths, tasks = np.array([30, 40, 30, 40, 35, 35]), np.array([0, 0, 0, 1, 1, 1])
    eps = select_episodes(lengths, tasks, 140, seed=1)
    assert lengths[eps].sum() <= 140 and set(tasks[eps]) == {0, 1}
    assert select_episodes(lengths, tasks, None).tolist() == list(range(6))
    with pytest.raises(ValueError, match="smaller than every episode"):
        select_episodes(lengths, tasks, 20)


def test_attention_frames_pick_grasp_moment(setup):
    _, data, _ = setup
    ds = DemoDataset.open(data)
    picks = attention_frames(ds, list(range(ds.num_episodes)), 3)
    assert [p["episode"] for p in picks] == [0, 1, 2]  # one per task first, then the rest
    for p in picks:
        g = ds.episode(p["episode"]).get((keys.NEXT, keys.GRASPED)).reshape(-1)
        first = int(torch.nonzero(g)[0])
        assert p["moment"] == "grasp" and p["frame"] == first + 1
