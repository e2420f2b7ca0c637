"""The predictor as a TorchRL env over latents: specs, the reward, the state it carries."""

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from tclewm_rl.checkpoints import build_world_model
from tclewm_rl.modules import EncoderConfig, PredictorConfig, WorldModelConfig
from tclewm_rl.planning import (
    CTX_LATENT,
    CTX_VALID,
    LatentPlanningEnv,
    make_latent_env,
    make_start,
    normalized_action_bounds,
)


def _env(net, horizon=5):
    return LatentPlanningEnv(net, -2 * torch.ones(28), 2 * torch.ones(28), horizon=horizon)


@pytest.mark.parametrize("n", [1, 2, 3])
@pytest.mark.parametrize("batch", [(), (4,)])
def test_check_env_specs_passes(small_predictor, n, batch):
    env = _env(small_predictor)
    start = make_start(torch.randn(*batch, n, 16), torch.randn(*batch, n - 1, 28), torch.randn(*batch, 16),
                       history=3)  # fmt: skip
    check_env_specs(env, tensordict=env.reset(start))
    assert not env.batch_locked


def test_reward_is_the_goal_distance_at_the_last_planning_step_only(small_predictor):
    net = small_predictor
    env = _env(net, horizon=4)
    z0, goal = torch.randn(2, 3, 16), torch.randn(2, 16)
    past = torch.randn(2, 2, 28)
    plan = torch.randn(2, 4, 28).clamp(-2, 2)
    td = env.reset(make_start(z0, past, goal, history=3))
    steps = []
    for t in range(4):
        td["action"] = plan[:, t]
        td = env.step(td)
        steps.append(td["next"])
        td = td["next"].exclude("reward", "done", "terminated", "truncated")
    # the naive reference: the full forward on the last h frames of the growing sequence
    zs, acts = z0, torch.cat([past, plan], 1)
    for t in range(4):
        nxt = net(zs[:, -3:], acts[:, t : t + 3])[:, -1]
        zs = torch.cat([zs, nxt[:, None]], 1)
    rewards = torch.stack([s["reward"] for s in steps], 1).squeeze(-1)
    assert torch.equal(rewards[:, :3], torch.zeros(2, 3))
    torch.testing.assert_close(rewards[:, 3], -(zs[:, -1] - goal).square().sum(-1), rtol=1e-4, atol=1e-4)
    assert [bool(s["truncated"].all()) for s in steps] == [False, False, False, True]
    assert not any(bool(s["terminated"].any()) for s in steps)
    torch.testing.assert_close(steps[-1][CTX_LATENT], zs[:, -3:], rtol=1e-4, atol=1e-5)


def test_episode_start_context_grows_then_slides(small_predictor):
    net = small_predictor
    env = _env(net, horizon=5)
    z0, goal = torch.randn(16), torch.randn(16)
    td = env.reset(make_start(z0[None], torch.zeros(0, 28), goal, history=3))
    plan = torch.randn(5, 28).clamp(-2, 2)
    rollout = env.rollout(5, policy=_Replay(plan), tensordict=td, auto_reset=False)
    assert rollout[CTX_VALID].squeeze(-1).tolist() == [1, 2, 3, 3, 3]
    zs = z0[None, None]
    for t in range(5):
        nxt = net(zs[:, -3:], plan[None, max(0, t - 2) : t + 1])[:, -1]
        zs = torch.cat([zs, nxt[:, None]], 1)
    torch.testing.assert_close(rollout["next", CTX_LATENT][-1], zs[0, -3:], rtol=1e-4, atol=1e-5)


class _Replay:
    def __init__(self, plan):
        self.plan, self.t = plan, 0

    def __call__(self, td):
        td["action"] = self.plan[self.t]
        self.t += 1
        return td


def test_sliding_the_window_moves_the_cached_modulations_without_copying(small_predictor):
    from tclewm_rl.planning import CTX_MODULATION

    env = LatentPlanningEnv(small_predictor, -torch.ones(28), torch.ones(28), horizon=4)
    start = env.reset(make_start(torch.randn(3, 16), torch.randn(2, 28), torch.randn(16), history=3))
    assert list(start[CTX_MODULATION].keys()) == ["0", "1"]  # oldest first, one per context token
    with torch.no_grad():
        want = small_predictor.action_modulations(start["ctx_action"])  # [2, depth, 6D]
    torch.testing.assert_close(torch.stack([start[CTX_MODULATION, "0"], start[CTX_MODULATION, "1"]]), want)
    td = start.clone(False).set("action", torch.rand(28) * 2 - 1)
    nxt = env.step(td)["next"]
    # the newer token moved to the older slot by reference; the new action's modulation is the newest
    assert nxt[CTX_MODULATION, "0"].data_ptr() == start[CTX_MODULATION, "1"].data_ptr()
    with torch.no_grad():
        new = small_predictor.action_modulations(td["action"][None])[0]
    torch.testing.assert_close(nxt[CTX_MODULATION, "1"], new)


def test_window_modulations_are_what_each_predictor_takes(small_predictor, toy):
    tokens = [torch.randn(5, 2, 96) for _ in range(3)]  # [B, depth, 6D] per token, oldest first
    assert _env(small_predictor).window_modulations(tokens) is tokens  # one per token: no copy
    toy_tokens = [torch.randn(5, 4) for _ in range(2)]  # the toy stacks its window: [B, h, D]
    stacked = LatentPlanningEnv(toy, -torch.ones(4), torch.ones(4), horizon=2).window_modulations(toy_tokens)
    torch.testing.assert_close(stacked, torch.stack(toy_tokens, dim=1))


def test_predictor_stays_in_eval_mode(small_predictor):
    env = _env(small_predictor)
    env.train()
    assert not small_predictor.training


def test_reset_without_a_start_says_how_to_build_one(small_predictor):
    env = _env(small_predictor)
    with pytest.raises(KeyError, match="make_start"):
        env.reset()


def test_bad_inputs_are_refused(small_predictor):
    with pytest.raises(TypeError, match="planning interface"):
        LatentPlanningEnv(torch.nn.Linear(2, 2), -torch.ones(28), torch.ones(28), horizon=5)
    with pytest.raises(ValueError, match="low < high"):
        LatentPlanningEnv(small_predictor, torch.ones(28), torch.ones(28), horizon=5)
    with pytest.raises(ValueError, match="horizon"):
        LatentPlanningEnv(small_predictor, -torch.ones(28), torch.ones(28), horizon=0)
    with pytest.raises(ValueError, match="n - 1 actions"):
        make_start(torch.randn(3, 16), torch.zeros(3, 28), torch.randn(16), history=3)


def test_make_latent_env_bounds_are_the_raw_box_in_zscored_units():
    cfg = WorldModelConfig(
        EncoderConfig(image_size=16, patch_size=8, width=24, depth=1, heads=2, latent_dim=16, proj_hidden=32),
        PredictorConfig(depth=1, heads=2, dim_head=8, mlp_dim=32, proj_hidden=32),
    )
    mean, std = torch.linspace(-0.2, 0.2, 7), torch.linspace(0.1, 0.7, 7)
    env = make_latent_env(build_world_model(cfg, mean, std), horizon=5)
    lo, hi = env.action_spec.space.low, env.action_spec.space.high
    torch.testing.assert_close(lo[:7], (-1 - mean) / std)
    torch.testing.assert_close(hi[21:], (1 - mean) / std)
    torch.testing.assert_close(normalized_action_bounds(mean, std, 4)[0], lo)


@pytest.mark.parametrize("n", [1, 3])
def test_bf16_precision_runs_the_predictor_under_autocast(small_predictor, n):
    """precision="bf16": specs pass (the modulation cache in bf16), the latents and rewards stay
    fp32, and each prediction is the fp32 one to bf16's rounding (not the same bits)."""
    envs = {p: LatentPlanningEnv(small_predictor, -2 * torch.ones(28), 2 * torch.ones(28), horizon=3,
                                 precision=p) for p in ("fp32", "bf16")}  # fmt: skip
    start = make_start(torch.randn(4, n, 16), torch.randn(4, n - 1, 28), torch.randn(4, 16), history=3)
    check_env_specs(envs["bf16"], tensordict=envs["bf16"].reset(start.clone()))
    plan = torch.randn(4, 3, 28).clamp(-2, 2)
    out = {}
    for p, env in envs.items():
        td = env.reset(start.clone())
        assert td["ctx_modulation"].dtype == (torch.bfloat16 if p == "bf16" else torch.float32)
        for t in range(3):
            td["action"] = plan[:, t]
            td = env.step(td)["next"]
        assert td[CTX_LATENT].dtype == td["reward"].dtype == torch.float32
        out[p] = td
    z32, z16 = out["fp32"][CTX_LATENT], out["bf16"][CTX_LATENT]
    assert not torch.equal(z32, z16)  # bf16's matrix products did run
    torch.testing.assert_close(z16, z32, rtol=0.05, atol=0.05)
    torch.testing.assert_close(out["bf16"]["reward"], out["fp32"]["reward"], rtol=0.05, atol=0.1)


def test_unknown_precision_is_refused(small_predictor):
    with pytest.raises(ValueError, match="precision='fp16' must be one of"):
        LatentPlanningEnv(small_predictor, -torch.ones(28), torch.ones(28), horizon=5, precision="fp16")
