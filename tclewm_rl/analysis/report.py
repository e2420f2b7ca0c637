"""Representation report over trained world-model checkpoints (``examples/analyze.py``).

:func:`analyze_checkpoints` encodes the frames of a dataset with every frozen encoder (eval mode,
no gradients, batched) and runs the paper's representation studies (appendix "Representation
Analysis Details" and "Additional Latent-Space Analysis") on the latents:

- variance allocation, windows of W = 4 frames: the paper groups "consecutive cached
  representations ... into windows of four frames"; that literal reading (consecutive stored
  frames, stride 1) is the primary row, and the same statistic with the frames spaced like the
  training windows (stride = the checkpoint's frame skip k) is reported beside it;
- content attribution: PCA top 8 + sequential ANOVA task -> progress stage (10 bins of normalised
  time within the episode, one mean per (task, stage) cell) -> trajectory -> unexplained (what
  none of them explains; not the within-window residual r, see :mod:`tclewm_rl.analysis.anova`);
- linear decodability of end-effector (``ee_pos``), gripper (``gripper_qpos``) and joints
  (``joint_pos``), for state, velocity and acceleration (differences between consecutive stored
  frames), per task with 20 % of the episodes held out, ridge lambda = 0.1;
- EP loss of the full latent in units of 1e-2 (the paper's table), evaluated batch-wise with
  N frames per batch, N fixed in advance: the checkpoint's training batch size (what SIGReg saw
  in training; :data:`DEFAULT_EP_BATCH_SIZE` = 128, the paper's training batch, for a checkpoint
  that does not record one; ``--ep-batch-size`` overrides both). The paper does not state its N,
  and N sets the N(0, I) floor ``ep_null_mean() / N``, so N and that floor are reported beside
  the value; plus the population value;
- object-pose decodability: the privileged positions of the objects each task names, decoded
  (same protocol, state only) from z and from the BC head's visual tokens, for every checkpoint
  and optionally an untrained encoder of the same architecture (:mod:`tclewm_rl.analysis.object_poses`);
- latent norm histograms (all checkpoints on one figure), per-task 3-D PCA coloured by progress,
  attention rollout at the grasp moment on both cameras (middle frame where the dataset has no
  ``("next", "grasped")`` flag, or the episode never grasps; the report says which).

Outputs in ``out``: ``report.md`` (every figure, checkpoints side by side), ``report.json`` and the
PNGs. ``report.json`` schema (format ``tclewm-rl/analysis-report/2``)::

    {
      "format": "tclewm-rl/analysis-report/2",
      "created": "2026-12-14T22:00:00Z",
      "labels": ["raw", "tc"],                   # column order; Delta = labels[1] - labels[0]
      "delta": {"a": "raw", "b": "tc"} | null,    # set when exactly two checkpoints
      "data": {"path": str, "episodes_total": int, "frames_total": int, "episodes": int,
               "frames": int, "episode_ids": [int], "tasks": {"<task id>": "<name>"},
               "subsampled": bool},
      "config": {...},                            # ReportConfig fields, resolved
      "checkpoints": {label: {"path": str, "method": str, "preset": str, "step": int,
                              "latent_dim": int, "frame_skip": int, "window": int,
                              "image_size": int, "views": [str], "trained_on": str,
                              "train_batch_size": int | null}},
      "metrics": [{"key": str, "section": str, "name": str}],   # table rows, in order
      "scalars": {label: {metric key: float}},   # every table number (NaN written as null)
      "deltas": {metric key: float | null},      # scalars[b] - scalars[a] (only with two)
      "details": {label: {
          "variance_allocation": {"consecutive" | "training_stride":
              {"var_mean", "var_residual", "var_total", "residual_share", "v_c", "v_eps",
               "n_windows", "frame_skip", "window"}},
          "content_attribution": {"shares": {task, progress, trajectory, unexplained},
                                  "per_component": [[4 floats]], "explained_variance_ratio": [...]},
          "decodability": {"ee" | "gripper" | "joints": {"state" | "velocity" | "acceleration":
              {"pearson", "per_task": {"<task id>": float}, "per_dim": [...], "n_fit", "n_test"}}},
          "ep": {"batch": {"loss_1e2", "null_loss_1e2", "statistic", "batch_size", "num_proj",
                           "batch_size_source"},   # N and where it came from (see above)
                 "population": {same fields but batch_size_source}},
          "latent_norms": {"dim_normalised" | "mean_normalised": {"mean", "std", "p05", "p50", "p95"}}}},
      "object_poses": null | {"frames": int, "episodes": int, "labels": [str],  # + "random" if probed
          "objects": {"<task id>": {"task", "objects": [str], "dims": [int]}},
          "z" | "tokens": {label: {"pearson", "per_task", "per_dim", "n_fit", "n_test"}}},
      "attention": [{"episode": int, "task": int, "frame": int, "moment": "grasp" | "middle",
                     "figure": str}],
      "figures": {"summary": str, "norm_histograms": str, "task_pca": {label: str}, "attention": [str]},
      "notes": [str],
      "seconds": {"load": float, "encode": float, "analysis": float, "figures": float, "total": float}
    }

Metric keys (``scalars``) are ``variance/{consecutive,training_stride}/{var_mean,var_residual,
var_total,residual_share}``, ``attribution/{task,progress,trajectory,unexplained}``,
``decodability/{ee,gripper,joints}/{state,velocity,acceleration}``, ``ep/batch_size``,
``ep/loss_1e2``, ``ep/null_loss_1e2``, ``ep/population_loss_1e2``,
``norms/dim_normalised_{mean,std}``, ``norms/mean_normalised_std``, ``object_pose/{z,tokens}``
(where the dataset has object poses).

Changes from format ``/1`` (2026-12-15): the content-attribution share that task, progress and
trajectory leave is ``unexplained`` (was ``residual``, easily confused with r = z − z̄); the EP
batch size N defaults to the checkpoint's training batch size (was a fixed 256) and is recorded as
``ep/batch_size``, ``details.ep.batch.batch_size_source`` and ``checkpoints.train_batch_size``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tclewm_rl import keys
from tclewm_rl.analysis.anova import FACTORS, content_attribution
from tclewm_rl.analysis.attention import attention_rollout
from tclewm_rl.analysis.decodability import ORDERS, linear_decodability
from tclewm_rl.analysis.latent_stats import latent_ep, latent_norms
from tclewm_rl.analysis.object_poses import encode_features
from tclewm_rl.analysis.plots import plot_attention_overlay, plot_norm_histograms, plot_summary, plot_task_pca
from tclewm_rl.analysis.variance import variance_allocation
from tclewm_rl.config import config_field as _f

log = logging.getLogger(__name__)

__all__ = [
    "REPORT_FORMAT",
    "DEFAULT_EP_BATCH_SIZE",
    "DECODE_TARGETS",
    "ReportConfig",
    "EncoderCheckpoint",
    "load_encoder",
    "select_episodes",
    "encode_frames",
    "attention_frames",
    "analyze_latents",
    "plot_summary",
    "analyze_checkpoints",
    "object_pose_section",
]

REPORT_FORMAT = "tclewm-rl/analysis-report/2"
REPORT_MD = "report.md"
REPORT_JSON = "report.json"
# N of the batch-wise EP for a checkpoint that records no training batch size: the paper's / LeWM's
# world-model training batch (fixed in advance, like the training batch size it stands in for).
DEFAULT_EP_BATCH_SIZE = 128
# Decoding targets of the paper's Fig. 3(c): name -> proprio key.
DECODE_TARGETS: dict[str, tuple[str, str]] = {
    "ee": keys.EE_POS,
    "gripper": keys.GRIPPER_QPOS,
    "joints": keys.JOINT_POS,
}
_TARGET_TITLES = {
    "ee": "end-effector (ee_pos)",
    "gripper": "gripper (gripper_qpos)",
    "joints": "joints (joint_pos)",
}


@dataclass
class ReportConfig:
    """Protocol of the representation report (every field is a ``--flag`` of ``examples/analyze.py``).

    Defaults are the paper's protocol; ``max_frames`` and ``attention_episodes`` only bound the work.

    Examples:
        >>> ReportConfig().ep_batch_size is None, ReportConfig().ridge_alpha  # None: training batch
        (True, 0.1)
        >>> ReportConfig(window=1)
        Traceback (most recent call last):
        ...
        ValueError: window=1 must be >= 2 (W = 1 makes the residual identically zero)
    """

    max_frames: int | None = _f(
        None,
        "analyse at most this many frames: whole episodes, a seeded task-balanced subsample (default: all)",
    )
    batch_size: int = _f(256, "frames per encoder forward pass")
    device: str = _f("cpu", "auto, cpu or cuda[:N]")
    window: int = _f(4, "W, frames per variance-allocation window")
    frame_skip: int | None = _f(
        None, "stride of the secondary 'training_stride' windows (default: checkpoint's)"
    )
    n_components: int = _f(8, "principal components of the content attribution")
    n_stages: int = _f(10, "progress stages of the content attribution")
    targets: tuple[str, ...] = _f(("ee", "gripper", "joints"), "decoded quantities: ee, gripper, joints")
    test_fraction: float = _f(0.2, "share of each task's episodes held out for decodability")
    ridge_alpha: float = _f(0.1, "ridge coefficient lambda of the decodability probe")
    ep_batch_size: int | None = _f(
        None,
        "N, frames per batch of the EP loss (default: each checkpoint's training batch size, "
        f"{DEFAULT_EP_BATCH_SIZE} if it records none)",
    )
    ep_num_proj: int = _f(1024, "random directions of the EP loss")
    ep_max_samples: int = _f(16384, "frames subsampled for the population EP")
    pca_max_tasks: int = _f(10, "tasks shown in the per-task PCA figure")
    attention_episodes: int = _f(3, "episodes (one per task first) shown in the attention rollout")
    object_poses: bool = _f(True, "decode the task's object poses from z and the BC visual tokens")
    object_pose_max_frames: int = _f(
        4000, "frames (whole episodes, task-balanced) of the object-pose probe: the tokens are wide"
    )
    random_encoder_seed: int | None = _f(
        None, "also probe object poses on an untrained encoder of the same architecture (this seed)"
    )
    seed: int = _f(0, "seed of the subsample, splits, EP directions and PCA")
    progress: bool = _f(True, "show progress bars")
    threads: int = _f(0, "torch intra-op threads (0: torch's default)")

    def __post_init__(self):
        self.targets = tuple(self.targets)
        if self.max_frames is not None and self.max_frames < 8:
            raise ValueError(f"max_frames={self.max_frames} must be >= 8 (or None for all frames)")
        for name in ("batch_size", "n_components", "n_stages", "ep_num_proj", "pca_max_tasks"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if self.window < 2:
            raise ValueError(f"window={self.window} must be >= 2 (W = 1 makes the residual identically zero)")
        if self.frame_skip is not None and self.frame_skip < 1:
            raise ValueError(f"frame_skip={self.frame_skip} must be >= 1 (or None: the checkpoint's)")
        if (self.ep_batch_size is not None and self.ep_batch_size < 2) or self.ep_max_samples < 2:
            raise ValueError(
                f"ep_batch_size={self.ep_batch_size} and ep_max_samples={self.ep_max_samples} must be >= 2"
            )
        if not 0 < self.test_fraction < 1:
            raise ValueError(f"test_fraction={self.test_fraction} must be in (0, 1)")
        if self.ridge_alpha < 0:
            raise ValueError(f"ridge_alpha={self.ridge_alpha} must be >= 0")
        if self.object_pose_max_frames < 8:
            raise ValueError(f"object_pose_max_frames={self.object_pose_max_frames} must be >= 8")
        if self.attention_episodes < 0 or self.threads < 0:
            raise ValueError(
                f"attention_episodes={self.attention_episodes} and threads={self.threads} must be >= 0"
            )
        bad = [t for t in self.targets if t not in DECODE_TARGETS]
        if bad or not self.targets:
            raise ValueError(f"targets={self.targets} must be a non-empty subset of {sorted(DECODE_TARGETS)}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# ----------------------------------------------------------------------------------------------
# Checkpoints and frames
# ----------------------------------------------------------------------------------------------
@dataclass
class EncoderCheckpoint:
    """A frozen encoder and what the report needs to know about its checkpoint
    (:func:`load_encoder` builds one from ``checkpoint.pt``).

    Examples:
        >>> from tclewm_rl.modules.factories import make_encoder
        >>> from tclewm_rl.modules.presets import EncoderConfig
        >>> ec = EncoderConfig(image_size=16, patch_size=8, width=24, depth=1, heads=2, latent_dim=8,
        ...                    proj_hidden=16)
        >>> ck = EncoderCheckpoint("tc", "runs/wm_tc", make_encoder(ec).eval(), method="tc", preset="cpu",
        ...                        step=0, latent_dim=8, frame_skip=4, window=4, image_size=16,
        ...                        views=ec.views)
        >>> ck.info()["views"], "encoder" in ck.info()
        (['agentview', 'wrist'], False)
    """

    label: str
    path: str
    encoder: torch.nn.Module  # MultiViewEncoder, eval mode, requires_grad False
    method: str
    preset: str
    step: int
    latent_dim: int
    frame_skip: int
    window: int
    image_size: int
    views: tuple[str, ...]
    trained_on: str = ""
    train_batch_size: int | None = None  # windows per training step (global), None if unrecorded
    encoder_config: dict | None = None  # the EncoderConfig fields (architecture of a random twin)

    def info(self) -> dict:
        d = {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name not in ("encoder", "label", "encoder_config")
        }
        d["views"] = list(self.views)
        return d


def load_encoder(path, *, label: str | None = None, device="cpu") -> EncoderCheckpoint:
    """The frozen encoder of a world-model checkpoint (``checkpoint.pt`` or its run directory)."""
    from tclewm_rl.checkpoints import load_world_model

    wm, meta = load_world_model(path, device=device)
    enc = wm["encoder"].module
    enc.eval().requires_grad_(False)
    tc, mc = meta["train_config"], meta["model_config"]["encoder"]
    return EncoderCheckpoint(
        label=label or str(tc.get("method", "wm")),
        path=str(path),
        encoder=enc,
        method=str(tc.get("method", "?")),
        preset=str(tc.get("preset", "?")),
        step=int(meta["step"]),
        latent_dim=int(mc["latent_dim"]),
        frame_skip=int(tc.get("frame_skip", 1)),
        window=int(tc.get("window", 4)),
        image_size=int(mc["image_size"]),
        views=tuple(mc["views"]),
        trained_on=str(meta.get("dataset", {}).get("path", "")),
        train_batch_size=int(tc["batch_size"]) if tc.get("batch_size") else None,
        encoder_config=dict(mc),
    )


def _check_fits(ds, ckpt: EncoderCheckpoint) -> None:
    schema = ds.schema or {}
    have = [v for _, v in ds.pixel_keys]
    missing = [v for v in ckpt.views if v not in have]
    if missing:
        raise ValueError(
            f"checkpoint {ckpt.path} encodes views {list(ckpt.views)} but dataset {ds.path} has camera views "
            f"{have} (missing {missing}); analyse a dataset collected with those cameras"
        )
    for v in ckpt.views:
        shape = schema.get(f"{keys.PIXELS}/{v}", {}).get("shape")
        if shape is not None and tuple(shape[-2:]) != (ckpt.image_size, ckpt.image_size):
            raise ValueError(
                f"checkpoint {ckpt.path} expects {ckpt.image_size}x{ckpt.image_size} px images but dataset "
                f"{ds.path} stores {v} images of {shape[-2]}x{shape[-1]} px; analyse a dataset rendered at "
                f"--image-size {ckpt.image_size} (the one the model was trained on) or a matching checkpoint"
            )


def _check_targets(ds, targets: Sequence[str]) -> None:
    have = set(ds.keys)
    missing = [f"{k[0]}/{k[1]}" for t in targets for k in [DECODE_TARGETS[t]] if k not in have]
    if missing:
        present = sorted(f"{k[0]}/{k[1]}" for k in ds.proprio_keys)
        usable = [t for t in targets if DECODE_TARGETS[t] in have]
        hint = (
            f"pass --targets {' '.join(usable)} to decode only those present"
            if usable
            else ("collect the dataset with the env's proprio observations")
        )
        raise ValueError(
            f"dataset {ds.path} lacks the proprio keys {missing} needed for linear decodability "
            f"(present: {present or 'none'}); {hint}"
        )


def select_episodes(lengths, task_ids, max_frames: int | None, *, seed: int = 0) -> np.ndarray:
    """Episode ids to analyse: all, or whole episodes up to ``max_frames`` frames, task-balanced.

    Episodes are shuffled (seeded) within each task and taken round-robin over tasks while they
    fit the budget, so every task keeps episodes (decodability needs >= 2 per task) and windows and
    temporal differences never see a cut episode. Returned sorted.

    Examples:
        >>> select_episodes([10, 10, 10, 10], [0, 0, 1, 1], 25).tolist()
        [0, 2]
    """
    lengths, task_ids = np.asarray(lengths), np.asarray(task_ids)
    if max_frames is None or lengths.sum() <= max_frames:
        return np.arange(len(lengths))
    rng = np.random.default_rng(seed)
    queues = [list(rng.permutation(np.flatnonzero(task_ids == t))) for t in np.unique(task_ids)]
    chosen, total = [], 0
    while any(queues):
        for q in queues:
            while q and total + lengths[q[0]] > max_frames:
                q.pop(0)  # does not fit: try this task's next episode
            if q:
                e = q.pop(0)
                chosen.append(int(e))
                total += int(lengths[e])
    if not chosen:
        raise ValueError(
            f"max_frames={max_frames} is smaller than every episode (shortest {int(lengths.min())} frames); "
            "raise --max-frames"
        )
    return np.sort(np.array(chosen))


@torch.no_grad()
def encode_frames(
    encoders: Mapping[str, torch.nn.Module],
    data,
    rows,
    views: Sequence[str],
    *,
    batch_size: int = 256,
    device="cpu",
    progress: bool = True,
) -> dict[str, np.ndarray]:
    """Latents [N, D] of the stored frames ``rows`` under every (frozen) encoder.

    Each batch of pixels is read once from the memory map and passed through all encoders.

    Args:
        encoders: label -> :class:`~tclewm_rl.modules.encoder.MultiViewEncoder` (eval mode).
        data: the dataset's rows (``DemoDataset.data``), holding ``("pixels", view)`` uint8 [3, H, W].
        rows: [N] row indices.
        views: camera names in the encoders' order.
    """
    feats = encode_features(
        encoders, data, rows, views, tokens=False, batch_size=batch_size, device=device, progress=progress
    )
    return {k: d["z"] for k, d in feats.items()}


def attention_frames(ds, episodes: Sequence[int], n: int) -> list[dict]:
    """Up to ``n`` (episode, frame) picks for the attention rollout, one per task first.

    The frame is the grasp moment, the first observation with the target lifted (the row after the
    first ``("next", "grasped")`` = True); ``moment = "middle"`` (the middle frame) where the dataset
    has no grasp flag or the episode never grasps.
    """
    if n <= 0 or len(episodes) == 0:
        return []
    tasks = ds.episode_task_ids.numpy()
    eps = np.asarray(episodes)
    order = []  # one per task (in task order), then the remaining episodes
    for t in np.unique(tasks[eps]):
        order.append(int(eps[tasks[eps] == t][0]))
    order += [int(e) for e in eps if int(e) not in order]
    has_flag = (keys.NEXT, keys.GRASPED) in set(ds.keys)
    picks = []
    for e in order[:n]:
        length = int(ds.episode_lengths[e])
        frame, moment = length // 2, "middle"
        if has_flag:
            g = ds.episode(e).get((keys.NEXT, keys.GRASPED)).reshape(length, -1).any(-1)
            hit = torch.nonzero(g).flatten()
            if hit.numel():
                frame, moment = min(int(hit[0]) + 1, length - 1), "grasp"
        picks.append({"episode": e, "task": int(tasks[e]), "frame": frame, "moment": moment})
    return picks


# ----------------------------------------------------------------------------------------------
# Metrics
# ----------------------------------------------------------------------------------------------
def _va_dict(va, window: int, frame_skip: int) -> dict:
    v_c, v_eps = va.to_mc_coordinates(window)
    return {
        "var_mean": va.var_mean,
        "var_residual": va.var_residual,
        "var_total": va.var_total,
        "residual_share": va.residual_share,
        "v_c": v_c,
        "v_eps": v_eps,
        "n_windows": va.n_windows,
        "frame_skip": frame_skip,
        "window": window,
    }


def _ep_dict(res, **extra) -> dict:
    return {
        "loss_1e2": 100.0 * res.loss,
        "null_loss_1e2": 100.0 * res.null_loss,
        "statistic": res.statistic,
        "batch_size": res.n_samples,
        "num_proj": res.num_proj,
        **extra,
    }


def ep_batch_size(cfg: ReportConfig, ckpt: EncoderCheckpoint | None = None) -> tuple[int, str]:
    """N of the batch-wise EP and where it comes from: ``--ep-batch-size``, else the checkpoint's
    training batch size, else :data:`DEFAULT_EP_BATCH_SIZE`. Never chosen to match a reference.

    Examples:
        >>> ep_batch_size(ReportConfig())
        (128, 'default')
        >>> ep_batch_size(ReportConfig(ep_batch_size=64))
        (64, 'ep_batch_size option')
    """
    if cfg.ep_batch_size is not None:
        return cfg.ep_batch_size, "ep_batch_size option"
    if ckpt is not None and ckpt.train_batch_size:
        return ckpt.train_batch_size, "checkpoint training batch size"
    return DEFAULT_EP_BATCH_SIZE, "default"


def _summary(x: np.ndarray) -> dict:
    q = np.quantile(x, [0.05, 0.5, 0.95])
    return {
        "mean": float(x.mean()),
        "std": float(x.std()),
        "p05": float(q[0]),
        "p50": float(q[1]),
        "p95": float(q[2]),
    }


def analyze_latents(
    z,
    task,
    episode,
    step,
    targets: Mapping[str, np.ndarray],
    cfg: ReportConfig,
    *,
    frame_skip: int = 4,
    ep_n: tuple[int, str] | None = None,
) -> tuple[dict, list[str]]:
    """Every numeric study of the report on one latent set.

    Args:
        z: latents [N, D]; task, episode, step: [N] (see :mod:`tclewm_rl.analysis`).
        targets: name -> [N, K] robot quantities to decode (e.g. ``{"ee": ee_pos}``).
        cfg: the protocol.
        frame_skip: stride of the ``training_stride`` variance-allocation windows.
        ep_n: ``(N, source)`` of the batch-wise EP (default: :func:`ep_batch_size` of ``cfg``
            without a checkpoint).

    Returns:
        ``(details, notes)``: the ``details[label]`` entry of ``report.json`` and notes on fallbacks.
    """
    notes: list[str] = []
    z = np.asarray(z, dtype=np.float64)
    n = z.shape[0]
    va = {"consecutive": _va_dict(variance_allocation(z, episode, step, window=cfg.window), cfg.window, 1)}
    try:
        va_k = variance_allocation(z, episode, step, window=cfg.window, frame_skip=frame_skip)
        va["training_stride"] = _va_dict(va_k, cfg.window, frame_skip)
    except ValueError as e:
        notes.append(f"variance allocation at stride {frame_skip} skipped: {e}")
    ca = content_attribution(
        z, task, episode, step, n_components=cfg.n_components, n_stages=cfg.n_stages, seed=cfg.seed
    )
    dec: dict[str, dict[str, dict]] = {}
    for name, y in targets.items():
        dec[name] = {}
        for oname, order in ORDERS.items():
            try:
                r = linear_decodability(
                    z, y, task, episode, step, order=order, test_fraction=cfg.test_fraction,
                    alpha=cfg.ridge_alpha, seed=cfg.seed,
                )  # fmt: skip
            except ValueError as e:  # e.g. one episode per task: no held-out split exists
                notes.append(f"decodability of {name} ({oname}) not computed: {e}")
                dec[name][oname] = {"pearson": float("nan"), "per_task": {}, "per_dim": [], "n_fit": 0,
                                    "n_test": 0}  # fmt: skip
                continue
            dec[name][oname] = {
                "pearson": r.pearson,
                "per_task": {str(k): v for k, v in r.per_task.items()},
                "per_dim": r.per_dim.tolist(),
                "n_fit": r.n_fit,
                "n_test": r.n_test,
            }
    bs, source = ep_n or ep_batch_size(cfg)
    if n < bs:
        notes.append(
            f"EP: only {n} frames < N = {bs} ({source}); evaluated on one batch of {n} (floor differs)"
        )
        bs, source = n, f"all {n} frames (fewer than N = {bs}, {source})"
    ep_b = latent_ep(z, num_proj=cfg.ep_num_proj, batch_size=bs, seed=cfg.seed)
    ep_p = latent_ep(z, num_proj=cfg.ep_num_proj, max_samples=cfg.ep_max_samples, seed=cfg.seed)
    dim_norm, mean_norm = latent_norms(z)
    details = {
        "variance_allocation": va,
        "content_attribution": {
            "shares": ca.shares,
            "per_component": ca.per_component.tolist(),
            "explained_variance_ratio": ca.explained_variance_ratio.tolist(),
        },
        "decodability": dec,
        "ep": {"batch": _ep_dict(ep_b, batch_size_source=source), "population": _ep_dict(ep_p)},
        "latent_norms": {"dim_normalised": _summary(dim_norm), "mean_normalised": _summary(mean_norm)},
    }
    return details, notes


def _metric_rows(targets: Sequence[str]) -> list[dict]:
    rows = []
    for var in ("consecutive", "training_stride"):
        for name in ("var_mean", "var_residual", "var_total", "residual_share"):
            rows.append({"key": f"variance/{var}/{name}", "section": "variance", "name": f"{name} ({var})"})
    for f in FACTORS:
        rows.append({"key": f"attribution/{f}", "section": "attribution", "name": f"{f} share"})
    for t in targets:
        for o in ORDERS:
            rows.append(
                {
                    "key": f"decodability/{t}/{o}",
                    "section": "decodability",
                    "name": f"{_TARGET_TITLES[t]}, {o}",
                }
            )
    rows += [
        {"key": "ep/batch_size", "section": "ep", "name": "N, frames per EP batch"},
        {"key": "ep/loss_1e2", "section": "ep", "name": "EP loss of z (x1e-2), batch-wise"},
        {"key": "ep/null_loss_1e2", "section": "ep", "name": "N(0, I) floor at that batch size (x1e-2)"},
        {"key": "ep/population_loss_1e2", "section": "ep", "name": "EP loss of z (x1e-2), population"},
        {"key": "norms/dim_normalised_mean", "section": "norms", "name": "mean of ‖z‖/√D"},
        {"key": "norms/dim_normalised_std", "section": "norms", "name": "std of ‖z‖/√D"},
        {"key": "norms/mean_normalised_std", "section": "norms", "name": "std of ‖z‖/mean ‖z‖"},
        {"key": "object_pose/z", "section": "object_poses", "name": "object poses from z"},
        {"key": "object_pose/tokens", "section": "object_poses", "name": "object poses from visual tokens"},
    ]
    return rows


def _scalars(details: dict) -> dict[str, float]:
    out: dict[str, float] = {}
    for var, d in details["variance_allocation"].items():
        for name in ("var_mean", "var_residual", "var_total", "residual_share"):
            out[f"variance/{var}/{name}"] = d[name]
    for f, v in details["content_attribution"]["shares"].items():
        out[f"attribution/{f}"] = v
    for t, by_order in details["decodability"].items():
        for o, d in by_order.items():
            out[f"decodability/{t}/{o}"] = d["pearson"]
    ep = details["ep"]
    out["ep/batch_size"] = ep["batch"]["batch_size"]
    out["ep/loss_1e2"] = ep["batch"]["loss_1e2"]
    out["ep/null_loss_1e2"] = ep["batch"]["null_loss_1e2"]
    out["ep/population_loss_1e2"] = ep["population"]["loss_1e2"]
    for feat, r in details.get("object_poses", {}).items():
        out[f"object_pose/{feat}"] = r["pearson"]
    norms = details["latent_norms"]
    out["norms/dim_normalised_mean"] = norms["dim_normalised"]["mean"]
    out["norms/dim_normalised_std"] = norms["dim_normalised"]["std"]
    out["norms/mean_normalised_std"] = norms["mean_normalised"]["std"]
    return {k: float(v) for k, v in out.items()}


# ----------------------------------------------------------------------------------------------
# The report
# ----------------------------------------------------------------------------------------------
def _unique_labels(ckpts: Sequence[EncoderCheckpoint]) -> None:
    seen: dict[str, int] = {}
    for c in ckpts:
        base = c.label
        if base in seen:
            seen[base] += 1
            c.label = f"{base}-{seen[base]}"
        else:
            seen[base] = 0


def _slug(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", label).strip("_") or "ckpt"


def _task_names(ds) -> dict[int, str]:
    # the manifest's task_id -> name (imported datasets keep no per-episode task record)
    return ds.task_names


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if abs(v) < 1e-12:  # e.g. the task share of a one-task dataset (1e-33 round-off)
        return "0"
    return f"{v:.4g}"


def _table(rows: Sequence[dict], labels: Sequence[str], scalars, deltas) -> list[str]:
    head = ["metric", *labels] + (["Δ (" + labels[1] + " − " + labels[0] + ")"] if deltas is not None else [])
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        vals = [_fmt(scalars[lab].get(r["key"])) for lab in labels]
        if deltas is not None:
            d = deltas.get(r["key"])
            vals.append("n/a" if d is None or not math.isfinite(d) else f"{d:+.4g}")
        out.append(f"| {r['name']} | " + " | ".join(vals) + " |")
    return out


def _write_markdown(path: Path, rep: dict, rows: list[dict]) -> None:
    labels, scalars, deltas = rep["labels"], rep["scalars"], rep["deltas"]
    cfg, data, figs = rep["config"], rep["data"], rep["figures"]

    def section(name):
        return _table([r for r in rows if r["section"] == name], labels, scalars, deltas)

    md = ["# Representation report", ""]
    md += [
        f"Dataset `{data['path']}`: {data['episodes']} of {data['episodes_total']} episodes, "
        f"{data['frames']} of {data['frames_total']} frames"
        + (
            f" (seeded task-balanced subsample of whole episodes, --max-frames {cfg['max_frames']})"
            if data["subsampled"]
            else ""
        )
        + f", {len(data['tasks'])} task(s). Created {rep['created']}.",
        "",
        "| checkpoint | path | method | preset | step | D | frame skip | TC window |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for lab in labels:
        c = rep["checkpoints"][lab]
        md.append(
            f"| {lab} | `{c['path']}` | {c['method']} | {c['preset']} | {c['step']} | {c['latent_dim']} | "
            f"{c['frame_skip']} | {c['window']} |"
        )
    md += ["", f"![summary: residual share, content attribution, decodability]({figs['summary']})", ""]
    md += ["## Variance allocation", ""]
    md += [
        "Per-dimension variances of the window mean z̄ and the centred residual r = z − z̄ over "
        f"non-overlapping windows of W = {cfg['window']} frames within episodes. *consecutive*: W "
        'consecutive stored frames (the paper\'s "consecutive cached representations"); '
        "*training_stride*: frames spaced by the checkpoint's frame skip k, like the training windows.",
        "",
        *section("variance"),
    ]
    md += ["", "## Content attribution", ""]
    md += [
        f"PCA top {cfg['n_components']} of z; sequential (type-I) ANOVA per component in the order task → "
        f"progress → trajectory → unexplained; shares weighted by explained-variance ratio. *progress*: one "
        f"mean per (task, stage) cell, the stage being the frame's normalised time in its episode in "
        f"{cfg['n_stages']} equal bins; *trajectory*: one offset per episode on top; *unexplained*: what "
        "task, progress and trajectory leave (not the within-window residual r of the variance allocation).",
        "",
        *section("attribution"),
    ]
    md += ["", "## Linear decodability", ""]
    md += [
        "Held-out Pearson correlation (per output dim, averaged over dims, then tasks); per task "
        f"{100 * cfg['test_fraction']:.0f} % of episodes held out; ridge λ = {cfg['ridge_alpha']} on "
        "z-scored inputs/targets; state z_t → s_t, velocity Δz → Δs, acceleration Δ²z → Δ²s between "
        "consecutive stored frames.",
        "",
        *section("decodability"),
    ]
    md += ["", "## EP loss of the full latent", ""]
    md += [
        f"Epps–Pulley loss of z along {cfg['ep_num_proj']} random unit directions, in units of 1e-2 as "
        "in the paper's table. The table value is evaluated batch-wise, **N = "
        + ", ".join(f"{int(scalars[lab]['ep/batch_size'])} ({lab})" for lab in labels)
        + " frames per batch**, averaged over batches; N is fixed in advance: "
        + (
            "the --ep-batch-size option"
            if cfg["ep_batch_size"] is not None
            else "each checkpoint's training "
            f"batch size (SIGReg's N in training; {DEFAULT_EP_BATCH_SIZE} where a checkpoint records none)"
        )
        + ". The paper does not state its N, and EP / N has the N(0, I) floor ep_null_mean() / N (next "
        "row), so compare values at equal N only. "
        f"The population row evaluates up to {cfg['ep_max_samples']} frames at once.",
        "",
        *section("ep"),
    ]
    op = rep.get("object_poses")
    if op:
        md += ["", "## Object-pose decodability", ""]
        md += [
            "Held-out Pearson correlation (protocol of the decodability section, state only) of the "
            "privileged positions of the objects each task names (its target and the objects of its "
            "success predicate), from z and from the BC head's visual tokens (per view CLS + 4×4 pooled "
            "patches, flattened); coordinates that move < 1 mm over a task's frames (a resting object's "
            f"height) are left out; {op['frames']} frames of {op['episodes']} whole episodes"
            + (", with an untrained encoder of the same architecture" if "random" in op["labels"] else "")
            + ".",
            "",
            "| features | " + " | ".join(op["labels"]) + " |",
            "|" + "---|" * (1 + len(op["labels"])),
        ]
        for feat, name in (("z", "z"), ("tokens", "visual tokens")):
            md.append(
                f"| {name} | " + " | ".join(_fmt(op[feat][lab]["pearson"]) for lab in op["labels"]) + " |"
            )
        objs = sorted({", ".join(o["objects"]) for o in op["objects"].values()})
        md += ["", "Objects decoded (per task): " + "; ".join(objs) + "."]
    md += ["", "## Latent norms", "", *section("norms"), ""]
    md += [f"![latent norm histograms]({figs['norm_histograms']})", ""]
    md += [
        "## Per-task 3-D PCA",
        "",
        "PCA fitted per task; points coloured by normalised within-episode progress.",
        "",
    ]
    for lab in labels:
        md += [f"**{lab}**", "", f"![per-task PCA, {lab}]({figs['task_pca'][lab]})", ""]
    md += ["## Attention rollout", ""]
    if rep["attention"]:
        md += [
            "CLS-token attention rollout (heads averaged, residual added) overlaid on both cameras; "
            "panels are checkpoint / camera.",
            "",
        ]
        for a in rep["attention"]:
            what = "grasp moment" if a["moment"] == "grasp" else "middle frame (no grasp flag / no grasp)"
            tname = data["tasks"].get(str(a["task"]), f"task {a['task']}")
            md += [
                f"Episode {a['episode']} ({tname}), frame {a['frame']}: {what}.",
                "",
                f"![attention]({a['figure']})",
                "",
            ]
    else:
        md += ["(no episodes selected: --attention-episodes 0)", ""]
    if rep["notes"]:
        md += ["## Notes", "", *[f"- {n}" for n in rep["notes"]], ""]
    md += [
        "## Timing",
        "",
        ", ".join(f"{k} {v:.1f} s" for k, v in rep["seconds"].items()),
        "",
    ]
    path.write_text("\n".join(md))


def object_pose_section(ds, ckpts: Sequence[EncoderCheckpoint], eps, cfg: ReportConfig, device) -> dict:
    """Object-pose decodability (:mod:`tclewm_rl.analysis.object_poses`) of every checkpoint, and of
    an untrained twin when ``cfg.random_encoder_seed`` is set, on a task-balanced episode subset."""
    from tclewm_rl.analysis.object_poses import (
        object_pose_decodability,
        object_pose_targets,
        random_encoder,
    )

    lengths, offsets, tids = (
        ds.episode_lengths.numpy(),
        ds.episode_offsets.numpy(),
        ds.episode_task_ids.numpy(),
    )
    eps = np.asarray(eps)
    sub = eps[select_episodes(lengths[eps], tids[eps], cfg.object_pose_max_frames, seed=cfg.seed)]
    rows = np.concatenate([np.arange(offsets[e], offsets[e] + lengths[e]) for e in sub])
    rows_t = torch.from_numpy(rows)
    task = ds.data.get(keys.TASK_ID)[rows_t].numpy().reshape(-1)
    episode = ds.data.get(keys.EPISODE)[rows_t].numpy().reshape(-1)
    step = ds.data.get(keys.STEP)[rows_t].numpy().reshape(-1)
    targets, objects = object_pose_targets(ds, rows, task)
    encoders = {c.label: c.encoder for c in ckpts}
    if cfg.random_encoder_seed is not None:
        if "random" in encoders:
            raise ValueError("a checkpoint is labelled 'random'; relabel it to probe the random encoder too")
        encoders["random"] = random_encoder(ckpts[0].encoder_config, cfg.random_encoder_seed, device=device)
    feats = encode_features(encoders, ds.data, rows, ckpts[0].views, batch_size=cfg.batch_size, device=device)
    out = {"frames": int(len(rows)), "episodes": int(len(sub)), "labels": list(encoders), "objects": objects}
    for f in ("z", "tokens"):
        out[f] = {
            lab: object_pose_decodability(
                feats[lab][f],
                targets,
                task,
                episode,
                step,
                test_fraction=cfg.test_fraction,
                alpha=cfg.ridge_alpha,
                seed=cfg.seed,
            )  # fmt: skip
            for lab in encoders
        }
    return out


def _json_safe(x):
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def analyze_checkpoints(
    checkpoints: Sequence[str | os.PathLike],
    data: str | os.PathLike,
    out: str | os.PathLike,
    *,
    labels: Sequence[str] | None = None,
    config: ReportConfig | None = None,
    **options,
) -> dict[str, Any]:
    """Representation report of one or more world-model checkpoints on one dataset.

    Args:
        checkpoints: ``checkpoint.pt`` files or run directories holding one.
        data: a :class:`~tclewm_rl.data.DemoDataset` directory whose images match the checkpoints.
        out: output directory (``report.md``, ``report.json``, PNGs).
        labels: column names, one per checkpoint (default: each checkpoint's method, deduplicated).
        config: the protocol; ``options`` override its fields (e.g. ``max_frames=2000``,
            ``device="cuda"``; see :class:`ReportConfig`).

    Returns:
        the ``report.json`` content (see the module docstring).
    """
    from tclewm_rl.config import resolve_device
    from tclewm_rl.data import DemoDataset

    t0 = time.perf_counter()
    unknown = sorted(set(options) - {f.name for f in dataclasses.fields(ReportConfig)})
    if unknown:
        raise TypeError(
            f"unknown report options {unknown}; valid: {[f.name for f in dataclasses.fields(ReportConfig)]}"
        )
    cfg = dataclasses.replace(config or ReportConfig(), **options)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    checkpoints = [str(c) for c in checkpoints]
    if not checkpoints:
        raise ValueError("no checkpoints given; pass at least one --checkpoint")
    if labels is not None and len(labels) != len(checkpoints):
        raise ValueError(
            f"got {len(labels)} labels {list(labels)} for {len(checkpoints)} checkpoints; "
            "give one --label per --checkpoint"
        )
    if labels is not None and len(set(labels)) != len(labels):
        raise ValueError(f"labels {list(labels)} must be distinct")
    for c in checkpoints:  # fail before any heavy work
        p = Path(c)
        if not (p.is_file() or (p / "checkpoint.pt").is_file()):
            raise FileNotFoundError(
                f"checkpoint {c!r} does not exist (neither a file nor a run directory with "
                "checkpoint.pt); check the path or train one with examples/train_wm.py"
            )
    device = resolve_device(cfg.device)
    ds = DemoDataset.open(data)
    if ds.num_episodes == 0:
        raise ValueError(f"dataset {ds.path} is empty; collect episodes first")
    _check_targets(ds, cfg.targets)
    ckpts = [
        load_encoder(c, label=None if labels is None else labels[i], device=device)
        for i, c in enumerate(checkpoints)
    ]
    _unique_labels(ckpts)
    views = ckpts[0].views
    for c in ckpts:
        _check_fits(ds, c)
        if c.views != views:
            raise ValueError(
                f"checkpoints disagree on camera views: {views} ({ckpts[0].path}) vs {c.views} ({c.path})"
            )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    notes: list[str] = []
    for c in ckpts:
        if c.trained_on and Path(c.trained_on).resolve() != ds.path.resolve():
            notes.append(f"{c.label} was trained on {c.trained_on}, not on the analysed dataset {ds.path}")
    t_load = time.perf_counter()

    # Frames: whole episodes, rows in episode order.
    lengths, offsets, tids = (
        ds.episode_lengths.numpy(),
        ds.episode_offsets.numpy(),
        ds.episode_task_ids.numpy(),
    )
    eps = select_episodes(lengths, tids, cfg.max_frames, seed=cfg.seed)
    rows = np.concatenate([np.arange(offsets[e], offsets[e] + lengths[e]) for e in eps])
    rows_t = torch.from_numpy(rows)
    store = ds.data
    task = store.get(keys.TASK_ID)[rows_t].numpy().reshape(-1)
    episode = store.get(keys.EPISODE)[rows_t].numpy().reshape(-1)
    step = store.get(keys.STEP)[rows_t].numpy().reshape(-1)
    targets = {
        t: store.get(DECODE_TARGETS[t])[rows_t].double().numpy().reshape(len(rows), -1) for t in cfg.targets
    }
    per_task = {int(t): int(len(np.unique(episode[task == t]))) for t in np.unique(task)}
    few = [t for t, k in per_task.items() if k < 2]
    if few:
        notes.append(
            f"tasks {few} have a single analysed episode: they are left out of the decodability probe"
        )
    log.info(
        "analysing %d frames of %d episodes (%d tasks) with %d checkpoint(s)",
        len(rows),
        len(eps),
        len(per_task),
        len(ckpts),
    )

    # Encode
    latents = encode_frames(
        {c.label: c.encoder for c in ckpts}, store, rows, views, batch_size=cfg.batch_size, device=device,
        progress=cfg.progress,
    )  # fmt: skip
    t_enc = time.perf_counter()

    # Analyse
    details, scalars = {}, {}
    for c in ckpts:
        k = cfg.frame_skip or c.frame_skip
        d, n = analyze_latents(
            latents[c.label], task, episode, step, targets, cfg, frame_skip=k, ep_n=ep_batch_size(cfg, c)
        )
        details[c.label], scalars[c.label] = d, _scalars(d)
        notes += [f"{c.label}: {x}" for x in n]
    ns = {lab: int(s["ep/batch_size"]) for lab, s in scalars.items()}
    if len(set(ns.values())) > 1:
        notes.append(
            f"EP batch sizes differ between checkpoints ({ns}, their training batch sizes): the EP values "
            "have different N(0, I) floors; pass --ep-batch-size to compare at one N"
        )
    object_poses = None
    if cfg.object_poses:
        try:
            object_poses = object_pose_section(ds, ckpts, eps, cfg, device)
        except ValueError as e:
            notes.append(f"object-pose decodability not computed: {e}")
    if object_poses is not None:
        for c in ckpts:
            details[c.label]["object_poses"] = {f: object_poses[f][c.label] for f in ("z", "tokens")}
            scalars[c.label] = _scalars(details[c.label])
    t_ana = time.perf_counter()
    label_list = [c.label for c in ckpts]
    deltas = None
    if len(ckpts) == 2:
        a, b = label_list
        deltas = {k: scalars[b][k] - scalars[a][k] for k in scalars[a] if k in scalars[b]}

    # Figures
    tnames = _task_names(ds)
    figures: dict[str, Any] = {
        "summary": "summary.png", "norm_histograms": "latent_norms.png", "task_pca": {}, "attention": []
    }  # fmt: skip
    plot_summary(details, out / figures["summary"])
    plot_norm_histograms(latents, out / figures["norm_histograms"])
    for c in ckpts:
        name = f"task_pca_{_slug(c.label)}.png"
        plot_task_pca(
            latents[c.label],
            task,
            episode,
            step,
            out / name,
            task_names=tnames or None,
            max_tasks=cfg.pca_max_tasks,
        )
        figures["task_pca"][c.label] = name
    attention = attention_frames(ds, eps, cfg.attention_episodes)
    if any(a["moment"] == "middle" for a in attention):
        why = (
            "the dataset has no ('next', 'grasped') flag"
            if (keys.NEXT, keys.GRASPED) not in set(ds.keys)
            else ("some shown episodes never grasp")
        )
        notes.append(f"attention rollout at the middle frame instead of the grasp moment where {why}")
    for a in attention:
        row = int(offsets[a["episode"]] + a["frame"])
        imgs = [store.get((keys.PIXELS, v))[row : row + 1].to(device) for v in views]  # V x [1, 3, H, W]
        images, maps = {}, {}
        for c in ckpts:
            att = c.encoder.attention_maps(*imgs)  # per block [1, V, heads, N, N]
            grid = attention_rollout(att)[0]  # [V, gh, gw]
            for vi, v in enumerate(views):
                images[f"{c.label} / {v}"] = imgs[vi][0].cpu().numpy()
                maps[f"{c.label} / {v}"] = grid[vi].cpu().numpy()
        name = f"attention_ep{a['episode']}_t{a['frame']}.png"
        plot_attention_overlay(images, maps, out / name)
        a["figure"] = name
        figures["attention"].append(name)
    t_fig = time.perf_counter()

    rows_meta = [r for r in _metric_rows(cfg.targets) if any(r["key"] in s for s in scalars.values())]
    rep = {
        "format": REPORT_FORMAT,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "labels": label_list,
        "delta": {"a": label_list[0], "b": label_list[1]} if deltas is not None else None,
        "data": {
            "path": str(ds.path),
            "episodes_total": int(ds.num_episodes),
            "frames_total": int(ds.num_frames),
            "episodes": int(len(eps)),
            "frames": int(len(rows)),
            "episode_ids": eps.tolist(),
            "tasks": {str(t): tnames.get(int(t), f"task {int(t)}") for t in np.unique(task)},
            "subsampled": bool(len(eps) < ds.num_episodes),
        },
        "config": {**cfg.to_dict(), "targets": list(cfg.targets), "device": str(device)},
        "checkpoints": {c.label: c.info() for c in ckpts},
        "metrics": rows_meta,
        "scalars": scalars,
        "deltas": deltas,
        "details": details,
        "object_poses": object_poses,
        "attention": attention,
        "figures": figures,
        "notes": notes,
        "seconds": {
            "load": t_load - t0,
            "encode": t_enc - t_load,
            "analysis": t_ana - t_enc,
            "figures": t_fig - t_ana,
            "total": time.perf_counter() - t0,
        },
    }
    rep = _json_safe(rep)
    _write_markdown(out / REPORT_MD, rep, rows_meta)
    (out / REPORT_JSON).write_text(json.dumps(rep, indent=1))
    log.info("wrote %s and %s (%.1f s)", out / REPORT_MD, out / REPORT_JSON, rep["seconds"]["total"])
    return rep
