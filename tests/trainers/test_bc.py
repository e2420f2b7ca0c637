"""BC training on a small synthetic dataset in the real on-disk format, with a real (2-step) world model."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from tclewm_rl import keys
from tclewm_rl.data import DemoDataset
from tclewm_rl.losses import FlowMatchingBCLoss
from tclewm_rl.modules.policy import FlowMatchingPolicy, make_bc_policy
from tclewm_rl.trainers.bc import (
    PAD_MASK,
    BCTrainer,
    TrainBCConfig,
    action_chunks,
    build_frozen_encoder,
    load_bc_policy,
    train_bc,
)
from tclewm_rl.trainers.token_cache import TokenCache
from tclewm_rl.trainers.world_model import TrainWMConfig, train_world_model

ROOT = Path(__file__).resolve().parents[2]


def _episode(n: int, size: int, task: int, gen: torch.Generator, privileged: bool = True) -> TensorDict:
    # A bright square moved by the actions: frames depend on the actions as in a real episode, and
    # the action is a function of the (privileged) square position, so BC has something to learn.
    px = torch.zeros(n, 3, size, size, dtype=torch.uint8)
    pos = torch.randint(0, size - 8, (2,), generator=gen).float()
    acts, poses = [], []
    for t in range(n):
        a = torch.zeros(7)
        a[:2] = ((size / 2 - pos) / size).clamp(-1, 1)
        a[6] = 1.0 if task else -1.0
        poses.append(torch.cat([pos / size, torch.zeros(5)]))
        pos = (pos + 4 * a[:2] + torch.randn(2, generator=gen)).clamp(0, size - 8)
        p = pos.long()
        px[t, :, p[0] : p[0] + 8, p[1] : p[1] + 8] = 255
        acts.append(a)
    td = {
        keys.ACTION: torch.stack(acts),
        keys.TASK_ID: torch.full((n,), task, dtype=torch.long),
        keys.PIXELS_AGENTVIEW: px,
        keys.PIXELS_WRIST: px.flip(-1),
        keys.EE_POS: torch.rand(n, 3, generator=gen),
        (keys.NEXT, keys.DONE): torch.arange(n).eq(n - 1).unsqueeze(-1),
    }
    if privileged:
        td[(keys.PRIVILEGED, "cube_pose")] = torch.stack(poses)
    return TensorDict(td, [n])


def make_dataset(path: Path, *, size: int = 64, episodes: int = 6, privileged: bool = True, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    info = {"suite": "synthetic", "tasks": ["left", "right"], "env_config": {"image_size": size}}
    ds = DemoDataset.create(path, capacity=episodes * 30, info=info, val_fraction=0.2)
    ds.append_episodes([_episode(25 + i, size, i % 2, gen, privileged) for i in range(episodes)])
    return path


def make_wm(data: Path, out: Path, seed: int = 0) -> Path:
    train_world_model(
        TrainWMConfig.from_preset(
            "cpu", data=str(data), out=str(out), steps=2, batch_size=4, num_directions=32, progress=False,
            collect_if_missing=False, precision="fp32", val_every=0, seed=seed, logger="none",
        )
    )  # fmt: skip
    return out / "checkpoint.pt"


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("bc")
    data = make_dataset(root / "data")
    wm = make_wm(data, root / "wm")
    return {"root": root, "data": data, "wm": wm}


def _cfg(setup, out, **kw) -> TrainBCConfig:
    base = dict(wm_checkpoint=str(setup["wm"]), data=str(setup["data"]), out=str(out), steps=6, batch_size=8,
                log_every=1, val_every=3, val_batches=1, ckpt_every=3, progress=False, precision="fp32",
                cache_dir=str(setup["root"] / "cache"), eval_rollouts=0)  # fmt: skip
    return TrainBCConfig.from_preset("cpu", **{**base, **kw})


def test_action_chunks_match_a_loop():
    lengths = torch.tensor([5, 1, 9, 3])
    offsets = torch.cumsum(lengths, 0) - lengths
    idx, pad = action_chunks(lengths, offsets, 8)
    assert idx.shape == pad.shape == (18, 8)
    row = 0
    for L, o in zip(lengths.tolist(), offsets.tolist()):
        for t in range(L):
            for k in range(8):
                assert idx[row, k] == o + min(t + k, L - 1)
                assert pad[row, k] == (t + k >= L)
            row += 1


def test_bc_data_shapes_and_padding(setup):
    trainer = BCTrainer(_cfg(setup, setup["root"] / "shapes"), DemoDataset.open(setup["data"]))
    batch = trainer.data.sample(5)
    assert batch[keys.VISUAL_TOKENS].shape == (5, 34, 96)  # CLS + 4x4 per view, cpu ViT width 96
    assert batch[keys.ACTION_CHUNK].shape == (5, 8, 7) and batch[PAD_MASK].shape == (5, 8)
    assert batch[keys.TASK_ID].dtype == torch.long
    # the last frame of an episode: its chunk is the last action 8 times, 7 of them padding
    ds = DemoDataset.open(setup["data"])
    last = int(ds.episode_offsets[0] + ds.episode_lengths[0] - 1)
    s = trainer.data.get(torch.tensor([last]))
    assert s[PAD_MASK][0].tolist() == [False] + [True] * 7
    assert torch.equal(s[keys.ACTION_CHUNK][0], ds.data[keys.ACTION][last].expand(8, 7))
    # train and val frames never mix
    assert not set(trainer.data.rows["train"].tolist()) & set(trainer.data.rows["val"].tolist())


def test_encoder_receives_no_gradients(setup):
    encoder, _ = build_frozen_encoder("wm", setup["wm"])
    before = {k: v.clone() for k, v in encoder.state_dict().items()}
    from tclewm_rl.modules.dit_policy import DiTHeadConfig

    cfg = DiTHeadConfig(token_dim=96, num_tasks=2, width=32, depth=1, heads=2)
    policy = make_bc_policy(cfg, action_mean=torch.zeros(7), action_std=torch.ones(7), encoder=encoder)
    ep = DemoDataset.open(setup["data"]).episode(0)[:4]
    batch = TensorDict(
        {keys.PIXELS: ep[keys.PIXELS].to_dict(), keys.TASK_ID: ep[keys.TASK_ID],
         keys.ACTION_CHUNK: torch.rand(4, 8, 7)}, [4],
    )  # fmt: skip
    policy.train()
    FlowMatchingBCLoss(policy)(batch)["loss_bc"].backward()
    assert all(p.grad is None and not p.requires_grad for p in encoder.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.head.parameters())
    assert not encoder.encoder.training  # BatchNorm of the projector stays in eval mode
    assert all(torch.equal(before[k], v) for k, v in encoder.state_dict().items())


def test_token_cache_hit_and_invalidated_by_new_encoder(setup, tmp_path):
    cache = TokenCache(tmp_path / "cache")
    ds = DemoDataset.open(setup["data"])
    a = BCTrainer(_cfg(setup, tmp_path / "a"), ds, cache=cache).data.inputs
    assert (cache.hits, cache.misses) == (0, 1)
    b = BCTrainer(_cfg(setup, tmp_path / "b"), ds, cache=cache).data.inputs
    assert (cache.hits, cache.misses) == (1, 1) and torch.equal(a, b)
    other = make_wm(setup["data"], tmp_path / "wm2", seed=1)
    c = BCTrainer(_cfg(setup, tmp_path / "c", wm_checkpoint=str(other)), ds, cache=cache).data.inputs
    assert cache.misses == 2 and not torch.equal(a, c)
    assert len(cache.entries()) == 1  # the stale entry of this dataset was evicted
    # the cached tokens are what the frozen encoder computes from the pixels
    enc, _ = build_frozen_encoder("wm", other)
    pix = {cam: ds.data[keys.PIXELS, cam][:3] for cam in keys.CAMERAS}
    from tclewm_rl.modules.dit_policy import visual_tokens

    want = visual_tokens(*enc.encode_tokens(pix))
    torch.testing.assert_close(c[:3], want, atol=1e-5, rtol=1e-5)  # float32 cache (the default)


@pytest.mark.parametrize("cache_dtype", ["float32", "float16"])
def test_eval_tokens_equal_the_cached_training_tokens(setup, tmp_path, cache_dtype):
    # The head trains on cached tokens and is evaluated on tokens the policy computes from the env's
    # pixels, one frame at a time: the two must be the same numbers (a float16 cache used to meet
    # float32 tokens at evaluation). float32 is the default.
    kw = {} if cache_dtype == "float32" else {"cache_dtype": cache_dtype}
    cfg = _cfg(
        setup, tmp_path / "run", steps=1, val_every=0, ckpt_every=1, cache_dir=str(tmp_path / "c"), **kw
    )
    train_bc(cfg)
    ds = DemoDataset.open(setup["data"])
    cached = BCTrainer(cfg, ds, cache=TokenCache(tmp_path / "c")).data.inputs  # a hit: what training read
    policy, _ = load_bc_policy(tmp_path / "run")
    rows = [0, 7, int(ds.episode_offsets[2]), ds.num_frames - 1]
    for r in rows:
        obs = TensorDict({keys.PIXELS: {c: ds.data[keys.PIXELS, c][r] for c in keys.CAMERAS},
                          keys.TASK_ID: ds.data[keys.TASK_ID][r]}, [])  # fmt: skip
        got, want = policy.visual_tokens(obs), cached[r].float()
        assert got.dtype == torch.float32 and got.shape == want.shape
        if cache_dtype == "float16":  # rounded the same way: equal up to a float32 wobble across a tie
            torch.testing.assert_close(got, want, rtol=2**-10, atol=2**-24)
            assert (got == want).float().mean() > 0.99
        else:  # batch 1 vs the cache's batches: float32 rounding only
            eps = torch.finfo(torch.float32).eps
            assert (got - want).abs().max() <= 16 * eps * want.abs().max(), (got - want).abs().max()
    assert cached.dtype == getattr(torch, cache_dtype)


def test_default_cache_is_float32_and_old_float16_entries_are_not_reused(setup, tmp_path):
    cache = TokenCache(tmp_path / "cache")
    ds = DemoDataset.open(setup["data"])
    old = BCTrainer(_cfg(setup, tmp_path / "a", cache_dtype="float16"), ds, cache=cache).data.inputs
    new = BCTrainer(_cfg(setup, tmp_path / "b"), ds, cache=cache).data.inputs
    assert (cache.hits, cache.misses) == (0, 2)  # the float16 entry was not served to a float32 run
    assert old.dtype == torch.float16 and new.dtype == torch.float32
    (entry,) = cache.entries()  # the float16 entry of this dataset was evicted
    assert (
        (entry / "data.memmap").stat().st_size == 4 * new.numel() == 2 * (2 * old.numel())
    )  # twice the size


@pytest.mark.parametrize("encoder", ["wm", "oracle"])
def test_loss_decreases(setup, tmp_path, encoder):
    torch.manual_seed(0)
    trainer = BCTrainer(_cfg(setup, tmp_path / "run", encoder=encoder, steps=40, lr=2e-3, batch_size=32),
                        DemoDataset.open(setup["data"]))  # fmt: skip
    losses = [float(trainer.update(trainer.data.sample(32))["loss_bc"]) for _ in range(40)]
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    assert last < 0.6 * first, (first, last)


def test_train_writes_checkpoint_and_policy_loads(setup, tmp_path):
    summary = train_bc(_cfg(setup, tmp_path / "run"))
    assert summary["steps"] == 6 and "action_mse" in summary["final_val"]
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["encoder"] == "wm"
    assert list((tmp_path / "run" / "logs").rglob("train/loss_bc.csv"))
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert state["format"] == "tclewm-rl/bc-policy/1"
    assert state["policy"]["encoder"]["checkpoint"] == str(setup["wm"].resolve())
    policy, meta = load_bc_policy(tmp_path / "run")
    assert isinstance(policy, FlowMatchingPolicy) and meta["env"]["suite"] == "synthetic"
    # the action statistics travel with the weights
    torch.testing.assert_close(
        policy.normalizer.mean, DemoDataset.open(setup["data"]).stats["action"]["mean"]
    )
    ep = DemoDataset.open(setup["data"]).episode(1)[:3]
    obs = TensorDict({keys.PIXELS: ep[keys.PIXELS].to_dict(), keys.TASK_ID: ep[keys.TASK_ID]}, [3])
    chunk = policy(obs)[keys.ACTION_CHUNK]
    assert chunk.shape == (3, 8, 7) and chunk.abs().max() <= 1.0


def test_resume_continues_identically(setup, tmp_path):
    # a fixed thread count, as bit-identical resume needs (see test_world_model's twin)
    train_bc(_cfg(setup, tmp_path / "straight", threads=1))
    train_bc(_cfg(setup, tmp_path / "staged", stop_after=3, threads=1))
    assert torch.load(tmp_path / "staged" / "checkpoint.pt", weights_only=False)["step"] == 3
    train_bc(_cfg(setup, tmp_path / "staged", resume=True, threads=1))
    a = torch.load(tmp_path / "straight" / "checkpoint.pt", weights_only=False)["policy"]["head"]
    b = torch.load(tmp_path / "staged" / "checkpoint.pt", weights_only=False)["policy"]["head"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_random_encoder_and_oracle_baselines(setup, tmp_path):
    train_bc(_cfg(setup, tmp_path / "rand", encoder="random", steps=2))
    train_bc(_cfg(setup, tmp_path / "oracle", encoder="oracle", steps=2))
    rand, meta = load_bc_policy(tmp_path / "rand")
    wm_enc, _ = build_frozen_encoder("wm", setup["wm"])
    assert meta["kind"] == "random"
    assert not torch.equal(next(rand.encoder.parameters()), next(wm_enc.parameters()))
    oracle, meta = load_bc_policy(tmp_path / "oracle")
    assert meta["encoder"]["state_keys"] == [list(keys.EE_POS), [keys.PRIVILEGED, "cube_pose"]]
    obs = TensorDict({keys.EE_POS: torch.zeros(2, 3), (keys.PRIVILEGED, "cube_pose"): torch.zeros(2, 7),
                      keys.TASK_ID: torch.tensor([0, 1])}, [2])  # fmt: skip
    assert oracle(obs)[keys.ACTION_CHUNK].shape == (2, 8, 7)
    with pytest.raises(KeyError, match="cube_pose"):
        oracle(obs.exclude((keys.PRIVILEGED, "cube_pose")))


def _seed(policy, seed: int):
    for m in policy.modules():
        if isinstance(m, FlowMatchingPolicy):
            m.generator = torch.Generator().manual_seed(seed)


def _actions(policy, obs, seed=0):
    """Action chunks of ``policy`` on ``obs`` with its noise generator seeded with ``seed``."""
    _seed(policy, seed)
    return policy(obs.clone())[keys.ACTION_CHUNK]


def _garbage_privileged(obs, how: str, gen):
    """``obs`` with every ("privileged", ...) entry replaced by garbage (and one garbage entry more)."""
    out = obs.clone()
    priv = out.get(keys.PRIVILEGED)
    for k in list(priv.keys(True, True)):
        v = priv.get(k)
        priv.set(
            k, torch.full_like(v, float("nan")) if how == "nan" else torch.randn(v.shape, generator=gen) * 1e3
        )
    priv.set("extra_pose", torch.randn(*obs.batch_size, 7, generator=gen))
    return out


def test_pixel_policies_never_read_privileged_state(setup, tmp_path):
    # A pixel policy must act on pixels (+ task id) only: privileged object poses are for the experts
    # and the analyses. Garbage in every privileged entry must leave its actions bitwise unchanged.
    train_bc(_cfg(setup, tmp_path / "wm", steps=2))
    train_bc(_cfg(setup, tmp_path / "random", encoder="random", steps=2))
    train_bc(_cfg(setup, tmp_path / "oracle", encoder="oracle", steps=2))
    ep = DemoDataset.open(setup["data"]).episode(1)[:4]
    obs = ep.select(keys.PIXELS, keys.TASK_ID, keys.EE_POS, keys.PRIVILEGED)
    assert (keys.PRIVILEGED, "cube_pose") in obs.keys(True, True)
    gen = torch.Generator().manual_seed(0)
    for kind in ("wm", "random"):
        policy, meta = load_bc_policy(tmp_path / kind)
        assert meta["kind"] == kind
        clean = _actions(policy, obs)
        assert not torch.equal(clean, _actions(policy, obs, seed=1))  # the noise seed matters...
        for how in ("nan", "random"):
            bad = _garbage_privileged(obs, how, gen)
            assert torch.equal(_actions(policy, bad), clean), (kind, how)  # ...privileged state does not
            assert torch.equal(_actions(policy, bad.exclude(keys.PRIVILEGED)), clean)
        # the same through the per-step executor that evaluation runs
        from tclewm_rl.modules.policy import ActionChunkExecutor

        step = obs[0].clone().set(keys.IS_INIT, torch.tensor([True]))
        a = ActionChunkExecutor(policy)
        b = ActionChunkExecutor(policy)
        _seed(policy, 0)
        first = a(step.clone())[keys.ACTION]
        _seed(policy, 0)
        assert torch.equal(b(_garbage_privileged(step, "nan", gen))[keys.ACTION], first)
    # the check can fail: the oracle reads the privileged state, and garbage changes its actions
    oracle, _ = load_bc_policy(tmp_path / "oracle")
    assert not torch.equal(_actions(oracle, _garbage_privileged(obs, "random", gen)), _actions(oracle, obs))


def test_bad_inputs(setup, tmp_path):
    with pytest.raises(ValueError, match="--wm-checkpoint"):
        TrainBCConfig(encoder="wm")
    with pytest.raises(ValueError, match="needs --data"):
        TrainBCConfig(encoder="random", random_architecture="cpu")
    with pytest.raises(ValueError, match="drop one of them"):
        TrainBCConfig(encoder="random", random_architecture="cpu", wm_checkpoint="runs/wm", data="d")
    with pytest.raises(ValueError, match="unknown world-model preset"):
        TrainBCConfig(encoder="random", random_architecture="huge", data="d")
    with pytest.raises(FileNotFoundError, match="train_wm.py"):
        train_bc(_cfg(setup, tmp_path / "r0", wm_checkpoint=str(tmp_path / "nothing")))
    small = make_dataset(tmp_path / "small", size=32, episodes=3)
    with pytest.raises(ValueError, match="--image-size 64"):
        train_bc(_cfg(setup, tmp_path / "r1", data=str(small)))
    nopriv = make_dataset(tmp_path / "nopriv", episodes=3, privileged=False)
    with pytest.raises(ValueError, match="privileged"):
        train_bc(_cfg(setup, tmp_path / "r2", data=str(nopriv), encoder="oracle"))
    train_bc(_cfg(setup, tmp_path / "r3", steps=1))
    with pytest.raises(FileExistsError, match="--resume"):
        train_bc(_cfg(setup, tmp_path / "r3", steps=1))
    with pytest.raises(ValueError, match="different config"):
        train_bc(_cfg(setup, tmp_path / "r3", steps=2, lr=1e-2, resume=True))
    with pytest.raises(ValueError, match="not a BC policy checkpoint"):
        load_bc_policy(setup["wm"])


def test_missing_or_changed_encoder_checkpoint_is_a_clear_error(setup, tmp_path):
    wm = tmp_path / "wm.pt"
    shutil.copy(setup["wm"], wm)
    train_bc(_cfg(setup, tmp_path / "run", wm_checkpoint=str(wm), steps=1))
    moved = tmp_path / "moved.pt"
    wm.rename(moved)
    with pytest.raises(FileNotFoundError, match="does not exist; restore it"):
        load_bc_policy(tmp_path / "run")
    assert load_bc_policy(tmp_path / "run", encoder_checkpoint=moved)[1]["kind"] == "wm"
    other = make_wm(setup["data"], tmp_path / "wm_other", seed=3)
    with pytest.raises(ValueError, match="changed since the policy was trained"):
        load_bc_policy(tmp_path / "run", encoder_checkpoint=other)


def _load_example(name: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_cli_end_to_end_and_bad_options(setup, tmp_path):
    cmd = [sys.executable, str(ROOT / "examples" / "train_bc.py"), "--wm-checkpoint", str(setup["wm"]),
           "--out", str(tmp_path / "cli"), "--steps", "3", "--batch-size", "8", "--no-progress",
           "--precision", "fp32", "--cache-dir", str(tmp_path / "cache"), "--threads", "1"]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((tmp_path / "cli" / "summary.json").read_text())
    assert summary["steps"] == 3 and summary["dataset"] == str(setup["data"])  # the WM's dataset by default
    assert "no closed-loop evaluation" in res.stderr  # the synthetic suite has no env
    main = _load_example("train_bc").main
    from tclewm_rl.cli import UsageError

    with pytest.raises(UsageError, match="unrecognized arguments: --stpes 3"):  # one 'error:' line, exit 1
        main(["--wm-checkpoint", str(setup["wm"]), "--stpes", "3"])
    with pytest.raises(ValueError, match="--wm-checkpoint"):
        main(["--out", str(tmp_path / "x")])


def test_fast_step_equals_the_eager_step(setup, tmp_path):
    # Issue 12: the fast BC step (fused AdamW) gives the eager step's losses and weights.
    ds = DemoDataset.open(setup["data"])
    runs = {}
    for fast in (False, True):
        tr = BCTrainer(_cfg(setup, tmp_path / str(fast), fast=fast), ds)
        w0 = {k: v.clone() for k, v in tr.policy.head.state_dict().items()}
        torch.manual_seed(5)
        outs = [tr.update(tr.data.sample(8)) for _ in range(3)]
        runs[fast] = (outs, tr.policy.head.state_dict())
    (eager, w_eager), (fast, w_fast) = runs[False], runs[True]
    for a, b in zip(eager, fast):
        torch.testing.assert_close(a["loss_bc"], b["loss_bc"], rtol=1e-4, atol=1e-6)
    # compare the updates as a whole (Adam moves a ~0-gradient weight by ~lr on rounding alone)
    diff = sum((w_eager[k].double() - w_fast[k].double()).square().sum() for k in w_eager)
    step = sum((w_eager[k].double() - w0[k].double()).square().sum() for k in w_eager)
    assert step > 0 and (diff / step).sqrt() < 1e-2


def test_union_task_numbering_and_action_statistics_from_another_dataset(setup, tmp_path):
    """The all-suites comparison's BC head: trained on one suite's data with the tasks numbered in a union
    of suites (task_id_offset, num_tasks) and the union's action statistics (action_stats)."""
    other = make_dataset(tmp_path / "other", episodes=4, seed=3)  # stands for the union of the suites
    cfg = _cfg(setup, tmp_path / "u", task_id_offset=5, num_tasks=9, action_stats=str(other))
    trainer = BCTrainer(cfg, DemoDataset.open(setup["data"]))
    head = trainer.policy.head.cfg
    assert (head.num_tasks, head.task_id_offset) == (9, 5)
    union_mean = DemoDataset.open(other).stats["action"]["mean"]
    assert torch.allclose(trainer.policy.normalizer.mean, union_mean)
    assert not torch.allclose(union_mean, DemoDataset.open(setup["data"]).stats["action"]["mean"])
    # the data's own ids (0, 1) are looked up as 5, 6 in the embedding, in training and at inference
    from tclewm_rl import keys
    from tclewm_rl.modules.policy import VISUAL_TOKENS

    batch = trainer.data.sample(32)
    ids = batch[keys.TASK_ID]
    assert set(ids.tolist()) == {0, 1}
    ctx = trainer.policy.head.prepare(batch[VISUAL_TOKENS], trainer.policy.task_ids(batch, ids.shape))
    assert torch.equal(ctx["task"], trainer.policy.head.task_emb(ids + 5))
    trainer.update(batch)  # and it trains
    with pytest.raises(ValueError, match="num_tasks=6 is too few"):
        BCTrainer(_cfg(setup, tmp_path / "v", task_id_offset=5, num_tasks=6), DemoDataset.open(setup["data"]))
    default = _cfg(setup, tmp_path / "w")
    assert (default.task_id_offset, default.num_tasks, default.action_stats) == (0, 0, "")  # the data's own
