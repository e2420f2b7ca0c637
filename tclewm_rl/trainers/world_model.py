"""World-model training: Raw LeWM or TC-LeWM on windowed demonstrations.

``train_world_model(cfg)`` is the whole recipe (``examples/train_wm.py`` is a thin CLI over it):

1. open the dataset (collecting a small default one first when ``cfg.data`` does not exist and
   ``cfg.collect_if_missing``), check it fits the model config (image size, views, action dim);
2. build the world model (action standardiser → multi-view encoder → predictor) and
   :class:`~tclewm_rl.losses.LeWMLoss` (SIGReg on z for ``raw``, on r = z − z̄ for ``tc``);
3. AdamW with linear warm-up + cosine decay, gradient clipping, bf16 autocast where supported;
4. log to a TorchRL logger, checkpoint atomically (weights, optimiser, RNG streams, logger state),
   resume bit-identically on CPU, stop with a clear message on a non-finite loss.

Under ``torchrun`` each rank samples its own windows (``batch_size / world_size`` of them), the
model runs under ``DistributedDataParallel`` with its BatchNorms pooling batch statistics over
ranks (:func:`~tclewm_rl.trainers.common.wrap_data_parallel`), and SIGReg is computed on the global
batch (autograd-aware all-reduce of the characteristic-function sums inside the loss). The
prediction MSE is a per-rank mean over equal shards, which DDP's gradient averaging turns into the
global mean. So the loss and every gradient equal those of one process on the concatenated batch
(tested with 2 gloo ranks on the real world model), except for dropout masks, which each rank
draws itself. The logged ``loss_pred`` is rank 0's shard; SIGReg and its diagnostics are global.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import torch
from tensordict import TensorDictBase
from torch import nn

from tclewm_rl import keys
from tclewm_rl.checkpoints import WM_CHECKPOINT_FORMAT, build_world_model, load_world_model
from tclewm_rl.config import config_field as _f
from tclewm_rl.modules.action_norm import StackedActionStandardizer
from tclewm_rl.threads import configure_threads
from tclewm_rl.trainers.common import (
    CHECKPOINT_NAME,
    SUMMARY_NAME,
    DistInfo,
    NonFiniteLossError,
    TrainConfig,
    autocast,
    check_resume_config,
    finite_on_all_ranks,
    init_distributed,
    load_checkpoint,
    make_logger,
    prepare_run_dir,
    resolve_device,
    resolve_precision,
    rng_state,
    run_training_loop,
    save_if_finite,
    seed_everything,
    set_rng_state,
    shutdown_distributed,
    warmup_cosine,
    wrap_data_parallel,
)
from tclewm_rl.trainers.fast import compile_modules, make_adamw, uncompile_modules

log = logging.getLogger(__name__)

__all__ = [
    "TRAIN_PRESETS",
    "TrainWMConfig",
    "StackedActionStandardizer",
    "build_world_model",
    "load_world_model",
    "train_world_model",
    "WorldModelTrainer",
]

CHECKPOINT_FORMAT = WM_CHECKPOINT_FORMAT

# Training defaults per preset. ``paper`` is the paper's / LeWM's recipe; ``cpu`` is sized so that
# ``python examples/train_wm.py`` (collection included) finishes in ~15 min on a 2-core CPU. The
# small cpu model trains few steps, so it uses a larger learning rate than the paper's 5e-5.
TRAIN_PRESETS: dict[str, dict[str, Any]] = {
    "cpu": dict(steps=1500, batch_size=32, lr=3e-4, num_directions=1024),
    "paper": dict(steps=10_000, batch_size=128, lr=5e-5, num_directions=1024),
}


@dataclass
class TrainWMConfig(TrainConfig):
    """World-model training configuration (every field is a ``--flag`` of ``examples/train_wm.py``).

    Build it with :meth:`from_preset` to take a preset's step count, batch size and learning rate.
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = TRAIN_PRESETS

    preset: Literal["cpu", "paper"] = _f("cpu", "model size and training defaults: cpu or paper")
    method: Literal["raw", "tc"] = _f("tc", "SIGReg target: raw (latent z) or tc (residual z - mean_W z)")
    window: int = _f(4, "TC centering window W in frames (2 <= W <= num_frames)")
    sigreg_weight: float = _f(0.09, "lambda, weight of SIGReg")
    num_directions: int = _f(1024, "J, random SIGReg directions per step")
    data: str = _f("data/spatial-wm", "dataset directory (collected there first if missing)")
    collect_if_missing: bool = _f(True, "collect a small dataset at --data when none exists")
    suite: str = _f("spatial", "suite collected when --data does not exist")
    demos_per_task: int = _f(6, "demonstrations per task collected when --data does not exist")
    collect_workers: int = _f(2, "env workers for that collection")
    image_size: int = _f(64, "render size for that collection (must match the preset's encoder)")
    out: str = _f("runs/wm", "output directory: checkpoint.pt, summary.json, logs")
    steps: int = _f(1500, "optimizer steps")
    batch_size: int = _f(32, "windows per step (global: split over ranks under torchrun)")
    lr: float = _f(3e-4, "peak AdamW learning rate")
    weight_decay: float = _f(1e-3, "AdamW weight decay")
    warmup_frac: float = _f(0.01, "fraction of steps of linear warm-up before cosine decay")
    grad_clip: float = _f(1.0, "gradient-norm clip (0 disables)")
    num_frames: int = _f(
        4, "T, frames per training clip (>= window; the predictor context h is the preset's, 3)"
    )
    frame_skip: int = _f(4, "k, raw steps between kept frames (their actions are stacked)")
    seed: int = _f(0, "seed of model init, sampling and SIGReg directions")
    precision: Literal["auto", "fp32", "bf16"] = _f("auto", "auto = bf16 where the CPU/GPU supports it")
    device: str = _f("auto", "auto, cpu or cuda[:N]")
    logger: Literal["csv", "tensorboard", "none"] = _f("csv", "TorchRL logger")
    log_every: int = _f(10, "steps between logged training metrics")
    val_every: int = _f(250, "steps between validation passes (0: only at the end)")
    val_batches: int = _f(4, "batches per validation pass")
    ckpt_every: int = _f(250, "steps between checkpoints (the last step always checkpoints)")
    resume: bool = _f(False, "continue the run in --out from its checkpoint")
    overwrite: bool = _f(False, "replace an existing run in --out")
    stop_after: int = _f(0, "stop this session after N more steps (checkpointed); 0 = run to --steps")
    progress: bool = _f(True, "show a progress bar")
    threads: int = _f(0, "torch intra-op threads (0: the thread policy's, see tclewm_rl.threads)")
    fast: bool = _f(True, "fast step: fused AdamW, diagnostics on logged steps only (--no-fast: plain eager)")
    compile: bool = _f(False, "torch.compile encoder and predictor (falls back to eager with a warning)")

    def __post_init__(self):
        self._check(
            at_least_1=("steps", "batch_size", "num_directions", "frame_skip", "demos_per_task",
                        "collect_workers", "log_every", "ckpt_every"),
            at_least_0=("val_every", "val_batches", "stop_after", "threads"),
        )  # fmt: skip
        if self.method not in ("raw", "tc"):
            raise ValueError(f"method={self.method!r} must be 'raw' or 'tc'")
        if self.num_frames < 2:
            raise ValueError(f"num_frames={self.num_frames} must be >= 2 (a context frame and a target)")
        if self.method == "tc" and not 2 <= self.window <= self.num_frames:
            raise ValueError(
                f"window={self.window} must satisfy 2 <= W <= num_frames={self.num_frames}: W = 1 makes the "
                "residual identically 0 and W > T has no frames to centre over"
            )
        if self.sigreg_weight < 0:
            raise ValueError(f"sigreg_weight={self.sigreg_weight} must be >= 0")


def dataset_action_dim(ds) -> int:
    """A, the size of one action of ``ds`` (its schema; 7, our suites', for a dataset without one)."""
    act = (ds.schema or {}).get("action", {}).get("shape")
    if act is None:
        return keys.ACTION_DIM
    if len(act) < 1:
        raise ValueError(f"dataset {ds.path} stores scalar actions (shape {act}); expected [A] per step")
    return int(act[-1])


def dataset_views(ds) -> tuple[str, ...] | None:
    """The camera views ``ds`` was collected with, in the benchmark's order, when its manifest records
    them and it stores them all (``None``: not recorded; the preset's views apply)."""
    cams = (ds.manifest.get("env_config") or {}).get("cameras")
    stored = {v for _, v in ds.pixel_keys}
    if not cams or not all(c in stored for c in cams):
        return None
    return tuple(cams)


def _model_config(
    cfg: TrainWMConfig, action_dim: int = keys.ACTION_DIM, views: tuple[str, ...] | None = None
):
    from tclewm_rl.modules.presets import get_preset

    mc = get_preset(cfg.preset)
    # The predictor's context h stays the preset's (paper: 3) whatever the clip length T: with
    # T > h + 1 (e.g. the W = 8 / 16 ablations, which need T >= W) every prediction still sees at
    # most h frames (the predictor slides its window), as in the paper. The checkpoint records the
    # env's action size A (raw_action_dim) beside k·A, so readers take k from it rather than k·A // 7.
    mc.predictor = dataclasses.replace(
        mc.predictor, action_dim=cfg.frame_skip * action_dim, raw_action_dim=int(action_dim)
    )
    if views is not None:  # the dataset's benchmark's cameras (ours: the preset's agentview, wrist)
        mc.encoder = dataclasses.replace(mc.encoder, views=tuple(views))
    return mc


def _dataset_fingerprint(ds) -> str:
    m = ds.manifest
    blob = json.dumps(
        {"episodes": m.get("episodes", {}).get("lengths"), "stats": m.get("stats")},
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def open_or_collect_dataset(cfg: TrainWMConfig, dist: DistInfo):
    """Open ``cfg.data``; collect a small default dataset there first when it does not exist."""
    from tclewm_rl.data import DemoDataset
    from tclewm_rl.data.dataset import MANIFEST_NAME

    path = Path(cfg.data)
    if not (path / MANIFEST_NAME).exists():
        if not cfg.collect_if_missing:
            raise FileNotFoundError(
                f"no dataset at {str(path)!r} (no {MANIFEST_NAME}); collect one with "
                f"`python examples/collect_demos.py --suite {cfg.suite} --out {path}` or pass "
                "--collect-if-missing true"
            )
        if dist.is_main:
            from tclewm_rl.collectors import CollectConfig, collect_demonstrations

            log.info(
                "no dataset at %s: collecting %d demos/task of suite %r", path, cfg.demos_per_task, cfg.suite
            )
            collect_demonstrations(
                CollectConfig(
                    suite=cfg.suite,
                    out=str(path),
                    demos_per_task=cfg.demos_per_task,
                    workers=cfg.collect_workers,
                    image_size=cfg.image_size,
                    seed=cfg.seed,
                    progress=cfg.progress,
                )
            )
        if dist.enabled:
            torch.distributed.barrier()
    return DemoDataset.open(path)


def check_dataset_fits(ds, model_cfg, cfg: TrainWMConfig) -> None:
    """Refuse a dataset whose images, views or actions do not fit the model, saying what to do."""
    views = tuple(v for _, v in ds.pixel_keys)
    want = tuple(model_cfg.encoder.views)
    missing = [v for v in want if v not in views]
    if missing:
        raise ValueError(
            f"dataset {ds.path} has camera views {views} but the {cfg.preset!r} model needs {want} "
            f"(missing {missing}); collect with both cameras or change the encoder views"
        )
    schema = ds.schema or {}
    for v in want:
        shape = schema.get(f"pixels/{v}", {}).get("shape")
        if shape is not None and tuple(shape[-2:]) != (model_cfg.encoder.image_size,) * 2:
            raise ValueError(
                f"dataset {ds.path} stores {v} images of {shape[-2]}x{shape[-1]} px but preset "
                f"{cfg.preset!r} "
                f"expects {model_cfg.encoder.image_size} px; collect with --image-size "
                f"{model_cfg.encoder.image_size} or choose the matching preset"
            )
    act = schema.get("action", {}).get("shape")
    want_a = model_cfg.predictor.step_action_dim
    if act is not None and tuple(act[-1:]) != (want_a,):
        raise ValueError(
            f"dataset {ds.path} has actions of shape {act}; the world model expects {want_a}-D actions"
        )


class WorldModelTrainer:
    """Holds the model, loss, optimiser and logger of one run; :meth:`update` is one pure step.

    Use :func:`train_world_model` for the whole recipe; the trainer is public for users who want
    their own outer loop (``trainer.update(batch)`` returns the detached loss TensorDict).
    """

    def __init__(self, cfg: TrainWMConfig, dataset, *, dist: DistInfo | None = None):
        from tclewm_rl.data import WindowConfig, WindowSampler
        from tclewm_rl.losses import LeWMLoss

        self.cfg = cfg
        self.dist = dist or DistInfo()
        self.device = resolve_device(cfg.device)
        self.precision = resolve_precision(cfg.precision, self.device)
        self.dataset = dataset
        self.model_cfg = _model_config(cfg, dataset_action_dim(dataset), dataset_views(dataset))
        check_dataset_fits(dataset, self.model_cfg, cfg)
        if cfg.batch_size % self.dist.world_size:
            raise ValueError(
                f"batch_size={cfg.batch_size} must be divisible by the {self.dist.world_size} ranks"
            )
        seed_everything(cfg.seed)  # same initial weights on every rank
        stats = dataset.stats["action"]
        # The predictor predicts only the T-1 frames that have a target (LeWM; issue 11): the last
        # frame's output would double its compute and enter the projector's BatchNorm statistics.
        self.world_model = build_world_model(
            self.model_cfg, stats["mean"], stats["std"], targets_only=True
        ).to(self.device)
        # Under torchrun the loss runs the model through DDP (gradient averaging over ranks) with
        # the projectors' BatchNorms pooling their statistics over ranks (wrap_data_parallel); the
        # SIGReg inside the loss all-reduces its characteristic functions. With equal per-rank
        # batches, the step is then the single-process step on the concatenated batch (up to
        # dropout masks, which each rank draws itself).
        model_for_loss = self.world_model
        if self.dist.enabled:
            model_for_loss = wrap_data_parallel(self.world_model, self.device)
        self.loss = LeWMLoss(
            model_for_loss,
            method=cfg.method,
            sigreg_weight=cfg.sigreg_weight,
            window=cfg.window,
            num_directions=cfg.num_directions,
            seed=cfg.seed,
        ).to(self.device)
        params = [p for p in self.world_model.parameters() if p.requires_grad]
        self.optimizer = make_adamw(params, lr=cfg.lr, weight_decay=cfg.weight_decay, fast=cfg.fast)
        self._compiled = cfg.compile and compile_modules(self._nets())
        self.warmup_s: float | None = None  # first step of this session (compilation included)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, warmup_cosine(cfg.steps, cfg.warmup_frac)
        )
        # Windows are drawn from torch's global RNG (seeded per rank), so the RNG state saved in
        # the checkpoint also restores the sampling stream on resume.
        seed_everything(cfg.seed + 1000 * self.dist.rank)
        wcfg = dict(batch_size=cfg.batch_size // self.dist.world_size, num_frames=cfg.num_frames,
                    frame_skip=cfg.frame_skip,
                    pixel_keys=[(keys.PIXELS, v) for v in self.model_cfg.encoder.views])  # fmt: skip
        self.train_sampler = WindowSampler(dataset, WindowConfig(split="train", **wcfg))
        self.val_sampler = None
        if dataset.split("val").numel():
            try:
                self.val_sampler = WindowSampler(dataset, WindowConfig(split="val", **wcfg))
            except Exception as e:  # noqa: BLE001 - a short val split only disables validation
                log.warning("validation disabled: %s", e)
        self.step = 0
        self.last_finite: dict[str, float] = {}
        self.logger = None

    def _nets(self) -> list[nn.Module]:
        return [self.world_model["encoder"].module, self.world_model["predictor"].module]

    # -- one step ------------------------------------------------------------------------------
    def update(self, batch: TensorDictBase, *, diagnostics: bool = True) -> TensorDictBase:
        """One optimiser step on ``batch`` ([B, T] windows); returns the detached loss TensorDict.

        ``diagnostics=False`` skips the loss's diagnostics on this step (the fast loop does so on
        steps it does not log); the losses and the update are the same.
        """
        if self.warmup_s is None:
            t0 = time.perf_counter()
            out = self._first_update(batch, diagnostics)
            self.warmup_s = time.perf_counter() - t0
            return out
        return self._update(batch, diagnostics)

    def _first_update(self, batch: TensorDictBase, diagnostics: bool) -> TensorDictBase:
        if not self._compiled:
            return self._update(batch, diagnostics)
        state = {k: v.clone() for k, v in self.world_model.state_dict().items()}
        rng, direction_step = rng_state(), self.loss.sigreg_loss.step
        try:
            return self._update(batch, diagnostics)
        except NonFiniteLossError:
            raise
        except Exception as e:  # noqa: BLE001 - a failed compile falls back to eager
            log.warning("torch.compile failed (%s: %s); training eagerly", type(e).__name__, str(e)[:200])
            uncompile_modules(self._nets())
            self._compiled = False
            self.world_model.load_state_dict(state)
            set_rng_state(rng)
            self.loss.set_step(direction_step)
            self.optimizer.zero_grad(set_to_none=True)
            return self._update(batch, diagnostics)

    def _update(self, batch: TensorDictBase, diagnostics: bool) -> TensorDictBase:
        self.world_model.train()
        batch = batch.to(self.device, non_blocking=True)
        with (
            autocast(self.device, self.precision),
            contextlib.nullcontext() if diagnostics else self.loss.diagnostics_off(),
        ):
            out = self.loss(batch)
        total = out["loss_pred"] + out["loss_sigreg"]
        if not finite_on_all_ranks(total.detach(), self.dist):  # every rank stops, none waits
            where = f" on rank {self.dist.rank}" if not torch.isfinite(total) else " on another rank"
            raise NonFiniteLossError(
                f"non-finite loss{where if self.dist.enabled else ''} at step {self.step}: "
                f"loss_pred={float(out['loss_pred'].detach())}, "
                f"loss_sigreg={float(out['loss_sigreg'].detach())}; "
                f"last finite values: {self.last_finite or 'none'}. "
                "No checkpoint was written for this step; lower --lr, use --precision fp32, or check the "
                "data."
            )
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        if self.cfg.grad_clip > 0:
            gn = torch.nn.utils.clip_grad_norm_(self.world_model.parameters(), self.cfg.grad_clip)
        else:
            gn = torch.nn.utils.clip_grad_norm_(self.world_model.parameters(), float("inf"))
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        out = out.detach()
        out.set("loss", total.detach())
        out.set("grad_norm", gn.detach())
        self.last_finite = {k: round(float(v), 6) for k, v in out.items() if v.numel() == 1}
        return out

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        if self.val_sampler is None or self.cfg.val_batches == 0:
            return {}
        self.world_model.eval()
        acc: dict[str, float] = {}
        for _ in range(self.cfg.val_batches):
            with autocast(self.device, self.precision):
                out = self.loss(self.val_sampler.sample().to(self.device))
            for k, v in out.items():
                acc[k] = acc.get(k, 0.0) + float(v) / self.cfg.val_batches
        self.world_model.train()
        return acc

    # -- checkpoints ---------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT,
            "step": self.step,
            "train_config": self.cfg.to_dict(),
            "model_config": self.model_cfg.to_dict(),
            "world_model": self.world_model.state_dict(),
            "sigreg": self.loss.sigreg_loss.state_dict(),  # the direction stream's counter
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "rng": rng_state(),
            "logger": self.logger.state_dict()
            if self.logger is not None and hasattr(self.logger, "state_dict")
            else None,
            "dataset": {"path": str(self.dataset.path), "fingerprint": _dataset_fingerprint(self.dataset)},
            "action_stats": {k: v.tolist() for k, v in self.dataset.stats["action"].items()},
            "versions": {"torch": str(torch.__version__)},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"not a world-model checkpoint (format={state.get('format')!r})")
        fp = _dataset_fingerprint(self.dataset)
        if state["dataset"]["fingerprint"] != fp:
            raise ValueError(
                f"the checkpoint was trained on a different dataset ({state['dataset']['path']}, fingerprint "
                f"{state['dataset']['fingerprint']}) than {self.dataset.path} ({fp}); resume with the same "
                "--data"
            )
        self.world_model.load_state_dict(state["world_model"])
        self.loss.sigreg_loss.load_state_dict(state["sigreg"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        set_rng_state(state["rng"])
        self.step = int(state["step"])

    def save(self, path: Path) -> None:
        save_if_finite(path, self.world_model, self.step, self.state_dict())


def _prepare_out(cfg: TrainWMConfig) -> Path:
    return prepare_run_dir(cfg.out, resume=cfg.resume, overwrite=cfg.overwrite)


def train_world_model(cfg: TrainWMConfig) -> dict[str, Any]:
    """Train a world model as configured; returns the final summary (also in ``out/summary.json``)."""

    from tclewm_rl.modules.factories import parameter_count

    configure_threads(cfg.threads)
    device = resolve_device(cfg.device)
    dist = init_distributed(device)
    out = _prepare_out(cfg) if dist.is_main else Path(cfg.out)
    if dist.enabled:
        torch.distributed.barrier()
    ds = open_or_collect_dataset(cfg, dist)
    trainer = WorldModelTrainer(cfg, ds, dist=dist)
    ckpt_path = out / CHECKPOINT_NAME
    logger_state = None
    if cfg.resume:
        state = load_checkpoint(ckpt_path, expect_format=CHECKPOINT_FORMAT)
        check_resume_config(
            TrainWMConfig(**state["train_config"]), cfg,
            ("preset", "method", "window", "sigreg_weight", "num_directions", "steps", "batch_size", "lr",
             "num_frames", "frame_skip", "seed"),
        )  # fmt: skip
        trainer.load_state_dict(state)
        logger_state = state.get("logger")
        log.info("resumed %s at step %d", ckpt_path, trainer.step)
    if dist.is_main:
        trainer.logger = make_logger(cfg.logger, out / "logs", f"wm_{cfg.method}", state_dict=logger_state)
        n_enc = parameter_count(trainer.world_model["encoder"])
        n_pred = parameter_count(trainer.world_model["predictor"])
        log.info("config: %s", json.dumps(cfg.to_dict()))
        log.info(
            "world model: encoder %.2fM, predictor %.2fM params; %s on %s, precision %s; %d windows in train",
            n_enc / 1e6, n_pred / 1e6, cfg.method, trainer.device, trainer.precision,
            trainer.train_sampler.num_windows,
        )  # fmt: skip
        if trainer.logger is not None and trainer.step == 0:
            trainer.logger.log_hparams({**cfg.to_dict(), "params/encoder": n_enc, "params/predictor": n_pred})

    loop = run_training_loop(
        trainer, cfg, sample=trainer.train_sampler.sample,
        update=lambda b, log_now: trainer.update(b, diagnostics=log_now or not cfg.fast),
        ckpt_path=ckpt_path, desc=f"wm[{cfg.method}]", is_main=dist.is_main,
        postfix=lambda o: {
            "pred": f"{float(o['loss_pred']):.4f}", "sigreg": f"{float(o['sigreg']):.3f}",
            "r_var": f"{float(o.get('var_residual', torch.nan)):.3f}",
        },
    )  # fmt: skip
    last, wall = loop.last, loop.wall_s
    val = trainer.validate()
    summary = {
        "steps": trainer.step,
        "method": cfg.method,
        "preset": cfg.preset,
        "train_wall_s_this_session": round(wall, 2),
        # the first step of a session pays compilation / warm-up; steps/s is over the others
        "warmup_s": round(trainer.warmup_s, 3) if trainer.warmup_s is not None else None,
        "steps_per_s": round(loop.steady_steps_per_s, 3) if loop.steady_steps_per_s else None,
        "fast": cfg.fast,
        "compiled": bool(trainer._compiled),
        "precision": trainer.precision,
        "device": str(trainer.device),
        "world_size": dist.world_size,
        "final_train": {k: float(v) for k, v in last.items()} if last is not None else {},
        "final_val": val,
        "checkpoint": str(ckpt_path),
    }
    if dist.is_main:
        if trainer.logger is not None:
            for k, v in val.items():
                trainer.logger.log_scalar(f"val/{k}", v, step=trainer.step)
        (out / SUMMARY_NAME).write_text(json.dumps(summary, indent=2))
        src = val or summary["final_train"]
        log.info(
            "done: %d steps in %.1f s; loss_pred %.4f, sigreg %.3f; variance allocation: persistent %.4f, "
            "residual %.4f (%s)",
            trainer.step, wall, src.get("loss_pred", float("nan")), src.get("sigreg", float("nan")),
            src.get("var_persistent", float("nan")), src.get("var_residual", float("nan")),
            "val" if val else "train",
        )  # fmt: skip
    if dist.enabled:
        del trainer  # frees the DDP model first (see shutdown_distributed)
        shutdown_distributed()
    return summary
