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
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from tclewm_rl.errors import UnreadableFileError, UnsafeFileError
from tclewm_rl.experiments.stage_cache import DONE_NAME, StageCache, stage_key
from tclewm_rl.safe_io import inside, read_json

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
    "union_stage",
    "wm_config",
    "wm_stage",
]


def _image_size(preset: str) -> int:
    from tclewm_rl.modules.presets import get_preset

    return int(get_preset(preset).encoder.image_size)


def collect_stage(
    cache: StageCache, cfg: CompareConfig, suite: str, *, tasks: Sequence[str] | None = None, label: str = ""
) -> dict:
    """Expert demonstrations of ``tasks`` of ``suite`` (default: the tasks ``cfg.tasks`` selects, else
    all). The same tasks, demonstrations per task, image size and seeds give the same stage, whichever
    setting asks for it."""
    from tclewm_rl.collectors import CollectConfig, collect_demonstrations
    from tclewm_rl.envs import list_tasks

    if tasks is None:
        tasks = cfg.suite_tasks(suite)
    tasks = list(tasks) if tasks is not None else list_tasks(suite)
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
    noise = float(getattr(cfg, "collect_action_noise", 0.0))
    if noise > 0:  # only when set: a clean collection's key is what it was before the option
        conf["action_noise"] = noise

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
                action_noise=noise,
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
    return cache.run("collect", conf, {}, work, label=label or suite)


def _warn_about_other_collections(cache: StageCache, conf: dict) -> None:
    """Before a new collection of a suite: name the fields in which other collections of the same
    tasks in this ``--out`` differ (e.g. a second process given another ``--collect-workers``); a
    collection of other tasks (each task's own, in the single-task setting) is no such mistake."""
    key = stage_key("collect", conf, {})
    if (cache.path("collect", key) / DONE_NAME).exists() or not cache.stages.is_dir():
        return
    for p in sorted(cache.stages.glob("collect-*/config.json")):
        try:
            other = read_json(p, shape={"config?": dict}, root=cache.root, what="stage config")
        except (OSError, UnreadableFileError, UnsafeFileError):  # another stage's: a damaged one says nothing
            continue
        oc = other.get("config") or {}
        if other.get("key") == key or oc.get("suite") != conf["suite"]:
            continue
        if oc.get("tasks") != conf.get("tasks"):  # another task's collection (the single-task setting)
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
UNION_FORMAT = 1  # bump when the union dataset's layout changes
# the all-suites setting's union numbering of the task ids (0: the dataset's own numbering)
_BC_UNION_FIELDS = ("task_id_offset", "num_tasks")
_BC_NON_KEY = {
    "wm_checkpoint",
    "action_stats",  # a path (the union's dataset): the union stage is an input of the BC stage instead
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


def wm_stage(
    cache: StageCache, cfg: CompareConfig, data: dict, v: Variant, seed: int, *, label: str = ""
) -> dict:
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

    label = label or f"{data['config']['suite']}/{v.label}/seed{seed}"
    return cache.run("wm", conf, {"data": data}, work, label=label)


def data_dir(cache: StageCache, data: dict) -> str:
    """The dataset directory of a ``collect`` or ``union`` stage's record."""
    return str((cache.path(data.get("stage", "collect"), data["key"]) / data["outputs"]["data"]).absolute())


def bc_stage(
    cache: StageCache,
    cfg: CompareConfig,
    data: dict,
    wm: dict | None,
    seed: int,
    label: str,
    *,
    encoder: Literal["wm", "random", "oracle"] = "wm",
    union: dict | None = None,
) -> dict:
    """BC on the frozen encoder of ``wm`` (``encoder="wm"``), on an untrained encoder of ``wm``'s
    architecture seeded with ``seed`` (``"random"``: ``wm`` only supplies the architecture, which
    the preset fixes, so it is not an input of the stage), or on oracle state (``wm`` unused).

    With ``union`` (the all-suites setting's :func:`union_stage`), BC still trains on ``data`` (one
    suite's demonstrations) but with the union's task ids (the suite's offset in the union added to
    its own) and the union's action statistics."""
    from tclewm_rl.trainers.bc import CHECKPOINT_NAME, TrainBCConfig, train_bc

    over = {k: v for k, v in (("steps", cfg.resolved("bc_steps")), ("batch_size", cfg.bc_batch_size)) if v}
    if encoder == "wm" and not wm:
        raise ValueError("a BC stage on a trained encoder needs its world-model stage")
    wm_ckpt = str((cache.path("wm", wm["key"]) / wm["outputs"]["checkpoint"]).absolute()) if wm else ""
    # a random encoder without a WM stage takes the preset's architecture (the same weights: the
    # architecture and the seed fix them)
    arch = cfg.model_preset if encoder == "random" and not wm else ""
    if union is not None:
        suite = data["config"]["suite"]
        over |= dict(
            action_stats=data_dir(cache, union),
            task_id_offset=int(union["config"]["offsets"][suite]),
            num_tasks=int(union["config"]["num_tasks"]),
        )
    base = TrainBCConfig.from_preset(
        cfg.model_preset, wm_checkpoint=wm_ckpt if encoder != "oracle" else "", encoder=encoder,
        random_architecture=arch,
        data=data_dir(cache, data), seed=seed, eval_rollouts=0, precision=stage_precision(cfg, "bc"),
        **over,
    )  # fmt: skip
    conf = {k: val for k, val in base.to_dict().items() if k not in _BC_NON_KEY}
    for k in _BC_UNION_FIELDS:  # in the key only where set: every other BC stage keeps its key
        if conf.get(k) == 0:
            conf.pop(k)
    if conf.get("head") == "dit":  # the DiT head's stages keep the keys they had before --head existed
        conf.pop("head")
        conf.pop("frames", None)
    inputs = {"data": data, "wm": wm} if encoder == "wm" else {"data": data}
    if union is not None:
        inputs["union"] = union  # whose action statistics and task numbering the head uses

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


UNION_CHUNK = 64  # episodes copied per commit of the union dataset


def union_stage(cache: StageCache, cfg: CompareConfig, datas: Mapping[str, dict]) -> dict:
    """One dataset of every suite's demonstrations (the all-suites setting's world-model data).

    ``datas`` maps each suite, in ``--suite`` order, to its ``collect`` record. The union numbers the
    tasks across suites: a task's id is its id within its suite plus the suite's offset, the number of
    tasks of the suites before it (``offsets``; ``num_tasks`` in all), so that the ids of different
    suites never coincide. Its action statistics are those of every suite's demonstrations together;
    the BC heads of the setting read both (:func:`bc_stage` with ``union``).
    """
    from tclewm_rl import keys
    from tclewm_rl.data import DemoDataset
    from tclewm_rl.data.dataset import str_to_key
    from tclewm_rl.envs import list_tasks

    offsets, n = {}, 0
    for suite in datas:
        offsets[suite] = n
        n += len(list_tasks(suite))
    conf = {
        "format": UNION_FORMAT,
        "suites": {s: list(r["config"]["tasks"]) for s, r in datas.items()},
        "offsets": offsets,
        "num_tasks": n,
    }

    def work(d: Path, resumed: bool) -> dict:
        sources = {s: DemoDataset.open(data_dir(cache, r)) for s, r in datas.items()}
        first = next(iter(sources.values())).manifest
        # the keys every suite records: privileged object poses differ per suite (the oracle baseline
        # and the analyses read each suite's own collection, never the union)
        common = [k for k in first["schema"] if all(k in ds.schema for ds in sources.values())]
        dropped = sorted({k for ds in sources.values() for k in ds.schema} - set(common))
        names = {
            f"{s}/{name}": offsets[s] + int(tid)
            for s, ds in sources.items()
            for tid, name in sorted(ds.task_names.items())
        }
        union = DemoDataset.create(
            d / "data",
            capacity=sum(ds.num_frames for ds in sources.values()),
            info={
                "suite": "+".join(sources),
                "tasks": list(names),
                "task_ids": names,  # explicit: the union's ids are not positions in a suite's registry
                "env_config": first.get("env_config"),
                "source": {
                    "kind": "union",
                    "suites": {s: r["key"] for s, r in datas.items()},
                    "dropped_keys": dropped,
                },  # fmt: skip
            },
            overwrite=True,  # an unfinished attempt starts over
            val_fraction=first["split"]["val_fraction"],
            split_seed=first["split"]["seed"],
        )
        for s, ds in sources.items():
            infos = ds.manifest["episodes"]["info"]
            for lo in range(0, ds.num_episodes, UNION_CHUNK):
                eps, info = [], []
                for e in range(lo, min(lo + UNION_CHUNK, ds.num_episodes)):
                    ep = ds.episode(e).select(*(str_to_key(k) for k in common)).clone()
                    ep.set(keys.TASK_ID, ep.get(keys.TASK_ID) + offsets[s])
                    eps.append(ep)
                    info.append({**(infos[e] or {}), "suite": s, "source_episode": e})
                union.append_episodes(eps, episode_info=info)
        union.set_status("complete")
        return {"data": "data", "episodes": int(union.num_episodes), "frames": int(union.num_frames)}

    return cache.run("union", conf, dict(datas), work, label="+".join(datas))


def eval_counts(rec: dict, tasks: Sequence[str]) -> tuple[list[int], list[int]]:
    """Per-task (successes, rollouts) of an evaluation stage, read from its ``results.json``."""
    d = Path(rec["dir"])
    res = read_json(
        inside(d, rec["outputs"]["results"], what=f"stage record {str(d / 'done.json')!r}: outputs.results"),
        shape={"tasks": {t: {"successes": int, "rollouts": int} for t in tasks}},
        root=d,
        what="evaluation",
    )
    return (
        [int(res["tasks"][t]["successes"]) for t in tasks],
        [int(res["tasks"][t]["rollouts"]) for t in tasks],
    )


def native_bf16(device: str) -> bool:
    """Whether ``device`` does bf16 natively (CUDA with bf16, a CPU with AMX / AVX512-BF16)."""
    from tclewm_rl.trainers.common import resolve_device, resolve_precision

    return resolve_precision("auto", resolve_device(device)) == "bf16"
