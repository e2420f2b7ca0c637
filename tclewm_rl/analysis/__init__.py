"""Analyses of the paper: the Monte Carlo study of the Raw LeWM objective and the representation
studies of frozen latents.

Representation functions take plain arrays (numpy or torch), one row per frame:

- ``z`` [N, D] latents (e.g. the frozen encoder's ``"latent"`` per frame),
- ``episode`` [N] int trajectory ids, ``step`` [N] int step within the episode, ``task`` [N] int ids,
- robot quantities for decoding as [N, K] arrays (``ee_pos`` [N, 3], ``gripper_qpos`` [N, 2], ...).

Modules: :mod:`.monte_carlo` (Fig. 2(a, b)), :mod:`.variance` (variance allocation, Figs. 2(c), 3(a)),
:mod:`.anova` (content attribution), :mod:`.decodability` (linear decodability),
:mod:`.latent_stats` (EP of the full latent, latent norms), :mod:`.attention` (attention rollout),
:mod:`.plots` (PNG figures).
"""

# torchrl.envs, imported below, imports MuJoCo, which fixes its GL backend then (tclewm_rl.gl).
from tclewm_rl.gl import default_headless_gl

default_headless_gl()

from tclewm_rl.analysis.anova import (  # noqa: E402
    FACTORS,
    ContentAttribution,
    content_attribution,
    progress_stage,
    sequential_anova,
)
from tclewm_rl.analysis.attention import attention_rollout, rollout_matrix, upsample_map  # noqa: E402
from tclewm_rl.analysis.decodability import (  # noqa: E402
    ORDERS,
    Decodability,
    decodability_table,
    linear_decodability,
    pearson_per_dim,
    split_episodes,
    temporal_difference,
)
from tclewm_rl.analysis.latent_stats import LatentEP, latent_ep, latent_norms  # noqa: E402
from tclewm_rl.analysis.monte_carlo import (  # noqa: E402
    MonteCarloConfig,
    MonteCarloDraws,
    MonteCarloResult,
    ep_curve,
    ep_grid,
    grid_values,
    mc_samples,
    run_monte_carlo,
    sample_draws,
)
from tclewm_rl.analysis.plots import (  # noqa: E402
    plot_attention_overlay,
    plot_mc_delta_ep,
    plot_mc_heatmap,
    plot_norm_histograms,
    plot_task_pca,
)
from tclewm_rl.analysis.variance import (  # noqa: E402
    VarianceAllocation,
    episode_indices,
    normalized_progress,
    variance_allocation,
    window_decomposition,
)

__all__ = [
    "FACTORS",
    "ORDERS",
    "ContentAttribution",
    "Decodability",
    "LatentEP",
    "MonteCarloConfig",
    "MonteCarloDraws",
    "MonteCarloResult",
    "VarianceAllocation",
    "attention_rollout",
    "content_attribution",
    "decodability_table",
    "ep_curve",
    "ep_grid",
    "episode_indices",
    "grid_values",
    "latent_ep",
    "latent_norms",
    "linear_decodability",
    "mc_samples",
    "normalized_progress",
    "pearson_per_dim",
    "plot_attention_overlay",
    "plot_mc_delta_ep",
    "plot_mc_heatmap",
    "plot_norm_histograms",
    "plot_task_pca",
    "progress_stage",
    "rollout_matrix",
    "run_monte_carlo",
    "sample_draws",
    "sequential_anova",
    "split_episodes",
    "temporal_difference",
    "upsample_map",
    "variance_allocation",
    "window_decomposition",
]
