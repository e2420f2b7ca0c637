"""The tiny comparison budget the end-to-end tests of ``tclewm_rl.experiments`` share: 2 demos, 2 WM /
2 BC steps, 1 seed, 1 rollout of 16 steps, no baselines; every stage runs for real."""

TINY = dict(
    seeds=1, demos_per_task=2, wm_steps=2, wm_batch_size=4, num_directions=32, bc_steps=2, bc_batch_size=8,
    rollouts_per_task=1, eval_seeds=1, eval_max_steps=16, videos=0, attention_episodes=0, threads=1,
    progress=False, n_boot=200, preset="cpu", precision="fp32", baselines=["none"],
)  # fmt: skip
SMOKE_TASKS = ["pick_place_bowl", "open_drawer"]
# the single-task setting on two smoke tasks at that budget
SINGLE_TASK = dict(suite=["smoke"], tasks=SMOKE_TASKS, setting="single-task", **TINY)
