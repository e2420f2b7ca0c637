"""Linear decodability of the task's object poses: does a frozen encoder carry what BC must see?

The targets are the privileged state (``("privileged", "<object>_pose")``, its position x, y, z;
``("privileged", "<fixture>_<joint>")`` for articulated fixtures) of the objects that a task names:
its ``target`` (the object to grasp) and every object or joint its success predicate refers to
(``On("block_a", "plate")`` names ``block_a`` and ``plate``). Object sets differ between tasks, so
the probe is fitted per task, with the protocol of the proprio targets
(:func:`~tclewm_rl.analysis.decodability.linear_decodability`: per task 20 % of whole episodes held
out, ridge λ = 0.1 on z-scored inputs and targets, held-out Pearson per output dimension averaged
over dimensions, then over tasks), at order 0 (the poses themselves).

Features are either z (the latent) or the BC head's visual tokens (per view the CLS token and the
4 x 4 pooled patch grid, :func:`~tclewm_rl.modules.dit_policy.visual_tokens`, flattened), which is
exactly what the policy reads.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from tclewm_rl import keys
from tclewm_rl.analysis.decodability import linear_decodability

__all__ = [
    "task_objects",
    "object_pose_targets",
    "object_pose_decodability",
    "encode_features",
    "random_encoder",
]


def task_objects(task) -> list[str]:
    """The names a task's spec refers to: its target first, then those of its success predicate.

    Examples:
        >>> from tclewm_rl.envs.registry import get_task
        >>> task_objects(get_task("spatial", "pick_block_between_bowl_and_plate"))
        ['block_a', 'plate']
        >>> task_objects(get_task("smoke", "open_drawer"))
        ['drawer', 'drawer_slide']
    """
    from tclewm_rl.envs.predicates import Predicate

    names = [task.target]

    def walk(x):
        if isinstance(x, str):
            names.append(x)
        elif isinstance(x, Predicate) and dataclasses.is_dataclass(x):
            for f in dataclasses.fields(x):
                walk(getattr(x, f.name))
        elif isinstance(x, (tuple, list)):
            for y in x:
                if isinstance(y, (Predicate, str)):
                    walk(y)

    walk(task.success)
    return list(dict.fromkeys(names))


def _pose_key(name: str, have: set) -> tuple[tuple[str, str], int] | None:
    """The privileged key holding ``name`` and how many leading values to take (position: 3)."""
    if (keys.PRIVILEGED, f"{name}_pose") in have:
        return (keys.PRIVILEGED, f"{name}_pose"), 3
    if (keys.PRIVILEGED, name) in have:
        return (keys.PRIVILEGED, name), 1  # an articulated fixture's joint
    return None


def object_pose_targets(ds, rows: np.ndarray, task: np.ndarray) -> tuple[dict[int, np.ndarray], dict]:
    """Per task id, the ``[n_t, K_t]`` poses of its named objects at the frames ``rows[task == t]``.

    Args:
        ds: a :class:`~tclewm_rl.data.DemoDataset` with ``("privileged", ...)`` entries, collected on
            a registered suite (``manifest["suite"]``; task names from :attr:`DemoDataset.task_names`).
        rows: [N] dataset rows; task: [N] their task ids.

    Returns:
        ``(targets, objects)``: task id -> array, and task id -> ``{"task", "objects", "dims"}``.

    Raises:
        ValueError: no privileged state, an unknown suite / task, or no named object stored.
    """
    from tclewm_rl.envs.registry import get_task

    have = set(ds.keys)
    if not any(isinstance(k, tuple) and k[0] == keys.PRIVILEGED for k in have):
        raise ValueError(
            f"dataset {ds.path} stores no ('privileged', ...) object poses; collect it with "
            "examples/collect_demos.py to decode object poses"
        )
    suite = ds.manifest.get("suite")
    names = ds.task_names  # from the manifest: imported datasets keep no per-episode task record
    targets, objects = {}, {}
    rows_t = torch.as_tensor(rows, dtype=torch.long)
    for t in np.unique(task).tolist():
        if int(t) not in names:
            raise ValueError(f"dataset {ds.path}: no task name recorded for task id {t}")
        spec = get_task(str(suite), names[int(t)])  # raises on an unknown suite or task
        cols, used, dims = [], [], []
        sel = rows_t[torch.as_tensor(task == t)]
        for name in task_objects(spec):
            k = _pose_key(name, have)
            if k is None:
                continue
            (key, n) = k
            cols.append(ds.data.get(key)[sel].double().numpy().reshape(len(sel), -1)[:, :n])
            used.append(name)
            dims.append(n)
        if not cols:
            raise ValueError(
                f"dataset {ds.path}: none of the objects {task_objects(spec)} of task {names[int(t)]!r} "
                "has a privileged pose stored"
            )
        targets[int(t)] = np.concatenate(cols, axis=1)
        objects[int(t)] = {"task": names[int(t)], "objects": used, "dims": dims}
    return targets, objects


def object_pose_decodability(
    features,
    targets: Mapping[int, np.ndarray],
    task,
    episode,
    step,
    *,
    test_fraction: float = 0.2,
    alpha: float = 0.1,
    seed: int = 0,
    min_std: float = 1e-3,
) -> dict:
    """Held-out linear decodability of each task's object poses from ``features`` [N, F].

    ``targets[t]`` holds the rows of task ``t`` in the order they appear in ``features``. Target
    coordinates whose std over the task's frames is below ``min_std`` (1 mm: e.g. the height of an
    object that rests on the table throughout) are left out: a Pearson correlation of their
    sub-millimetre contact jitter measures noise, not what the encoder carries.

    Returns:
        ``{"pearson": mean over tasks, "per_task": {t: pearson}, "per_dim": {t: [K_t]}, "kept": {t: [K_t
        bools]}, "n_fit", "n_test"}`` (``per_dim`` NaN where a coordinate was left out).

    Examples:
        >>> rng = np.random.default_rng(0)
        >>> ep = np.repeat(np.arange(10), 30); step = np.tile(np.arange(30), 10); task = ep % 2
        >>> pose = rng.normal(size=(300, 3)).cumsum(0)
        >>> feats = np.c_[pose @ rng.normal(size=(3, 6)), rng.normal(size=(300, 2))]
        >>> res = object_pose_decodability(feats, {0: pose[task == 0], 1: pose[task == 1]}, task, ep, step)
        >>> res["pearson"] > 0.99
        True
    """
    x = np.asarray(features, dtype=np.float64)
    task, episode, step = np.asarray(task), np.asarray(episode), np.asarray(step)
    per_task, per_dim, kept, n_fit, n_test = {}, {}, {}, 0, 0
    for t, y in targets.items():
        m = task == t
        y = np.asarray(y, dtype=np.float64)
        if y.shape[0] != int(m.sum()):
            raise ValueError(f"task {t}: {y.shape[0]} target rows for {int(m.sum())} frames")
        keep = y.std(axis=0) >= min_std
        if not keep.any():
            continue
        try:
            r = linear_decodability(
                x[m], y[:, keep], task[m], episode[m], step[m], order=0, test_fraction=test_fraction,
                alpha=alpha, seed=seed,
            )  # fmt: skip
        except ValueError:  # a single episode: no held-out split for this task
            continue
        dims = np.full(y.shape[1], np.nan)
        dims[keep] = r.per_dim
        per_task[int(t)], per_dim[int(t)], kept[int(t)] = r.pearson, dims.tolist(), keep.tolist()
        n_fit, n_test = n_fit + r.n_fit, n_test + r.n_test
    if not per_task:
        raise ValueError(
            "no task has >= 2 episodes and a moving object coordinate; object-pose decodability needs a "
            "held-out episode"
        )
    vals = np.array(list(per_task.values()))
    return {
        "pearson": float(np.nanmean(vals)) if np.isfinite(vals).any() else float("nan"),
        "per_task": per_task,
        "per_dim": per_dim,
        "kept": kept,
        "n_fit": n_fit,
        "n_test": n_test,
    }


@torch.no_grad()
def encode_features(
    encoders: Mapping[str, torch.nn.Module],
    data,
    rows,
    views: Sequence[str],
    *,
    grid: int = 4,
    tokens: bool = True,
    batch_size: int = 256,
    device="cpu",
    progress: bool = False,
) -> dict[str, dict[str, np.ndarray]]:
    """Per encoder, ``{"z": [N, D], "tokens": [N, V·(1 + grid²)·C]}`` of the frames ``rows``.

    ``tokens`` are the BC head's visual tokens (:func:`~tclewm_rl.modules.dit_policy.visual_tokens`,
    float32, as evaluation feeds them), flattened; with ``tokens=False`` only ``"z"`` is returned and
    the encoders skip their token outputs. Each batch of pixels is read once from the memory map and
    passed through all encoders (set to eval mode).

    Args:
        encoders: label -> :class:`~tclewm_rl.modules.encoder.MultiViewEncoder`.
        data: the dataset's rows (``DemoDataset.data``), holding ``("pixels", view)`` uint8 [3, H, W].
        rows: [N] row indices.
        views: camera names in the encoders' order.
    """
    from tqdm.auto import tqdm

    from tclewm_rl.modules.dit_policy import visual_tokens

    rows = torch.as_tensor(np.asarray(rows), dtype=torch.long)
    pix = [data.get((keys.PIXELS, v)) for v in views]
    fields = ("z", "tokens") if tokens else ("z",)
    out: dict[str, dict[str, list]] = {k: {f: [] for f in fields} for k in encoders}
    for m in encoders.values():
        m.eval()
    starts = range(0, rows.numel(), batch_size)
    for s in tqdm(starts, desc="encode", disable=not progress, unit="batch"):
        idx = rows[s : s + batch_size]
        batch = [p[idx].to(device, non_blocking=True) for p in pix]  # V x [b, 3, H, W] uint8
        for label, enc in encoders.items():
            if tokens:
                z, cls, patch = enc(*batch)  # [b, D], [b, V, C], [b, V, P, C]
                tok = visual_tokens(patch, cls, grid=grid).flatten(1)  # [b, V·(1 + grid²)·C]
                out[label]["tokens"].append(tok.float().cpu().numpy())
            else:
                z = enc(*batch, return_tokens=False)  # [b, D]
            out[label]["z"].append(z.float().cpu().numpy())
    return {k: {f: np.concatenate(v) for f, v in d.items()} for k, d in out.items()}


def random_encoder(encoder_config: Mapping, seed: int, *, device="cpu") -> torch.nn.Module:
    """The untrained encoder of the BC ``random`` baseline: ``encoder_config``'s architecture, weights
    drawn from ``torch.manual_seed(seed)`` (:func:`tclewm_rl.checkpoints.build_frozen_encoder`
    ``("random")``, whose weights the BC baseline reads); eval mode, frozen."""
    from tclewm_rl.checkpoints import build_frozen_encoder

    adapter, _ = build_frozen_encoder("random", encoder_config=dict(encoder_config), seed=seed, device=device)
    return adapter.encoder
