"""The stages of the Raw-vs-TC recipes, each a cached call of a package entry point.

``collect`` (:func:`~tclewm_rl.collectors.collect_demonstrations`), ``wm``
(:func:`~tclewm_rl.trainers.world_model.train_world_model`), ``bc``
(:func:`~tclewm_rl.trainers.bc.train_bc`, on a trained, random or oracle encoder), ``eval``
(:func:`~tclewm_rl.collectors.evaluate.evaluate`) and ``analyze``
(:func:`~tclewm_rl.analysis.report.analyze_checkpoints`). Each one's key holds its result-affecting
settings only (the ``_*_NON_KEY`` fields of the trainers' configs are left out) and the keys of the
stages it reads; the comparison (:mod:`tclewm_rl.experiments.comparison`) and the pilot
(:mod:`tclewm_rl.experiments.pilot`) share them.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from tclewm_rl.experiments.stage_cache import DONE_NAME, StageCache, stage_key

if TYPE_CHECKING:
    from tclewm_rl.experiments.arms import Variant
    from tclewm_rl.experiments.comparison import CompareConfig

log = logging.getLogger(__name__)

__all__ = [
    "analyze_stage",
    "bc_stage",
    "collect_stage",
    "data_dir",
    "eval_counts",
    "eval_stage",
    "native_bf16",
    "stage_precision",
    "wm_config",
    "wm_stage",
]


def _image_size(preset: str) -> int:
    from tclewm_rl.modules.presets import get_preset

    return int(get_preset(preset).encoder.image_size)


def collect_stage(cache: StageCache, cfg: CompareConfig, suite: str) -> dict:
    from tclewm_rl.collectors import CollectConfig, collect_demonstrations
    from tclewm_rl.envs import list_tasks

    tasks = list(cfg.tasks) if cfg.tasks is not None else list_tasks(suite)
    if not tasks:
        raise ValueError(f"suite {suite!r} has no tasks (yet); choose another --suite")
    conf = {
        "suite": suite,
        "tasks": tasks,
        "demos_per_task": cfg.resolved("demos_per_task"),
        "image_size": _image_size(cfg.model_preset),
        "seed": cfg.data_seed,
        "workers": cfg.collect_workers,  # env seeds derive from the worker index: part of the data
    }

    def work(d: Path, resumed: bool) -> dict:
        ds = collect_demonstrations(
            CollectConfig(
                suite=suite,
                out=str(d / "data"),
                demos_per_task=conf["demos_per_task"],
                tasks=tasks,
                workers=cfg.collect_workers,
                image_size=conf["image_size"],
                seed=cfg.data_seed,
                progress=cfg.progress,
            )
        )
        rec = ds.manifest.get("collection") or {}
        return {
            "data": "data",
            "episodes": int(ds.num_episodes),
            "frames": int(ds.num_frames),
            "status": ds.manifest.get("status"),
            "expert_success_rate": rec.get("expert_success_rate"),
        }

    _warn_about_other_collections(cache, conf)
    return cache.run("collect", conf, {}, work, label=suite)


def _warn_about_other_collections(cache: StageCache, conf: dict) -> None:
    """Before a new collection of a suite: name the fields in which other collections of that suite
    in this ``--out`` differ (e.g. a second process given another ``--collect-workers``)."""
    key = stage_key("collect", conf, {})
    if (cache.path("collect", key) / DONE_NAME).exists() or not cache.stages.is_dir():
        return
    for p in sorted(cache.stages.glob("collect-*/config.json")):
        try:
            other = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        oc = other.get("config") or {}
        if other.get("key") == key or oc.get("suite") != conf["suite"]:
            continue
        diff = {k: (oc.get(k), conf.get(k)) for k in conf.keys() | oc.keys() if oc.get(k) != conf.get(k)}
        flags = {"workers": "--collect-workers", "seed": "--data-seed", "demos_per_task": "--demos-per-task"}
        log.warning(
            "collecting %s anew, although %s holds a collection of it that differs in %s "
            "(theirs, this run's); pass the same %s to reuse it",
            conf["suite"], p.parent, diff, ", ".join(flags.get(k, k) for k in diff),
        )  # fmt: skip


def wm_config(cfg: CompareConfig, v: Variant, seed: int):
    from tclewm_rl.trainers.world_model import TrainWMConfig

    over = {
        k: cfg.resolved(f)
        for k, f in (
            ("steps", "wm_steps"),
            ("batch_size", "wm_batch_size"),
            ("num_directions", "num_directions"),
        )
        if cfg.resolved(f)
    }
    return TrainWMConfig.from_preset(
        cfg.model_preset,
        method=v.method,
        window=v.window,
        sigreg_weight=v.sigreg_weight,
        seed=seed,
        # Every arm trains on clips of the same T >= every W (Raw included), so an ablation changes
        # W alone; the predictor's context stays the preset's h = 3 (the trainer slides it).
        num_frames=cfg.clip_frames,
        collect_if_missing=False,
        precision=stage_precision(cfg, "wm"),
        **over,
    )


def stage_precision(cfg: CompareConfig, kind: Literal["wm", "bc"], *, fast: bool = True) -> str:
    """The concrete precision of a WM or BC stage on this machine: ``"auto"`` resolved by the
    trainer's own rule. It is part of the stage's key, so a stage trained in bf16 (an AMX CPU) is
    never reused for, resumed as, or mixed with an fp32 one."""
    from tclewm_rl.trainers.bc import resolve_bc_precision
    from tclewm_rl.trainers.common import resolve_device, resolve_precision

    p, device = cfg.resolved("precision") or "auto", resolve_device(cfg.device)
    return resolve_bc_precision(p, device, fast=fast) if kind == "bc" else resolve_precision(p, device)


# Fields of the trainers' configs that never change a result (paths, I/O, resume mechanics).
_WM_NON_KEY = {
    "data",
    "out",
    "collect_if_missing",
    "suite",
    "demos_per_task",
    "collect_workers",
    "image_size",
    "device",
    "logger",
    "log_every",
    "resume",
    "overwrite",
    "stop_after",
    "progress",
    "threads",
}
_BC_NON_KEY = {
    "wm_checkpoint",
    # where the random encoder's architecture comes from (a WM checkpoint of the preset, or the
    # preset itself); the stage's "preset" key field already fixes the architecture
    "random_architecture",
    "data",
    "out",
    "cache_dir",
    "device",
    "logger",
    "log_every",
    "resume",
    "overwrite",
    "stop_after",
    "eval_rollouts",
    "eval_max_tasks",
    "eval_workers",
    "progress",
    "threads",
}
_EVAL_NON_KEY = {
    "policy",
    "reuse",  # where the first eval seeds' rollouts come from; they are the same either way
    "suite",
    "encoder_checkpoint",
    "device",
    "out",
    "overwrite",
    "progress",
    "threads",
    "workers",
    "backend",
    "video_scale",
}


def wm_stage(cache: StageCache, cfg: CompareConfig, data: dict, v: Variant, seed: int) -> dict:
    from tclewm_rl.trainers.world_model import CHECKPOINT_NAME, train_world_model

    base = wm_config(cfg, v, seed)
    conf = {k: val for k, val in base.to_dict().items() if k not in _WM_NON_KEY}
    if v.method == "raw":
        conf.pop("window")  # Raw never reads W: its runs are shared by every window ablation

    def work(d: Path, resumed: bool) -> dict:
        ckpt = d / CHECKPOINT_NAME
        run = dataclasses.replace(
            base,
            data=data_dir(cache, data),
            out=str(d),
            resume=ckpt.exists(),
            device=cfg.device,
            threads=cfg.threads,
            progress=cfg.progress,
        )
        summary = train_world_model(run)
        return {
            "checkpoint": CHECKPOINT_NAME,
            "steps": summary["steps"],
            "final_val": summary["final_val"],
            "final_train": summary["final_train"],
            "precision": summary["precision"],
        }

    return cache.run(
        "wm", conf, {"data": data}, work, label=f"{data['config']['suite']}/{v.label}/seed{seed}"
    )


def data_dir(cache: StageCache, data: dict) -> str:
    return str((cache.path("collect", data["key"]) / data["outputs"]["data"]).absolute())


def bc_stage(
    cache: StageCache,
    cfg: CompareConfig,
    data: dict,
    wm: dict | None,
    seed: int,
    label: str,
    *,
    encoder: Literal["wm", "random", "oracle"] = "wm",
) -> dict:
    """BC on the frozen encoder of ``wm`` (``encoder="wm"``), on an untrained encoder of ``wm``'s
    architecture seeded with ``seed`` (``"random"``: ``wm`` only supplies the architecture, which
    the preset fixes, so it is not an input of the stage), or on oracle state (``wm`` unused)."""
    from tclewm_rl.trainers.bc import CHECKPOINT_NAME, TrainBCConfig, train_bc

    over = {k: v for k, v in (("steps", cfg.resolved("bc_steps")), ("batch_size", cfg.bc_batch_size)) if v}
    if encoder == "wm" and not wm:
        raise ValueError("a BC stage on a trained encoder needs its world-model stage")
    wm_ckpt = str((cache.path("wm", wm["key"]) / wm["outputs"]["checkpoint"]).absolute()) if wm else ""
    # a random encoder without a WM stage takes the preset's architecture (the same weights: the
    # architecture and the seed fix them)
    arch = cfg.model_preset if encoder == "random" and not wm else ""
    base = TrainBCConfig.from_preset(
        cfg.model_preset, wm_checkpoint=wm_ckpt if encoder != "oracle" else "", encoder=encoder,
        random_architecture=arch,
        data=data_dir(cache, data), seed=seed, eval_rollouts=0, precision=stage_precision(cfg, "bc"),
        **over,
    )  # fmt: skip
    conf = {k: val for k, val in base.to_dict().items() if k not in _BC_NON_KEY}
    inputs = {"data": data, "wm": wm} if encoder == "wm" else {"data": data}

    def work(d: Path, resumed: bool) -> dict:
        ckpt = d / CHECKPOINT_NAME
        run = dataclasses.replace(
            base,
            data=data_dir(cache, data),
            out=str(d),
            cache_dir=str(cache.root.absolute() / "token_cache"),
            resume=ckpt.exists(),
            device=cfg.device,
            threads=cfg.threads,
            progress=cfg.progress,
        )
        summary = train_bc(run)
        return {"checkpoint": CHECKPOINT_NAME, "steps": summary["steps"], "final_val": summary["final_val"]}

    return cache.run("bc", conf, inputs, work, label=label)


def _fewer_eval_seeds(cache: StageCache, conf: dict, bc: dict) -> str:
    """The results of the finished evaluation of the same policy and settings with the most eval seeds
    below ``conf``'s, or "" if there is none: raising ``--eval-seeds`` on a finished comparison then
    runs only the new eval seeds' rollouts (the first ones are the same rollouts, replayed from it)."""
    for k in range(int(conf["eval_seeds"]) - 1, 0, -1):
        d = cache.path("eval", stage_key("eval", {**conf, "eval_seeds": k}, {"bc": bc["key"]}))
        if (d / DONE_NAME).is_file() and (d / "results.json").is_file():
            return str(d / "results.json")
    return ""


def eval_stage(
    cache: StageCache, cfg: CompareConfig, suite: str, tasks: list[str], bc: dict, label: str
) -> dict:
    from tclewm_rl.collectors.evaluate import EvalConfig, evaluate

    policy = str((cache.path("bc", bc["key"]) / bc["outputs"]["checkpoint"]).absolute())
    base = EvalConfig(
        policy=policy,
        suite=suite,
        tasks=tasks,
        rollouts_per_task=cfg.resolved("rollouts_per_task"),
        eval_seeds=cfg.resolved("eval_seeds"),
        videos=cfg.videos,
        max_steps=cfg.eval_max_steps,
        seed=0,
        workers=cfg.eval_workers,
    )
    conf = {k: val for k, val in base.to_dict().items() if k not in _EVAL_NON_KEY}

    def work(d: Path, resumed: bool) -> dict:
        # evaluation writes results.json only at its end: an unfinished one simply starts over
        dev = "cpu" if cfg.device == "auto" else cfg.device
        run = dataclasses.replace(
            base,
            out=str(d),
            overwrite=True,
            device=dev,
            threads=cfg.threads or base.threads,
            progress=cfg.progress,
            reuse=_fewer_eval_seeds(cache, conf, bc),
        )  # --threads 0 keeps the evaluation's own default (1)
        res = evaluate(run)
        o = res["overall"]
        return {
            "results": "results.json",
            "success_mean": o["success_mean"],
            "success_std_eval_seeds": o["success_std"],
            "rollouts": o["rollouts"],
            "grasp_rate": o["grasp_rate"],
            "place_given_grasp": o["place_given_grasp"],
            "tasks": {t: r["success_mean"] for t, r in res["tasks"].items()},
            "videos": res["videos"],
        }

    return cache.run("eval", conf, {"bc": bc}, work, label=label)


def analyze_stage(
    cache: StageCache,
    cfg: CompareConfig,
    data: dict,
    wms: dict[str, dict],
    label: str,
    *,
    random_seed: int | None = None,
) -> dict:
    """The representation report of one seed's world models; with ``random_seed``, its object-pose
    section also probes the random baseline's encoder (untrained, seeded like its BC stage)."""
    from tclewm_rl.analysis.report import REPORT_JSON, REPORT_MD, ReportConfig, analyze_checkpoints

    rcfg = ReportConfig(
        max_frames=cfg.analysis_max_frames,
        attention_episodes=cfg.attention_episodes,
        random_encoder_seed=random_seed,
    )
    conf = {
        k: v for k, v in rcfg.to_dict().items() if k not in ("device", "progress", "threads", "batch_size")
    }
    conf["labels"] = list(wms)

    def work(d: Path, resumed: bool) -> dict:
        ckpts = [
            str((cache.path("wm", r["key"]) / r["outputs"]["checkpoint"]).absolute()) for r in wms.values()
        ]
        dev = "cpu" if cfg.device == "auto" else cfg.device
        rep = analyze_checkpoints(
            ckpts,
            data_dir(cache, data),
            d,
            labels=list(wms),
            config=dataclasses.replace(rcfg, device=dev, progress=cfg.progress, threads=cfg.threads),
        )
        return {
            "report_md": REPORT_MD,
            "report_json": REPORT_JSON,
            "scalars": rep["scalars"],
            "metrics": rep["metrics"],
            "figures": rep["figures"],
            "object_poses": {f: {lab: r["pearson"] for lab, r in op[f].items()} for f in ("z", "tokens")}
            if (op := rep.get("object_poses"))
            else None,
        }

    inputs = {"data": data, **{f"wm/{k}": r for k, r in wms.items()}}
    return cache.run("analyze", conf, inputs, work, label=label)


def eval_counts(rec: dict, tasks: Sequence[str]) -> tuple[list[int], list[int]]:
    """Per-task (successes, rollouts) of an evaluation stage, read from its ``results.json``."""
    res = json.loads((Path(rec["dir"]) / rec["outputs"]["results"]).read_text())
    return (
        [int(res["tasks"][t]["successes"]) for t in tasks],
        [int(res["tasks"][t]["rollouts"]) for t in tasks],
    )


def native_bf16(device: str) -> bool:
    """Whether ``device`` does bf16 natively (CUDA with bf16, a CPU with AMX / AVX512-BF16)."""
    from tclewm_rl.trainers.common import resolve_device, resolve_precision

    return resolve_precision("auto", resolve_device(device)) == "bf16"
