"""Behaviour cloning: the flow-matching DiT head on frozen world-model tokens (paper, appendix
"Behavior-cloning head").

``train_bc(cfg)`` is the whole recipe (``examples/train_bc.py`` is a thin CLI over it):

1. open the demonstrations (by default the dataset the world model was trained on) and build, for
   every frame t, the chunk of the next H = 8 actions (the last action repeated past the episode
   end, with a pad mask) and its task id (:class:`BCData`);
2. compute the frozen encoder's visual tokens (per view CLS + 4×4 pooled patch grid = 34 tokens)
   once per (dataset manifest, encoder checkpoint) and keep them in a
   :class:`~tclewm_rl.trainers.token_cache.TokenCache`, so BC steps never run the encoder;
3. train the head with :class:`~tclewm_rl.losses.FlowMatchingBCLoss` (AdamW, warm-up + cosine,
   gradient clipping), logging, atomic checkpoints and bit-identical resume as world-model
   training does;
4. end with a short closed-loop evaluation when the env of the dataset's suite exists.

Encoders (``cfg.encoder``): ``wm`` (the trained world model's encoder), ``random`` (a randomly
initialised frozen encoder of the same architecture: the lower bound) and ``oracle`` (no pixels:
ground-truth proprio + privileged state, one token per state entry: the upper bound).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import torch
from tensordict import TensorDict, TensorDictBase

from tclewm_rl import keys
from tclewm_rl.checkpoints import (
    BC_CHECKPOINT_FORMAT,
    WM_CHECKPOINT_FORMAT,
    _wm_checkpoint_file,
    build_frozen_encoder,
    load_bc_policy,
)
from tclewm_rl.config import config_field as _f
from tclewm_rl.modules.dit_policy import DiTHeadConfig, visual_tokens
from tclewm_rl.modules.oracle import OracleStateHead, StateFeatures
from tclewm_rl.modules.policy import (
    ActionNormalizer,
    FlowMatchingPolicy,
    make_bc_policy,
)
from tclewm_rl.safe_io import torch_dtype
from tclewm_rl.threads import configure_threads
from tclewm_rl.trainers.common import (
    CHECKPOINT_NAME,
    SUMMARY_NAME,
    NonFiniteLossError,
    TrainConfig,
    autocast,
    check_resume_config,
    cpu_supports_bf16,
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
    warmup_cosine,
)
from tclewm_rl.trainers.fast import compile_modules, make_adamw, uncompile_modules
from tclewm_rl.trainers.token_cache import TokenCache, encode_frames, file_digest

log = logging.getLogger(__name__)

__all__ = [
    "BC_PRESETS",
    "BC_CHECKPOINT_FORMAT",
    "PAD_MASK",
    "TrainBCConfig",
    "BCData",
    "BCTrainer",
    "OracleStateHead",
    "StateFeatures",
    "action_chunks",
    "build_frozen_encoder",
    "load_bc_policy",
    "resolve_dataset_path",
    "train_bc",
]

PAD_MASK = "pad_mask"  # [*, H] bool: chunk step past the episode end (the last action repeated)

# ``paper``: AdamW 2e-4, batch 256, 40k steps (paper appendix). ``cpu``: batch 64 at a slightly
# larger learning rate, 20k steps (about 20-25 min at 2 threads on this project's 2-core CPU): on
# spatial, 3k steps left pixel BC at 6-7 % success, 10k at 16 % and 20k at 24 % (README).
BC_PRESETS: dict[str, dict[str, Any]] = {
    "cpu": dict(steps=20_000, batch_size=64, lr=3e-4),
    "paper": dict(steps=40_000, batch_size=256, lr=2e-4),
}


@dataclass
class TrainBCConfig(TrainConfig):
    """BC training configuration (every field is a ``--flag`` of ``examples/train_bc.py``).

    Build it with :meth:`from_preset` to take a preset's step count, batch size and learning rate.

    Examples:
        >>> cfg = TrainBCConfig.from_preset("paper", wm_checkpoint="runs/wm")
        >>> cfg.batch_size, cfg.steps, cfg.lr
        (256, 40000, 0.0002)
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = BC_PRESETS

    preset: Literal["cpu", "paper"] = _f("cpu", "head size and training defaults: cpu or paper")
    wm_checkpoint: str = _f("", "world-model checkpoint (file or run dir); its encoder is frozen")
    random_architecture: str = _f(
        "",
        "--encoder random without --wm-checkpoint: the world-model preset (cpu or paper) whose encoder "
        "architecture is initialised at random",
    )
    encoder: Literal["wm", "random", "oracle"] = _f(
        "wm", "wm (trained encoder), random (lower bound) or oracle (proprio + privileged state)"
    )
    head: Literal["dit", "mlp"] = _f(
        "dit",
        "dit (flow-matching DiT on 34 visual tokens, action chunks) or mlp (CortexBench's MLP (256, 256, 256)"
        " on the CLS embeddings of --frames stacked frames + proprio, MSE, one action per step)",
    )
    frames: int = _f(3, "--head mlp: frames whose embeddings the MLP reads (CortexBench: 3)")
    data: str = _f("", "dataset directory (default: the dataset the world model was trained on)")
    out: str = _f("runs/bc", "output directory: checkpoint.pt, summary.json, logs, eval/")
    cache_dir: str = _f("runs/token_cache", "token cache folder (entries keyed by dataset + encoder)")
    cache_dtype: Literal["float16", "float32"] = _f(
        "float32",
        "dtype of cached tokens (float16 halves the cache; evaluation then rounds its tokens the same way)",
    )
    steps: int = _f(20_000, "optimizer steps")
    batch_size: int = _f(256, "frames per step")
    lr: float = _f(3e-4, "peak AdamW learning rate")
    weight_decay: float = _f(1e-4, "AdamW weight decay")
    warmup_frac: float = _f(0.02, "fraction of steps of linear warm-up before cosine decay")
    grad_clip: float = _f(1.0, "gradient-norm clip (0 disables)")
    horizon: int = _f(keys.ACTION_CHUNK_LEN, "H, actions per chunk")
    euler_steps: int = _f(10, "Euler steps of the sampler at inference")
    grid: int = _f(4, "side of the pooled patch grid per view")
    mask_padding: bool = _f(
        False,
        "exclude chunk steps past the episode end from the loss (default: learn to hold the last action)",
    )
    oracle_token_dim: int = _f(64, "token width of the oracle-state baseline")
    action_stats: str = _f(
        "",
        "dataset whose action mean/std normalise the actions (default: the training data's); the all-suites "
        "comparison passes the union of its suites",
    )
    task_id_offset: int = _f(
        0,
        "added to the data's and the env's task ids before the head's task embedding (the all-suites "
        "comparison numbers the tasks of several suites as one)",
    )
    num_tasks: int = _f(0, "entries of the head's task embedding (0: as many as the data's task ids need)")
    seed: int = _f(0, "seed of head init, random encoder and frame sampling")
    precision: Literal["auto", "fp32", "bf16"] = _f(
        "auto", "auto = bf16 on GPUs that support it and, with --fast, on AMX/AVX512-BF16 CPUs; else fp32"
    )
    device: str = _f("auto", "auto, cpu or cuda[:N]")
    logger: Literal["csv", "tensorboard", "none"] = _f("csv", "TorchRL logger")
    log_every: int = _f(25, "steps between logged training metrics")
    val_every: int = _f(500, "steps between validation passes (0: only at the end)")
    val_batches: int = _f(4, "batches per validation pass")
    ckpt_every: int = _f(500, "steps between checkpoints (the last step always checkpoints)")
    resume: bool = _f(False, "continue the run in --out from its checkpoint")
    overwrite: bool = _f(False, "replace an existing run in --out")
    stop_after: int = _f(0, "stop this session after N more steps (checkpointed); 0 = run to --steps")
    eval_rollouts: int = _f(4, "closed-loop rollouts per task at the end (0 disables)")
    eval_max_tasks: int = _f(0, "evaluate only the first N tasks at the end (0: all the dataset's)")
    eval_workers: int = _f(1, "env workers of that evaluation")
    progress: bool = _f(True, "show a progress bar")
    threads: int = _f(0, "torch intra-op threads (0: the thread policy's, see tclewm_rl.threads)")
    fast: bool = _f(
        True, "fast step: fused AdamW, bf16 on AMX CPUs with --precision auto (--no-fast: plain eager fp32)"
    )
    compile: bool = _f(False, "torch.compile the DiT head (falls back to eager with a warning)")

    def __post_init__(self):
        self._check(
            at_least_1=("steps", "batch_size", "horizon", "euler_steps", "grid", "log_every", "ckpt_every",
                        "oracle_token_dim", "eval_workers", "frames"),
            at_least_0=("val_every", "val_batches", "stop_after", "eval_rollouts", "eval_max_tasks",
                        "threads", "task_id_offset", "num_tasks"),
        )  # fmt: skip
        if self.encoder not in ("wm", "random", "oracle"):
            raise ValueError(f"encoder={self.encoder!r} must be 'wm', 'random' or 'oracle'")
        if self.head not in ("dit", "mlp"):
            raise ValueError(f"head={self.head!r} must be 'dit' or 'mlp'")
        if self.head == "mlp" and self.encoder == "oracle":
            raise ValueError("head='mlp' reads frozen frame embeddings: use --encoder wm or random")
        if self.random_architecture:
            if self.encoder != "random" or self.wm_checkpoint:
                raise ValueError(
                    f"random_architecture={self.random_architecture!r} is for --encoder random without "
                    "--wm-checkpoint; drop one of them"
                )
            from tclewm_rl.modules.presets import get_preset

            get_preset(self.random_architecture)  # a clear error for an unknown preset
            if not self.data:
                raise ValueError("random_architecture needs --data (there is no world model to take it from)")
        elif self.encoder in ("wm", "random") and not self.wm_checkpoint:
            raise ValueError(
                f"encoder={self.encoder!r} needs --wm-checkpoint (the world model whose encoder, or whose "
                "encoder architecture for 'random', the policy reads); train one with examples/train_wm.py"
            )
        if self.encoder == "oracle" and not (self.data or self.wm_checkpoint):
            raise ValueError("encoder='oracle' needs --data (or --wm-checkpoint to take its dataset)")


# ----------------------------------------------------------------------------------------------
# Chunks and data
# ----------------------------------------------------------------------------------------------
def action_chunks(
    lengths: torch.Tensor, offsets: torch.Tensor, horizon: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Row indices of the next ``horizon`` actions of every frame, and the pad mask.

    For the frame at step t of an episode of length L starting at row o, chunk step k reads row
    ``o + min(t + k, L − 1)``: past the end the last action is repeated and ``pad`` is True.

    Returns:
        ``(index [N, H] int64, pad [N, H] bool)``, rows in storage order (N = sum of lengths).

    Examples:
        >>> idx, pad = action_chunks(torch.tensor([3, 2]), torch.tensor([0, 3]), 4)
        >>> idx.tolist()
        [[0, 1, 2, 2], [1, 2, 2, 2], [2, 2, 2, 2], [3, 4, 4, 4], [4, 4, 4, 4]]
        >>> pad[0].tolist()
        [False, False, False, True]
    """
    if horizon < 1:
        raise ValueError(f"{horizon=} must be >= 1")
    lengths = torch.as_tensor(lengths, dtype=torch.long)
    offsets = torch.as_tensor(offsets, dtype=torch.long)
    if (lengths < 1).any():
        raise ValueError(f"episode lengths must be >= 1, got {lengths.tolist()}")
    ep = torch.repeat_interleave(torch.arange(lengths.numel()), lengths)  # [N]
    t = torch.arange(int(lengths.sum())) - torch.repeat_interleave(
        torch.cumsum(lengths, 0) - lengths, lengths
    )
    steps = t[:, None] + torch.arange(horizon)[None]  # [N, H]
    last = (lengths[ep] - 1)[:, None]
    pad = steps > last
    index = offsets[ep][:, None] + torch.minimum(steps, last)
    return index, pad


def _proprio_order(ds) -> tuple:
    """The proprio keys of the dataset's benchmark, in its order (``spec.proprio_keys``); our suites'
    five for a dataset whose suite no installed benchmark knows (imported ones)."""
    suite = ds.manifest.get("suite")
    if suite:
        try:
            from tclewm_rl.envs import suite_spec

            return tuple(suite_spec(str(suite)).proprio_keys)
        except (KeyError, LookupError, ImportError) as e:
            log.info(
                "suite %r of %s: no benchmark (%s); our suites' proprio keys are read", suite, ds.path, e
            )
    return keys.PROPRIO_KEYS


def _state_keys(ds) -> list:
    """Proprio + privileged keys of a dataset, in a fixed order (the benchmark's proprio order, then
    the privileged keys sorted)."""
    ks = [k for k in _proprio_order(ds) if k in ds.keys]
    ks += sorted((k for k in ds.keys if isinstance(k, tuple) and k[0] == keys.PRIVILEGED), key=str)
    return ks


class BCData:
    """Per-frame BC samples of a :class:`~tclewm_rl.data.DemoDataset`, in memory (tokens memory-mapped).

    Holds the raw actions [N, A], task ids [N], chunk indices/pad mask [N, H] (:func:`action_chunks`),
    the per-frame conditioning ``inputs`` ([N, 34, C] cached visual tokens, or [N, 1, F] oracle
    state) and the train/val frame rows. :meth:`sample` draws a batch of frames from torch's global
    RNG (so a checkpointed RNG state also restores the sampling stream).

    Args:
        dataset: the demonstrations.
        inputs: [N, M, C] per-frame conditioning, rows in storage order.
        horizon: H.
    """

    def __init__(self, dataset, inputs: torch.Tensor, *, horizon: int = keys.ACTION_CHUNK_LEN):
        n = dataset.num_frames
        if inputs.shape[0] != n or inputs.ndim != 3:
            raise ValueError(f"inputs must be [N={n}, M, C], got {tuple(inputs.shape)}")
        data = dataset.data
        self.actions = data.get(keys.ACTION).to(torch.float32).clone()  # [N, A]
        if not torch.isfinite(self.actions).all():
            bad = (~torch.isfinite(self.actions)).any(-1).nonzero()[:5, 0].tolist()
            raise ValueError(f"dataset {dataset.path} has non-finite actions (rows {bad}...); fix the data")
        self.task_ids = data.get(keys.TASK_ID).reshape(n).to(torch.long).clone()
        self.index, self.pad = action_chunks(dataset.episode_lengths, dataset.episode_offsets, horizon)
        self.inputs = inputs
        self.horizon = horizon
        self.rows = {s: self._rows(dataset, s) for s in ("train", "val")}
        if self.rows["train"].numel() == 0:
            self.rows["train"] = self._rows(dataset, "all")

    @staticmethod
    def _rows(ds, split: str) -> torch.Tensor:
        eps = ds.split(split)
        lengths, offsets = ds.episode_lengths, ds.episode_offsets
        if eps.numel() == 0:
            return torch.zeros(0, dtype=torch.long)
        return torch.cat([torch.arange(int(offsets[e]), int(offsets[e] + lengths[e])) for e in eps])

    def get(self, rows: torch.Tensor) -> TensorDict:
        """The samples of frame ``rows`` [B]: tokens, task id, raw action chunk [B, H, A], pad mask."""
        return TensorDict(
            {
                keys.VISUAL_TOKENS: self.inputs[rows].to(torch.float32),
                keys.TASK_ID: self.task_ids[rows],
                keys.ACTION_CHUNK: self.actions[self.index[rows]],
                PAD_MASK: self.pad[rows],
            },
            [rows.numel()],
        )

    def sample(self, batch_size: int, split: str = "train") -> TensorDict:
        rows = self.rows[split]
        if rows.numel() == 0:
            raise ValueError(f"the {split!r} split has no frames")
        return self.get(rows[torch.randint(rows.numel(), (batch_size,))])


# ----------------------------------------------------------------------------------------------
# Encoders
# ----------------------------------------------------------------------------------------------
def _cache_name(path: Path, kind: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", f"{path.name}-{kind}")[:80]


def _check_pixels_fit(ds, enc_cfg: dict) -> None:
    views = tuple(enc_cfg["views"])
    have = tuple(v for _, v in ds.pixel_keys)
    missing = [v for v in views if v not in have]
    if missing:
        raise ValueError(
            f"dataset {ds.path} has camera views {have} but the encoder reads {views} (missing {missing}); "
            "collect with both cameras or use the world model trained on this kind of data"
        )
    for v in views:
        shape = (ds.schema or {}).get(f"pixels/{v}", {}).get("shape")
        if shape is not None and shape[-1] != enc_cfg["image_size"]:
            raise ValueError(
                f"dataset {ds.path} stores {v} images of {shape[-2]}x{shape[-1]} px but the encoder expects "
                f"{enc_cfg['image_size']} px; collect with --image-size {enc_cfg['image_size']} or use a "
                "world model trained at this size"
            )


# ----------------------------------------------------------------------------------------------
# Trainer
# ----------------------------------------------------------------------------------------------
def _dataset_digest(ds) -> str:
    from tclewm_rl.data import MANIFEST_NAME

    return file_digest(Path(ds.path) / MANIFEST_NAME)


def resolve_bc_precision(precision: str, device: torch.device, *, fast: bool) -> str:
    """The BC step's concrete precision: :func:`resolve_precision`, except that on CPU ``"auto"``
    is bf16 only in the fast step on a CPU with AMX/AVX512-BF16. Eager bf16 was slower than fp32
    there (0.18 vs 0.10 s CPU time per step at B = 64), because SDPA's bf16 backward is slow on
    CPU; the DiT head now runs its attention as explicit bf16 matmuls, and the fast bf16 step was
    1.3x faster than fp32 at B = 256 (benchmarks/train_step.py prints both)."""
    if precision == "auto" and device.type == "cpu":
        return "bf16" if fast and cpu_supports_bf16() else "fp32"
    return resolve_precision(precision, device)


class BCTrainer:
    """Policy, loss, optimiser and data of one BC run; :meth:`update` is one pure step.

    Use :func:`train_bc` for the whole recipe; the trainer is public for users who want their own
    outer loop (``trainer.update(trainer.data.sample(B))`` returns the detached loss TensorDict).
    """

    def __init__(self, cfg: TrainBCConfig, dataset, *, cache: TokenCache | None = None):
        from tclewm_rl.losses import FlowMatchingBCLoss

        self.cfg = cfg
        self.device = resolve_device(cfg.device)
        self.precision = resolve_bc_precision(cfg.precision, self.device, fast=cfg.fast)
        self.dataset = dataset
        stats_ds = dataset
        if cfg.action_stats:
            from tclewm_rl.data import DemoDataset

            stats_ds = DemoDataset.open(cfg.action_stats)
        if keys.ACTION not in stats_ds.stats:
            raise ValueError(f"dataset {stats_ds.path} has no action statistics; is it empty?")
        stats = stats_ds.stats[keys.ACTION]
        self.action_dim = (
            int(dataset.stats[keys.ACTION]["mean"].numel()) if keys.ACTION in dataset.stats else 0
        )
        if stats["mean"].numel() != self.action_dim:
            raise ValueError(
                f"dataset {stats_ds.path} has {stats['mean'].numel()}-D actions but {dataset.path} has "
                f"{self.action_dim}-D ones; take the action statistics of a dataset of the same benchmark"
            )
        needed = cfg.task_id_offset + max(
            int(dataset.episode_task_ids.max()) + 1, len(dataset.manifest.get("tasks") or [])
        )
        num_tasks = cfg.num_tasks or needed
        if num_tasks < cfg.task_id_offset + int(dataset.episode_task_ids.max()) + 1:
            raise ValueError(
                f"num_tasks={cfg.num_tasks} is too few for the task ids of {dataset.path} (up to "
                f"{int(dataset.episode_task_ids.max())}) shifted by task_id_offset={cfg.task_id_offset}; "
                f"raise --num-tasks to >= {cfg.task_id_offset + int(dataset.episode_task_ids.max()) + 1}"
            )
        self.encoder_info: dict[str, Any] = {"kind": cfg.encoder}
        self.state_keys: list = []
        seed_everything(cfg.seed)
        if cfg.encoder == "oracle":
            inputs, head_cfg, head = self._oracle_inputs(num_tasks)
            self.policy = FlowMatchingPolicy(
                head, ActionNormalizer(stats["mean"], stats["std"]), num_steps=cfg.euler_steps, grid=cfg.grid
            )
        elif cfg.head == "mlp":
            from tclewm_rl.trainers.bc_mlp import build_mlp_policy

            tokens = self._token_inputs(cache)
            seed_everything(cfg.seed)
            cams = tuple(self.encoder_info["encoder_config"]["views"])
            self.policy, mlp_data = build_mlp_policy(dataset, tokens, cams, stats, frames=cfg.frames)
            head_cfg = None
        else:
            inputs = self._token_inputs(cache)
            head_cfg = DiTHeadConfig.preset(
                cfg.preset,
                token_dim=int(inputs.shape[-1]),
                num_tasks=num_tasks,
                horizon=cfg.horizon,
                num_visual_tokens=int(inputs.shape[-2]),
                task_id_offset=cfg.task_id_offset,
                action_dim=self.action_dim,
            )
            seed_everything(cfg.seed)  # head init independent of whether the cache was hit
            self.policy = make_bc_policy(
                head_cfg, action_mean=stats["mean"], action_std=stats["std"], num_steps=cfg.euler_steps,
                grid=cfg.grid, token_dtype=cfg.cache_dtype,
                cameras=tuple(self.encoder_info["encoder_config"]["views"]),
            )  # fmt: skip
        self.head_cfg = head_cfg
        self.policy.to(self.device)
        if cfg.head == "mlp":
            from tclewm_rl.losses import MLPBCLoss

            self.data, self.loss = mlp_data, MLPBCLoss(self.policy)
        else:
            self.data = BCData(dataset, inputs, horizon=cfg.horizon)
            self.loss = FlowMatchingBCLoss(self.policy)
        if cfg.mask_padding:
            self.loss.set_keys(pad_mask=PAD_MASK)
        params = [p for p in self.policy.head.parameters() if p.requires_grad]
        self.optimizer = make_adamw(params, lr=cfg.lr, weight_decay=cfg.weight_decay, fast=cfg.fast)
        self._compiled = cfg.compile and compile_modules([self.policy.head])
        self.warmup_s: float | None = None  # first step of this session (compilation included)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, warmup_cosine(cfg.steps, cfg.warmup_frac)
        )
        seed_everything(cfg.seed + 1)  # the sampling / noise stream
        self.step = 0
        self.last_finite: dict[str, float] = {}
        self.logger = None

    # -- inputs --------------------------------------------------------------------------------
    def _token_inputs(self, cache: TokenCache | None) -> torch.Tensor:
        cfg, ds = self.cfg, self.dataset
        arch = None
        if cfg.random_architecture:
            from tclewm_rl.modules.presets import get_preset

            arch = dataclasses.asdict(get_preset(cfg.random_architecture).encoder)
        encoder, info = build_frozen_encoder(
            cfg.encoder, cfg.wm_checkpoint or None, encoder_config=arch, seed=cfg.seed, device=self.device
        )
        _check_pixels_fit(ds, info["encoder_config"])
        self.encoder_info = info
        cams = tuple(info["encoder_config"]["views"])
        parts = {
            "dataset": str(Path(ds.path).resolve()),
            "manifest": _dataset_digest(ds),
            "encoder": f"{cfg.encoder}:{info['digest']}",
            "grid": cfg.grid,
            "cameras": list(cams),
            "dtype": cfg.cache_dtype,
        }
        self.encoder_info["cache_key"] = parts

        def encode(pixels):
            return visual_tokens(*encoder.encode_tokens(pixels), grid=cfg.grid)

        def compute():
            data = ds.data
            pixels = {c: data.get((keys.PIXELS, c)) for c in cams}
            return encode_frames(
                encode, pixels, batch_size=256, device=self.device,
                out_dtype=torch_dtype(cfg.cache_dtype, "cache_dtype"), progress=cfg.progress,
            )  # fmt: skip

        cache = cache or TokenCache(cfg.cache_dir)
        return cache.get_or_compute(parts, compute, name=_cache_name(Path(ds.path), cfg.encoder))

    def _oracle_inputs(self, num_tasks: int):
        cfg, ds = self.cfg, self.dataset
        self.state_keys = _state_keys(ds)
        if not any(k[0] == keys.PRIVILEGED for k in self.state_keys):
            raise ValueError(
                f"encoder='oracle' needs privileged state in the dataset, but {ds.path} has only "
                f"{[str(k) for k in self.state_keys]}; collect it with examples/collect_demos.py (which "
                "stores ('privileged', ...) entries)"
            )
        data = ds.data
        cols = [data.get(k).to(torch.float32).reshape(ds.num_frames, -1) for k in self.state_keys]
        dims = [c.shape[-1] for c in cols]
        state = torch.cat(cols, -1)  # [N, F]
        train = BCData._rows(ds, "train")
        ref = state[train] if train.numel() else state
        mean, std = ref.mean(0), ref.std(0, correction=0)
        head_cfg = DiTHeadConfig.preset(
            cfg.preset, token_dim=cfg.oracle_token_dim, num_tasks=num_tasks, horizon=cfg.horizon,
            num_visual_tokens=len(dims), task_id_offset=cfg.task_id_offset, action_dim=self.action_dim,
        )  # fmt: skip
        self.encoder_info = {"kind": "oracle", "state_keys": [list(k) for k in self.state_keys], "dims": dims}
        head = OracleStateHead(head_cfg, dims, mean, std)
        return state.unsqueeze(1), head_cfg, head

    # -- one step ------------------------------------------------------------------------------
    def update(self, batch: TensorDictBase) -> TensorDictBase:
        """One optimiser step on ``batch`` (frames); returns the detached loss TensorDict."""
        if self.warmup_s is not None:
            return self._update(batch)
        t0 = time.perf_counter()
        if not self._compiled:
            out = self._update(batch)
        else:
            state, rng = {k: v.clone() for k, v in self.policy.state_dict().items()}, rng_state()
            try:
                out = self._update(batch)
            except NonFiniteLossError:
                raise
            except Exception as e:  # noqa: BLE001 - a failed compile falls back to eager
                log.warning("torch.compile failed (%s: %s); training eagerly", type(e).__name__, str(e)[:200])
                uncompile_modules([self.policy.head])
                self._compiled = False
                self.policy.load_state_dict(state)
                set_rng_state(rng)
                self.optimizer.zero_grad(set_to_none=True)
                out = self._update(batch)
        self.warmup_s = time.perf_counter() - t0
        return out

    def _update(self, batch: TensorDictBase) -> TensorDictBase:
        self.policy.train()
        batch = batch.to(self.device, non_blocking=True)
        with autocast(self.device, self.precision):
            out = self.loss(batch)
        loss = out["loss_bc"].float()
        if not torch.isfinite(loss):
            raise NonFiniteLossError(
                f"non-finite loss_bc at step {self.step}: {float(loss.detach())}; last finite values: "
                f"{self.last_finite or 'none'}. No checkpoint was written for this step; lower --lr, use "
                "--precision fp32, or check the data."
            )
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        clip = self.cfg.grad_clip if self.cfg.grad_clip > 0 else float("inf")
        gn = torch.nn.utils.clip_grad_norm_(self.policy.head.parameters(), clip)
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        out = out.detach()
        out.set("grad_norm", gn.detach())
        self.last_finite = {k: round(float(v), 6) for k, v in out.items() if v.numel() == 1}
        return out

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Flow-matching loss and sampled-chunk MSE (normalised units) on the val split, with a fixed
        noise stream so that passes at different steps are comparable."""
        if self.cfg.val_batches == 0 or self.data.rows["val"].numel() == 0:
            return {}
        self.policy.eval()
        acc: dict[str, float] = {}
        with torch.random.fork_rng(devices=[self.device] if self.device.type == "cuda" else []):
            torch.manual_seed(self.cfg.seed + 12345)
            for _ in range(self.cfg.val_batches):
                batch = self.data.sample(self.cfg.batch_size, "val").to(self.device)
                with autocast(self.device, self.precision):
                    out = self.loss(batch)
                    chunk = self.policy(batch.clone(False).exclude(keys.ACTION_CHUNK))[keys.ACTION_CHUNK]
                norm = self.policy.normalizer
                mse = (norm.normalize(chunk.float()) - norm.normalize(batch[keys.ACTION_CHUNK])).pow(2).mean()
                for k, v in {**{k: float(v) for k, v in out.items()}, "action_mse": float(mse)}.items():
                    acc[k] = acc.get(k, 0.0) + v / self.cfg.val_batches
        self.policy.train()
        return acc

    # -- checkpoints ---------------------------------------------------------------------------
    def policy_record(self) -> dict[str, Any]:
        """What :func:`load_bc_policy` needs: kind, hparams, head + normaliser weights, encoder info."""
        hp = self.policy.hparams
        if self.head_cfg is not None:  # the MLP head's hparams are its own (hp["head"] == "mlp")
            hp["head"] = dataclasses.asdict(self.head_cfg)
        ds = self.dataset
        m = ds.manifest
        return {
            "kind": self.cfg.encoder,
            "head_kind": self.cfg.head,
            "hparams": hp,
            "head": self.policy.head.state_dict(),
            "normalizer": self.policy.normalizer.state_dict(),
            **(
                {"features": {"mean": self.policy.feature_mean, "std": self.policy.feature_std}}
                if self.cfg.head == "mlp"
                else {}
            ),  # fmt: skip
            "encoder": {k: v for k, v in self.encoder_info.items() if k != "cache_key"},
            "state_keys": [list(k) for k in self.state_keys],
            "env": {
                "suite": m.get("suite"),
                "tasks": m.get("tasks"),
                "image_size": (m.get("env_config") or {}).get("image_size"),
                "cameras": (m.get("env_config") or {}).get("cameras", list(keys.CAMERAS)),
                "action_dim": self.action_dim,
                "num_tasks": self.head_cfg.num_tasks if self.head_cfg is not None else None,
            },
        }

    def state_dict(self) -> dict[str, Any]:
        return {
            "format": BC_CHECKPOINT_FORMAT,
            "step": self.step,
            "train_config": self.cfg.to_dict(),
            "policy": self.policy_record(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "rng": rng_state(),
            "logger": self.logger.state_dict()
            if self.logger is not None and hasattr(self.logger, "state_dict")
            else None,
            "dataset": {"path": str(self.dataset.path), "manifest_digest": _dataset_digest(self.dataset)},
            "action_stats": {k: v.tolist() for k, v in self.dataset.stats[keys.ACTION].items()},
            "versions": {"torch": str(torch.__version__)},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("format") != BC_CHECKPOINT_FORMAT:
            raise ValueError(f"not a BC checkpoint (format={state.get('format')!r})")
        digest = _dataset_digest(self.dataset)
        if state["dataset"]["manifest_digest"] != digest:
            raise ValueError(
                f"the checkpoint was trained on a different dataset ({state['dataset']['path']}) than "
                f"{self.dataset.path} (manifest changed); resume with the same --data"
            )
        enc = state["policy"]["encoder"]
        if enc.get("digest") != self.encoder_info.get("digest"):  # None == None for the oracle
            raise ValueError(
                f"the checkpoint's encoder ({enc.get('checkpoint')}) differs from the given --wm-checkpoint "
                f"({self.encoder_info.get('checkpoint')}); resume with the same world model"
            )
        self.policy.head.load_state_dict(state["policy"]["head"])
        self.policy.normalizer.load_state_dict(state["policy"]["normalizer"])
        if "features" in state["policy"]:
            self.policy.feature_mean.copy_(state["policy"]["features"]["mean"])
            self.policy.feature_std.copy_(state["policy"]["features"]["std"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        set_rng_state(state["rng"])
        self.step = int(state["step"])

    def save(self, path: Path) -> None:
        save_if_finite(path, self.policy.head, self.step, self.state_dict())


# ----------------------------------------------------------------------------------------------
# The recipe
# ----------------------------------------------------------------------------------------------
def _prepare_out(cfg: TrainBCConfig) -> Path:
    return prepare_run_dir(cfg.out, resume=cfg.resume, overwrite=cfg.overwrite)


def resolve_dataset_path(cfg: TrainBCConfig) -> Path:
    """``cfg.data``, or the dataset recorded in the world-model checkpoint."""
    if cfg.data:
        return Path(cfg.data)
    state = load_checkpoint(_wm_checkpoint_file(cfg.wm_checkpoint), expect_format=WM_CHECKPOINT_FORMAT)
    return Path(state["dataset"]["path"])


def _final_evaluation(cfg: TrainBCConfig, out: Path, ds) -> dict | None:
    """A short closed-loop evaluation of the trained policy, when the dataset's suite has envs."""
    if cfg.eval_rollouts == 0:
        return None
    suite = ds.manifest.get("suite")
    tasks = list(ds.manifest.get("tasks") or [])
    try:
        from tclewm_rl.envs import list_tasks

        known = list_tasks(suite) if suite else []
    except (KeyError, LookupError, ImportError) as e:
        log.info("no closed-loop evaluation: no env for suite %r (%s)", suite, e)
        return None
    tasks = [t for t in tasks if t in known]
    if not tasks:
        log.info("no closed-loop evaluation: the dataset's suite %r has no envs for its tasks", suite)
        return None
    if cfg.eval_max_tasks:
        tasks = tasks[: cfg.eval_max_tasks]
    from tclewm_rl.collectors.evaluate import EvalConfig, evaluate

    ecfg = EvalConfig(
        policy=str(out / CHECKPOINT_NAME), suite=suite, tasks=tasks, rollouts_per_task=cfg.eval_rollouts,
        eval_seeds=1, workers=cfg.eval_workers, videos=1, out=str(out / "eval"), progress=cfg.progress,
        device="cpu", overwrite=True,
    )  # fmt: skip
    return evaluate(ecfg)


def train_bc(cfg: TrainBCConfig) -> dict[str, Any]:
    """Train a BC policy as configured; returns the final summary (also in ``out/summary.json``)."""

    from tclewm_rl.data import DemoDataset
    from tclewm_rl.modules.factories import parameter_count

    configure_threads(cfg.threads)
    out = _prepare_out(cfg)
    data_path = resolve_dataset_path(cfg)
    ds = DemoDataset.open(data_path)
    trainer = BCTrainer(cfg, ds)
    ckpt_path = out / CHECKPOINT_NAME
    logger_state = None
    if cfg.resume:
        state = load_checkpoint(ckpt_path, expect_format=BC_CHECKPOINT_FORMAT)
        check_resume_config(
            TrainBCConfig(**state["train_config"]), cfg,
            ("preset", "encoder", "steps", "batch_size", "lr", "weight_decay", "horizon", "seed",
             "mask_padding", "grid", "task_id_offset", "num_tasks", "head", "frames"),
        )  # fmt: skip
        trainer.load_state_dict(state)
        logger_state = state.get("logger")
        log.info("resumed %s at step %d", ckpt_path, trainer.step)
    trainer.logger = make_logger(cfg.logger, out / "logs", f"bc_{cfg.encoder}", state_dict=logger_state)
    n_head = parameter_count(trainer.policy.head)
    log.info("config: %s", json.dumps(cfg.to_dict()))
    log.info(
        "BC[%s]: head %.2fM params, inputs %s per frame, %d train / %d val frames, %s on %s",
        cfg.encoder, n_head / 1e6, tuple(trainer.data.inputs.shape[1:]), trainer.data.rows["train"].numel(),
        trainer.data.rows["val"].numel(), trainer.precision, trainer.device,
    )  # fmt: skip
    if trainer.logger is not None and trainer.step == 0:
        trainer.logger.log_hparams({**cfg.to_dict(), "params/head": n_head})

    loop = run_training_loop(
        trainer, cfg, sample=lambda: trainer.data.sample(cfg.batch_size),
        update=lambda b, _log_now: trainer.update(b), ckpt_path=ckpt_path, desc=f"bc[{cfg.encoder}]",
        postfix=lambda o: {"loss": f"{float(o['loss_bc']):.4f}", "gn": f"{float(o['grad_norm']):.2f}"},
    )  # fmt: skip
    last, wall = loop.last, loop.wall_s
    val = trainer.validate()
    if trainer.logger is not None:
        for k, v in val.items():
            trainer.logger.log_scalar(f"val/{k}", v, step=trainer.step)
    summary: dict[str, Any] = {
        "steps": trainer.step,
        "encoder": cfg.encoder,
        "preset": cfg.preset,
        "dataset": str(ds.path),
        "train_wall_s_this_session": round(wall, 2),
        # the first step of a session pays compilation / warm-up; steps/s is over the others
        "warmup_s": round(trainer.warmup_s, 3) if trainer.warmup_s is not None else None,
        "steps_per_s": round(loop.steady_steps_per_s, 3) if loop.steady_steps_per_s else None,
        "fast": cfg.fast,
        "compiled": bool(trainer._compiled),
        "precision": trainer.precision,
        "device": str(trainer.device),
        "params_head": n_head,
        "final_train": {k: float(v) for k, v in last.items()} if last is not None else {},
        "final_val": val,
        "checkpoint": str(ckpt_path),
    }
    (out / SUMMARY_NAME).write_text(json.dumps(summary, indent=2))  # before the (slower) evaluation
    if trainer.step >= cfg.steps:
        ev = _final_evaluation(cfg, out, ds)
        if ev is not None:
            summary["eval"] = {
                "success_rate": ev["overall"]["success_mean"],
                "rollouts": ev["overall"]["rollouts"],
                "results": str(Path(cfg.out) / "eval" / "results.json"),
            }
            if trainer.logger is not None:
                trainer.logger.log_scalar(
                    "eval/success_rate", ev["overall"]["success_mean"], step=trainer.step
                )
    (out / SUMMARY_NAME).write_text(json.dumps(summary, indent=2))
    src = val or summary["final_train"]
    log.info(
        "done: %d steps in %.1f s; loss_bc %.4f%s%s", trainer.step, wall, src.get("loss_bc", math.nan),
        f", val action_mse {val['action_mse']:.4f}" if "action_mse" in val else "",
        f", eval success {summary['eval']['success_rate']:.2f}" if "eval" in summary else "",
    )  # fmt: skip
    return summary
