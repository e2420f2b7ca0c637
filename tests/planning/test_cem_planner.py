"""CEM on TorchRL's CEMPlanner: it finds a known optimum, keeps LeWM's additions, and does the
same work as the bare batched loop."""

import pytest
import torch
from tensordict import TensorDict

from tclewm_rl.planning import LatentCEMPlanner, LatentPlanningEnv, bare_cem_plan, make_start

GOAL = torch.tensor([1.0, -0.5, 4.0, -4.0])  # dims 2 and 3 lie beyond reach (0.5 · 5 blocks = 2.5)
BEST_FINAL = torch.tensor([1.0, -0.5, 2.5, -2.5])  # the optimum's final latent: cost 2 · 1.5² = 4.5


def _toy_start(env, batch=()):
    z0 = torch.zeros(*batch, 1, 4)
    return env.reset(make_start(z0, torch.zeros(*batch, 0, 4), GOAL.expand(*batch, 4), history=env.history))


def _final(toy, plan):
    return plan.sum(-2) * toy.gain  # z0 = 0


@pytest.mark.parametrize("rollout", ["step", "rollout"])
@pytest.mark.parametrize("batch", [(), (2,)])
def test_finds_the_known_optimum_of_a_quadratic_toy(toy, batch, rollout):
    torch.manual_seed(0)
    env = LatentPlanningEnv(toy, -torch.ones(4), torch.ones(4), horizon=5)
    planner = LatentCEMPlanner(env, 5, optim_steps=30, num_candidates=300, top_k=30, rollout=rollout)
    out = planner(_toy_start(env, batch))
    plan = out["plan"]
    assert plan.shape == (*batch, 5, 4)
    torch.testing.assert_close(_final(toy, plan), BEST_FINAL.expand(*batch, 4), atol=0.03, rtol=0)
    # unreachable dims: the unique optimum is every action at its bound
    assert bool((plan[..., 2] > 0.97).all()) and bool((plan[..., 3] < -0.97).all())
    assert torch.equal(out["action"], plan[..., 0, :])
    assert torch.equal(out["next", "_plan_mean"], plan)


def test_a_planner_that_ignores_the_reward_does_not_find_it(toy):
    """The test above can fail: one CEM iteration (a random pick) lands far from the optimum."""
    torch.manual_seed(0)
    env = LatentPlanningEnv(toy, -torch.ones(4), torch.ones(4), horizon=5)
    plan = LatentCEMPlanner(env, 5, optim_steps=1, num_candidates=300, top_k=30)(_toy_start(env))["plan"]
    assert (_final(toy, plan) - BEST_FINAL).abs().max() > 0.5


def test_warm_start_shifts_the_previous_plan_and_resets_on_is_init(toy):
    env = LatentPlanningEnv(toy, -torch.ones(4), torch.ones(4), horizon=5)
    planner = LatentCEMPlanner(env, 5, optim_steps=2, num_candidates=10, top_k=3, execute_blocks=2)
    prev = torch.arange(40.0).reshape(2, 5, 4)
    td = TensorDict({"_plan_mean": prev, "is_init": torch.tensor([[False], [True]])}, [2])
    mean = planner.initial_mean(td)[:, 0]
    assert torch.equal(mean[0, :3], prev[0, 2:]) and torch.equal(mean[0, 3:], torch.zeros(2, 4))
    assert torch.equal(mean[1], torch.zeros(5, 4))
    off = LatentCEMPlanner(env, 5, optim_steps=2, num_candidates=10, top_k=3, warm_start=False)
    assert torch.equal(off.initial_mean(td), torch.zeros(2, 1, 5, 4))


def test_warm_start_from_a_good_plan_beats_a_cold_start(toy):
    """One iteration from the shifted previous plan (kept as candidate 0) ends nearer the optimum
    than one from zeros."""
    env = LatentPlanningEnv(toy, -torch.ones(4), torch.ones(4), horizon=5)
    planner = LatentCEMPlanner(env, 5, optim_steps=1, num_candidates=50, top_k=5, execute_blocks=1)
    start = _toy_start(env)
    prev = torch.tensor([0.5, -0.25, 1.0, -1.0]).expand(5, 4)  # after the shift: 4 of these, then 0
    cost = lambda plan: float((_final(toy, plan) - GOAL).square().sum())  # noqa: E731
    torch.manual_seed(1)
    warm = planner(start.clone().update({"_plan_mean": prev.clone()}))["plan"]
    torch.manual_seed(1)
    cold = planner(start.clone())["plan"]
    assert cost(warm) < cost(cold) - 5  # the shifted plan alone costs 8, zeros 33.25


@pytest.mark.parametrize("rollout", ["step", "rollout"])
def test_torchrl_planner_and_bare_loop_give_the_same_plan(small_predictor, rollout):
    env = LatentPlanningEnv(small_predictor, -2 * torch.ones(28), 2 * torch.ones(28), horizon=5)
    start = env.reset(make_start(torch.randn(3, 16), torch.randn(2, 28), torch.randn(16), history=3))
    planner = LatentCEMPlanner(env, 5, optim_steps=4, num_candidates=40, top_k=6, rollout=rollout)
    torch.manual_seed(5)
    a = planner(start.clone())["plan"]
    torch.manual_seed(5)
    b = bare_cem_plan(env, start, optim_steps=4, num_candidates=40, top_k=6)
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
    assert bool((a.abs() <= 2).all())


@pytest.mark.parametrize("n", [3, 1])
def test_computing_the_shared_context_once_gives_the_same_plan(small_predictor, n):
    """The start's context, shared by every candidate, is computed once per step (shared_prefix);
    the plans equal those of the per-row path, for a full context and an episode's first frame."""
    env = LatentPlanningEnv(small_predictor, -2 * torch.ones(28), 2 * torch.ones(28), horizon=5)
    z, a = torch.randn(n, 16), torch.randn(n - 1, 28)
    start = env.reset(make_start(z, a, torch.randn(16), history=3))
    planner = LatentCEMPlanner(env, 5, optim_steps=4, num_candidates=40, top_k=6)
    plans = {}
    for share in (True, False):
        small_predictor.predictor.share_prefix = share
        try:
            torch.manual_seed(5)
            plans[share] = (planner(start.clone())["plan"], bare_cem_plan(env, start, optim_steps=4,
                            num_candidates=40, top_k=6))  # fmt: skip
        finally:
            small_predictor.predictor.share_prefix = True
    for a, b in zip(plans[True], plans[False]):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_bad_settings_are_refused(toy):
    env = LatentPlanningEnv(toy, -torch.ones(4), torch.ones(4), horizon=5)
    with pytest.raises(ValueError, match="horizon=3"):
        LatentCEMPlanner(env, 3)
    with pytest.raises(ValueError, match="top_k"):
        LatentCEMPlanner(env, 5, num_candidates=10, top_k=20)
    with pytest.raises(ValueError, match="execute_blocks"):
        LatentCEMPlanner(env, 5, execute_blocks=6)
    with pytest.raises(ValueError, match="rollout"):
        LatentCEMPlanner(env, 5, rollout="scan")
    with pytest.raises(ValueError, match="workers=0"):
        LatentCEMPlanner(env, 5, workers=0)
    with pytest.raises(ValueError, match="rollout='step'"):
        LatentCEMPlanner(env, 5, workers=2, rollout="rollout")


@pytest.mark.parametrize("batch", [(), (2,)])
def test_candidates_split_over_worker_threads_give_the_same_plan(toy, batch):
    """workers=3: every candidate is stepped once, on a worker thread with one torch thread, and the
    plan is the one-thread plan (the toy's arithmetic does not depend on the batch)."""
    import threading

    seen = []

    class Spy(type(toy)):
        def predict_next(self, latent, modulation, num_valid=None):
            seen.append((threading.current_thread().name, torch.get_num_threads(), latent.shape[:-2]))
            return super().predict_next(latent, modulation, num_valid)

    env = LatentPlanningEnv(Spy(), -torch.ones(4), torch.ones(4), horizon=5)
    plans, calls = {}, {}
    for w in (1, 3):
        calls[w] = len(seen)
        torch.manual_seed(0)
        planner = LatentCEMPlanner(env, 5, optim_steps=4, num_candidates=100, top_k=10, workers=w)
        plans[w] = planner(_toy_start(env, batch))["plan"]
    assert torch.equal(plans[1], plans[3])
    split = seen[calls[3] :]  # the workers=3 call: 4 iterations × 5 steps × 3 chunks
    assert len(split) == 4 * 5 * 3 and all(name.startswith("cem") and n == 1 for name, n, _ in split)
    sizes = sorted(s[-1] for *_, s in split)  # 100 candidates in 3 shares, at every step
    assert sizes == [33] * 40 + [34] * 20


def test_bf16_planner_and_bare_loop_give_the_same_plan(small_predictor):
    """Under bf16 autocast the TorchRL planner and the bare loop still plan alike (the same batches:
    the same kernels), and the plan stays within the bounds."""
    env = LatentPlanningEnv(small_predictor, -2 * torch.ones(28), 2 * torch.ones(28), horizon=5,
                            precision="bf16")  # fmt: skip
    start = env.reset(make_start(torch.randn(3, 16), torch.randn(2, 28), torch.randn(16), history=3))
    planner = LatentCEMPlanner(env, 5, optim_steps=3, num_candidates=40, top_k=6)
    torch.manual_seed(5)
    a = planner(start.clone())["plan"]
    torch.manual_seed(5)
    b = bare_cem_plan(env, start, optim_steps=3, num_candidates=40, top_k=6)
    assert a.dtype == torch.float32 and bool((a.abs() <= 2).all())
    torch.testing.assert_close(a, b, rtol=0.05, atol=0.05)


def test_bf16_autocast_reaches_the_worker_threads(small_predictor, monkeypatch):
    """Autocast is per thread: the env enters it in each step, so the workers' predictions run
    under it too (and every prediction of a call does)."""
    import threading

    seen = []
    inner = small_predictor.predictor.predict_next

    def spy(*args, **kwargs):
        seen.append((threading.current_thread().name, torch.is_autocast_enabled("cpu")))
        return inner(*args, **kwargs)

    monkeypatch.setattr(small_predictor.predictor, "predict_next", spy)
    env = LatentPlanningEnv(small_predictor, -2 * torch.ones(28), 2 * torch.ones(28), horizon=5,
                            precision="bf16")  # fmt: skip
    start = env.reset(make_start(torch.randn(3, 16), torch.randn(2, 28), torch.randn(16), history=3))
    plan = LatentCEMPlanner(env, 5, optim_steps=2, num_candidates=40, top_k=6, workers=2)(start)["plan"]
    assert bool(plan.isfinite().all()) and bool((plan.abs() <= 2).all())
    assert len(seen) == 2 * 2 * 5 and all(on for _, on in seen)  # iterations x workers x steps
    assert {name for name, _ in seen} != {threading.current_thread().name}  # on the workers


def test_compiled_bf16_planner_on_worker_threads_is_refused_before_it_can_hang(small_predictor):
    """bf16 + compiled + worker threads hung at its first call (2026-12-25, docs/planning.md Speed):
    the planner refuses it before any thread starts, and so does the protocol's config; one worker,
    or the eager predictor, still plans."""
    from tclewm_rl.planning.protocol import PlanConfig

    env = LatentPlanningEnv(small_predictor, -2 * torch.ones(28), 2 * torch.ones(28), horizon=5,
                            precision="bf16")  # fmt: skip
    start = env.reset(make_start(torch.randn(3, 16), torch.randn(2, 28), torch.randn(16), history=3))
    small_predictor.predictor.compile_planning(threads=1)
    try:
        with pytest.raises(RuntimeError, match="use workers=1"):
            LatentCEMPlanner(env, 5, optim_steps=2, num_candidates=40, top_k=6, workers=2)(start.clone())
    finally:
        small_predictor.predictor.compile_planning(False)
    plan = LatentCEMPlanner(env, 5, optim_steps=2, num_candidates=40, top_k=6, workers=2)(start.clone())[
        "plan"
    ]
    assert bool(plan.isfinite().all())  # eager bf16 on workers: allowed
    with pytest.raises(ValueError, match="--planner-workers 1"):
        PlanConfig(
            wm_checkpoint="runs/wm",
            suite="smoke",
            compile_planner=True,
            planner_precision="bf16",
            planner_workers=2,
        )
    PlanConfig(
        wm_checkpoint="runs/wm",
        suite="smoke",
        compile_planner=True,
        planner_precision="bf16",
        planner_workers=1,
    )
