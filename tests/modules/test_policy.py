"""Flow-matching policy: normaliser, Euler sampler, frozen encoder, chunk execution (also in a real
TorchRL collector)."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torch import nn

from tclewm_rl import keys
from tclewm_rl.modules.dit_policy import DiTHeadConfig, visual_tokens
from tclewm_rl.modules.policy import (
    IS_INIT,
    VISUAL_TOKENS,
    ActionChunkExecutor,
    ActionNormalizer,
    FlowMatchingPolicy,
    ViewTokensAdapter,
    VisualEncoder,
    euler_sample,
    make_bc_policy,
    make_bc_policy_from_hparams,
)

H, A = keys.ACTION_CHUNK_LEN, keys.ACTION_DIM


class PatchEncoder(nn.Module):
    """A small real multi-view encoder: shared conv patchifier (with BatchNorm, to see eval mode)
    and a CLS token = learned vector + mean patch."""

    def __init__(self, width=16, patch=8):
        super().__init__()
        self.patchify = nn.Conv2d(3, width, patch, stride=patch)
        self.norm = nn.BatchNorm2d(width)
        self.cls = nn.Parameter(torch.randn(width))

    def encode_tokens(self, pixels):
        views = [pixels[c].float() / 255.0 for c in keys.CAMERAS]  # V x [N, 3, H, W]
        x = torch.stack(views, 1)  # [N, V, 3, H, W]
        N, V = x.shape[:2]
        f = self.norm(self.patchify(x.flatten(0, 1)))  # [N·V, C, g, g]
        patch = f.flatten(2).transpose(1, 2).reshape(N, V, -1, f.shape[1])  # [N, V, P, C]
        cls = patch.mean(2) + self.cls
        return patch, cls


def _cfg(**kw):
    return DiTHeadConfig(**{**dict(token_dim=16, num_tasks=3, width=32, depth=1, heads=2), **kw})


def _pixels_td(B, size=32):
    return TensorDict(
        {
            keys.PIXELS: {
                c: torch.randint(0, 256, (B, 3, size, size), dtype=torch.uint8) for c in keys.CAMERAS
            },
            keys.TASK_ID: torch.randint(0, 3, (B,)),
        },
        [B],
    )


# ----------------------------------------------------------------------------------------------
# normaliser
# ----------------------------------------------------------------------------------------------
def test_normalizer_round_trip_and_stats():
    a = torch.randn(500, H, A) * torch.linspace(0.1, 2.0, A) + torch.linspace(-1, 1, A)
    norm = ActionNormalizer.from_actions(a)
    z = norm.normalize(a)
    torch.testing.assert_close(z.reshape(-1, A).mean(0), torch.zeros(A), atol=1e-5, rtol=0)
    torch.testing.assert_close(z.reshape(-1, A).std(0, correction=0), torch.ones(A), atol=1e-5, rtol=0)
    torch.testing.assert_close(norm.denormalize(z), a, atol=1e-5, rtol=0)


def test_normalizer_constant_dimension_and_bad_stats():
    a = torch.randn(50, A)
    a[:, 6] = 1.0  # a gripper that is always closed
    norm = ActionNormalizer.from_actions(a)
    assert norm.std[6] == 1.0 and torch.isfinite(norm.normalize(a)).all()
    with pytest.raises(ValueError, match="std >= 0"):
        ActionNormalizer(torch.zeros(A), -torch.ones(A))
    with pytest.raises(ValueError, match=r"\[A\]"):
        ActionNormalizer(torch.zeros(A), torch.ones(A + 1))


def test_statistics_travel_with_the_weights():
    p1 = make_bc_policy(_cfg(), action_mean=torch.full((A,), 0.3), action_std=torch.full((A,), 0.2))
    sd = p1.state_dict()
    assert "normalizer.mean" in sd and "normalizer.std" in sd
    p2 = make_bc_policy(_cfg(), action_mean=torch.zeros(A), action_std=torch.ones(A))
    p2.load_state_dict(sd)
    torch.testing.assert_close(p2.normalizer.mean, torch.full((A,), 0.3))
    torch.testing.assert_close(p2.normalizer.std, torch.full((A,), 0.2))


# ----------------------------------------------------------------------------------------------
# Euler sampler
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("num_steps", [1, 3, 10, 17])
def test_euler_constant_velocity_is_exact(num_steps):
    xi, target = torch.randn(4, H, A, dtype=torch.float64), torch.randn(4, H, A, dtype=torch.float64)
    out = euler_sample(lambda x, g: target - xi, xi, num_steps)
    torch.testing.assert_close(out, target, atol=1e-12, rtol=0)


def test_euler_time_grid():
    seen = []
    euler_sample(lambda x, g: seen.append(float(g)) or torch.zeros_like(x), torch.zeros(1), 4)
    assert seen == [0.0, 0.25, 0.5, 0.75]


class StraightFlowHead(nn.Module):
    """Hand-written velocity field of the straight path to a fixed chunk ``a_star``: on the path
    X_γ = (1−γ)ξ + γA the exact velocity (A − X_γ)/(1 − γ) equals A − ξ."""

    def __init__(self, a_star):
        super().__init__()
        self.register_buffer("a_star", a_star)  # [H, A], normalised
        self.calls = 0

    def forward(self, x, gamma, tokens, task_id):
        self.calls += 1
        assert gamma.shape == x.shape[:-2] and tokens.shape[:-2] == x.shape[:-2]
        return (self.a_star - x) / (1 - gamma)[..., None, None]


@pytest.mark.parametrize("num_steps", [1, 4, 10])
def test_policy_sampler_reproduces_known_linear_flow(num_steps):
    torch.manual_seed(0)
    mean, std = torch.linspace(-0.2, 0.2, A), torch.linspace(0.1, 0.4, A)
    raw = (torch.rand(H, A) * 1.6 - 0.8).double()  # inside [-1, 1]: the clamp must not change it
    a_norm = ((raw - mean.double()) / std.double()).float()
    head = StraightFlowHead(a_norm)
    policy = FlowMatchingPolicy(head, ActionNormalizer(mean, std), num_steps=num_steps)
    td = TensorDict(
        {VISUAL_TOKENS: torch.randn(3, 34, 16), keys.TASK_ID: torch.zeros(3, dtype=torch.long)}, [3]
    )
    chunk = policy(td)[keys.ACTION_CHUNK]
    assert chunk.shape == (3, H, A) and head.calls == num_steps
    torch.testing.assert_close(chunk, raw.float().expand(3, H, A), atol=1e-5, rtol=0)


def test_precomputed_conditioning_matches_plain_euler_over_forward():
    """The policy's fast path (conditioning of the Euler grid computed once) is the same integral
    as calling the head's forward at every step."""
    policy = make_bc_policy(_cfg(depth=2), action_mean=torch.zeros(A), action_std=torch.ones(A), num_steps=6)
    with torch.no_grad():
        for prm in policy.head.parameters():
            prm.normal_(0, 0.2)
        tok, task, xi = torch.randn(3, 34, 16), torch.tensor([0, 1, 2]), torch.randn(3, H, A)
        fast = policy.sample(tok, task, noise=xi)
        slow = euler_sample(lambda x, g: policy.head(x, g.expand(3), tok, task), xi, 6)
    torch.testing.assert_close(fast, slow, atol=1e-5, rtol=1e-5)


def test_rebuild_from_hparams_gives_the_same_policy():
    p = make_bc_policy(
        _cfg(), action_mean=torch.full((A,), 0.2), action_std=torch.full((A,), 0.3), num_steps=5
    )
    with torch.no_grad():
        for prm in p.head.parameters():
            prm.normal_(0, 0.2)
    q = make_bc_policy_from_hparams(p.hparams)
    q.load_state_dict(p.state_dict())
    tok, task, xi = torch.randn(2, 34, 16), torch.tensor([0, 1]), torch.randn(2, H, A)
    with torch.no_grad():
        torch.testing.assert_close(q.sample(tok, task, noise=xi), p.sample(tok, task, noise=xi))
    assert q.hparams == p.hparams
    with pytest.raises(ValueError, match="hparams"):
        make_bc_policy_from_hparams({"num_steps": 3})


def test_policy_clamps_to_action_bounds():
    head = StraightFlowHead(torch.full((H, A), 50.0))
    policy = FlowMatchingPolicy(head, ActionNormalizer(torch.zeros(A), torch.ones(A)))
    td = TensorDict(
        {VISUAL_TOKENS: torch.randn(2, 34, 16), keys.TASK_ID: torch.zeros(2, dtype=torch.long)}, [2]
    )
    assert torch.equal(policy(td)[keys.ACTION_CHUNK], torch.ones(2, H, A))


# ----------------------------------------------------------------------------------------------
# token sources and the frozen encoder
# ----------------------------------------------------------------------------------------------
def test_encoder_is_frozen_and_stays_in_eval_mode():
    enc = PatchEncoder()
    assert isinstance(enc, VisualEncoder)
    policy = make_bc_policy(_cfg(), action_mean=torch.zeros(A), action_std=torch.ones(A), encoder=enc)
    assert all(not p.requires_grad for p in enc.parameters())
    policy.train()
    assert policy.head.training and not enc.training
    assert policy.in_keys == [(keys.PIXELS, c) for c in keys.CAMERAS] + [keys.TASK_ID]


@pytest.mark.parametrize("batch", [(2,), (2, 3)])
def test_token_sources_agree(batch):
    enc = PatchEncoder()
    policy = make_bc_policy(_cfg(), action_mean=torch.zeros(A), action_std=torch.ones(A), encoder=enc)
    td = _pixels_td(int(torch.tensor(batch).prod())).reshape(batch)
    from_pixels = policy.visual_tokens(td)
    assert from_pixels.shape == (*batch, 34, 16) and not from_pixels.requires_grad
    with torch.no_grad():
        flat = {c: td[keys.PIXELS, c].reshape(-1, 3, 32, 32) for c in keys.CAMERAS}
        patch, cls = enc.encode_tokens(flat)
    ref = visual_tokens(patch, cls).reshape(*batch, 34, 16)
    torch.testing.assert_close(from_pixels, ref)
    td2 = TensorDict(
        {
            keys.PATCH_TOKENS: patch.reshape(*batch, *patch.shape[1:]),
            keys.CLS_TOKENS: cls.reshape(*batch, 2, 16),
        },
        batch,
    )
    torch.testing.assert_close(policy.visual_tokens(td2), ref)
    out = policy(td)
    assert out[keys.ACTION_CHUNK].shape == (*batch, H, A)


def test_missing_inputs_are_explained():
    policy = make_bc_policy(_cfg(), action_mean=torch.zeros(A), action_std=torch.ones(A))
    with pytest.raises(KeyError, match="no visual input"):
        policy(TensorDict({keys.TASK_ID: torch.zeros(2, dtype=torch.long)}, [2]))
    with pytest.raises(KeyError, match="task-conditioned"):
        policy(TensorDict({VISUAL_TOKENS: torch.randn(2, 34, 16)}, [2]))
    with pytest.raises(ValueError, match="num_visual_tokens"):
        make_bc_policy(
            _cfg(num_visual_tokens=10),
            action_mean=torch.zeros(A),
            action_std=torch.ones(A),
            encoder=PatchEncoder(),
        )
    with pytest.raises(TypeError, match="encode_tokens"):
        make_bc_policy(_cfg(), action_mean=torch.zeros(A), action_std=torch.ones(A), encoder=nn.Linear(2, 2))


def test_task_id_with_trailing_dim_and_policy_does_not_mutate_inputs():
    policy = make_bc_policy(_cfg(), action_mean=torch.zeros(A), action_std=torch.ones(A))
    tok = torch.randn(4, 34, 16)
    td = TensorDict({VISUAL_TOKENS: tok.clone(), keys.TASK_ID: torch.zeros(4, 1, dtype=torch.long)}, [4])
    out = policy(td)
    assert out[keys.ACTION_CHUNK].shape == (4, H, A)
    assert torch.equal(td[VISUAL_TOKENS], tok)


# ----------------------------------------------------------------------------------------------
# chunk execution
# ----------------------------------------------------------------------------------------------
class CountingPlanner(TensorDictModuleBase):
    """A scripted chunk policy: plan number p (counted per row over calls) gives chunk entries
    ``100·p + h`` for step h, so the emitted actions show which plan and which step they came from."""

    def __init__(self, horizon=H, action_dim=A):
        super().__init__()
        self.in_keys, self.out_keys = [keys.TASK_ID], [keys.ACTION_CHUNK]
        self.horizon, self.action_dim = horizon, action_dim
        self.plans = 0
        self.rows_per_call = []

    def forward(self, td):
        n = td.batch_size[0]
        self.rows_per_call.append(n)
        p = torch.arange(self.plans, self.plans + n, dtype=torch.float32)
        self.plans += n
        chunk = 100 * p[:, None, None] + torch.arange(self.horizon, dtype=torch.float32)[None, :, None]
        td.set(keys.ACTION_CHUNK, chunk.expand(n, self.horizon, self.action_dim).clone())
        return td


def _step_td(B, init):
    return TensorDict(
        {
            keys.TASK_ID: torch.zeros(B, dtype=torch.long),
            IS_INIT: torch.tensor(init, dtype=torch.bool).reshape(B, 1),
        },
        [B],
    )


@pytest.mark.parametrize("horizon", [None, 3, 1])
def test_executor_emits_chunk_in_order_and_replans_after_horizon(horizon):
    planner = CountingPlanner()
    ex = ActionChunkExecutor(planner, execution_horizon=horizon)
    k = horizon or H
    emitted = [float(ex(_step_td(1, [t == 0]))[keys.ACTION][0, 0]) for t in range(2 * k + 1)]
    expected = [100 * (t // k) + (t % k) for t in range(2 * k + 1)]
    assert emitted == expected
    assert planner.plans == 3


def test_executor_replans_only_reset_rows_in_a_batch():
    planner = CountingPlanner()
    ex = ActionChunkExecutor(planner, execution_horizon=4)
    a0 = ex(_step_td(3, [True, True, True]))[keys.ACTION][:, 0]  # plans 0, 1, 2
    assert a0.tolist() == [0.0, 100.0, 200.0]
    a1 = ex(_step_td(3, [False, True, False]))[keys.ACTION][:, 0]  # row 1 reset: plan 3
    assert a1.tolist() == [1.0, 300.0, 201.0]
    assert planner.rows_per_call == [3, 1]
    a2 = ex(_step_td(3, [False, False, False]))[keys.ACTION][:, 0]
    a3 = ex(_step_td(3, [False, False, False]))[keys.ACTION][:, 0]
    assert a2.tolist() == [2.0, 301.0, 202.0] and a3.tolist() == [3.0, 302.0, 203.0]
    a4 = ex(_step_td(3, [False, False, False]))[keys.ACTION][:, 0]  # rows 0, 2 hit the horizon
    assert a4.tolist() == [400.0, 303.0, 500.0]
    assert planner.rows_per_call == [3, 1, 2]


def test_executor_unbatched_reset_and_missing_flag():
    planner = CountingPlanner()
    ex = ActionChunkExecutor(planner)
    td = TensorDict({keys.TASK_ID: torch.tensor(0), IS_INIT: torch.tensor([True])}, [])
    assert ex(td)[keys.ACTION].shape == (A,)
    with pytest.raises(KeyError, match="InitTracker"):
        ex(TensorDict({keys.TASK_ID: torch.zeros(1, dtype=torch.long)}, [1]))
    lenient = ActionChunkExecutor(CountingPlanner(), require_init_key=False)
    td = TensorDict({keys.TASK_ID: torch.zeros(1, dtype=torch.long)}, [1])
    assert [float(lenient(td.clone())[keys.ACTION][0, 0]) for _ in range(2)] == [0.0, 1.0]
    lenient.reset()
    assert float(lenient(td.clone())[keys.ACTION][0, 0]) == 100.0
    with pytest.raises(ValueError, match="execution_horizon"):
        ActionChunkExecutor(planner, execution_horizon=H + 1)


def test_executor_over_the_flow_matching_policy():
    policy = make_bc_policy(_cfg(), action_mean=torch.zeros(A), action_std=torch.ones(A))
    ex = ActionChunkExecutor(policy, execution_horizon=2)
    td = TensorDict(
        {
            VISUAL_TOKENS: torch.randn(2, 34, 16),
            keys.TASK_ID: torch.zeros(2, dtype=torch.long),
            IS_INIT: torch.ones(2, 1, dtype=torch.bool),
        },
        [2],
    )
    out = ex(td)
    assert out[keys.ACTION].shape == (2, A) and (out[keys.ACTION].abs() <= 1).all()
    assert keys.ACTION_CHUNK not in out.keys()  # the chunk stays inside the executor


def test_executor_in_a_torchrl_collector_with_auto_resets():
    """A real collector over Pendulum with InitTracker and a 5-step limit: after each auto-reset the
    executor starts a fresh chunk, otherwise it re-plans every 3 steps."""
    pytest.importorskip("gymnasium")
    from torchrl.envs import Compose, GymEnv, InitTracker, StepCounter, TransformedEnv

    from tclewm_rl.collectors import torchrl_collectors

    Collector, _ = torchrl_collectors()  # without TorchRL's WeightUpdaterBase deprecation warnings

    env = TransformedEnv(GymEnv("Pendulum-v1"), Compose(InitTracker(), StepCounter(max_steps=5)))
    env.set_seed(0)
    planner = CountingPlanner(action_dim=1)
    planner.in_keys = ["observation"]
    ex = ActionChunkExecutor(planner, execution_horizon=3)
    collector = Collector(env, ex, frames_per_batch=15, total_frames=15)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    steps = (batch[keys.ACTION][:, 0] % 100).tolist()
    assert steps == [0, 1, 2, 0, 1] * 3
    init = batch[IS_INIT].squeeze(-1).tolist()
    assert init == [True, False, False, False, False] * 3
    plan_ids = (batch[keys.ACTION][:, 0] // 100).tolist()
    # Plans advance monotonically, one per chunk actually started (possibly after a probe call).
    assert plan_ids == sorted(plan_ids) and len(set(plan_ids)) == 6


def test_policy_on_the_world_model_encoder():
    """The real world-model encoder (shared ViT over the two views) through the adapter: tokens,
    chunks and no gradients into the encoder."""
    from tclewm_rl.losses.flow_matching import FlowMatchingBCLoss
    from tclewm_rl.modules.encoder import MultiViewEncoder
    from tclewm_rl.modules.vit import ViT

    vit = ViT(image_size=32, patch_size=8, width=24, depth=1, heads=2)  # 4x4 patch grid
    wm_encoder = MultiViewEncoder(vit, num_views=2, latent_dim=8, proj_hidden=32)
    enc = ViewTokensAdapter(wm_encoder)
    policy = make_bc_policy(
        _cfg(token_dim=24), action_mean=torch.zeros(A), action_std=torch.ones(A), encoder=enc
    )
    td = _pixels_td(3)
    td.set(keys.ACTION_CHUNK, torch.rand(3, H, A) * 2 - 1)
    assert policy.visual_tokens(td).shape == (3, 34, 24)
    FlowMatchingBCLoss(policy)(td)["loss_bc"].backward()
    assert all(p.grad is None and not p.requires_grad for p in wm_encoder.parameters())
    assert not wm_encoder.training
    assert policy(td.exclude(keys.ACTION_CHUNK))[keys.ACTION_CHUNK].shape == (3, H, A)


def test_policy_output_is_an_ordinary_tensor():
    """Sampling runs under inference_mode; callers (collectors) must still be able to write into
    the returned chunk in place."""
    policy = make_bc_policy(_cfg(), action_mean=torch.zeros(A), action_std=torch.ones(A))
    td = TensorDict(
        {VISUAL_TOKENS: torch.randn(2, 34, 16), keys.TASK_ID: torch.zeros(2, dtype=torch.long)}, [2]
    )
    chunk = policy(td)[keys.ACTION_CHUNK]
    assert not chunk.is_inference()
    chunk.add_(1.0)


def test_policy_and_executor_pickle_for_collector_workers():
    """Multi-process collectors send the policy to their workers: it must survive pickling."""
    import pickle

    policy = make_bc_policy(
        _cfg(), action_mean=torch.zeros(A), action_std=torch.ones(A), encoder=PatchEncoder()
    )
    ex = ActionChunkExecutor(policy, execution_horizon=2)
    ex2 = pickle.loads(pickle.dumps(ex))
    assert isinstance(ex2.policy.encoder, PatchEncoder) and not ex2.policy.encoder.training
    tok, task, xi = torch.randn(2, 34, 16), torch.tensor([0, 1]), torch.randn(2, H, A)
    with torch.no_grad():
        torch.testing.assert_close(ex2.policy.sample(tok, task, noise=xi), policy.sample(tok, task, noise=xi))
