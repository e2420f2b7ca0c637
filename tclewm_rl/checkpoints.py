"""Checkpoint files, in one place: safe writing and reading, and rebuilding the trained world model
and BC policy from them.

A checkpoint is a ``dict`` of tensors and plain Python values (``dict``/``list``/``tuple``/``str``/
``int``/``float``/``bool``/``None``): configs are stored as dicts (``to_dict``) and rebuilt on load,
RNG states as tensors and ints. :func:`save_checkpoint` refuses anything else, and
:func:`load_checkpoint` reads with ``torch.load(weights_only=True)``, so opening a ``.pt`` file
someone else made cannot run code: a file that needs any other type to unpickle is refused with
:class:`~tclewm_rl.errors.UnsafeCheckpointError` (checkpoints written before this rule, which held
a numpy RNG state, are refused too and must be re-created).

This module sits below trainers, collectors (evaluation) and analysis, which all read checkpoints
through it, so that evaluation and analysis never import a trainer. It builds models from
:mod:`tclewm_rl.modules` only.

Examples:
    >>> import tempfile, pathlib, torch
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "checkpoint.pt"
    >>> _ = save_checkpoint(p, {"format": "demo/1", "w": torch.ones(2), "cfg": {"lr": 0.1}})
    >>> load_checkpoint(p, expect_format="demo/1")["cfg"]
    {'lr': 0.1}
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import hashlib
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn

from tclewm_rl import keys
from tclewm_rl.errors import CheckpointError, UnreadableFileError, UnsafeCheckpointError, UnsafeFileError
from tclewm_rl.safe_io import check_shape, load_torch

__all__ = [
    "CHECKPOINT_NAME",
    "WM_CHECKPOINT_FORMAT",
    "BC_CHECKPOINT_FORMAT",
    "CheckpointError",
    "UnsafeCheckpointError",
    "build_frozen_encoder",
    "build_world_model",
    "check_plain",
    "file_digest",
    "load_bc_policy",
    "load_checkpoint",
    "load_world_model",
    "resolve_checkpoint",
    "save_checkpoint",
    "state_digest",
]

CHECKPOINT_NAME = "checkpoint.pt"
WM_CHECKPOINT_FORMAT = "tclewm-rl/world-model/1"
BC_CHECKPOINT_FORMAT = "tclewm-rl/bc-policy/1"

# What torch.load(weights_only=True) rebuilds without running code, besides containers and tensors.
_PLAIN_LEAVES = (str, int, float, bool, type(None), bytes, torch.Tensor, torch.nn.Parameter, torch.Size,
                 torch.dtype, torch.device)  # fmt: skip


# ----------------------------------------------------------------------------------------------
# Files
# ----------------------------------------------------------------------------------------------
def file_digest(path: str | os.PathLike, *, chunk_size: int = 1 << 20) -> str:
    """SHA-256 (hex) of a file's bytes, e.g. an encoder checkpoint or a dataset manifest.

    Examples:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "x.bin"; _ = p.write_bytes(b"abc")
        >>> file_digest(p)[:12]
        'ba7816bf8f01'
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"cannot hash {str(path)!r}: not a file")
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk_size):
            h.update(block)
    return h.hexdigest()


def resolve_checkpoint(path: str | os.PathLike, *, hint: str = "check the path or train one first") -> Path:
    """``path`` itself, or ``path/checkpoint.pt`` for a run directory; a missing file is an error
    that ends with ``hint`` (what to do)."""
    p = Path(path)
    if p.is_dir():
        p = p / CHECKPOINT_NAME
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist; {hint}")
    return p


def check_plain(state: Any, where: str = "") -> None:
    """Raise ``TypeError`` naming the first entry of ``state`` that is not a tensor or a plain
    Python value (such an entry would make the checkpoint unloadable with ``weights_only=True``).

    Examples:
        >>> check_plain({"w": torch.zeros(1), "cfg": {"lr": 0.1, "views": ("a", "b")}})
        >>> import numpy as np
        >>> try:
        ...     check_plain({"rng": {"numpy": np.zeros(2)}})
        ... except TypeError as e:
        ...     print(str(e)[:50])
        checkpoint entry 'rng/numpy' is a numpy.ndarray; c
    """
    # exact types: a subclass (torch's TorchVersion is a str) needs its class to unpickle
    if type(state) in _PLAIN_LEAVES:
        return
    if type(state) in (dict, collections.OrderedDict):
        for k, v in state.items():
            if type(k) not in (str, int):
                raise TypeError(f"checkpoint entry {where or '/'!r} has a key of type {type(k).__name__}")
            check_plain(v, f"{where}/{k}" if where else str(k))
        return
    if type(state) in (list, tuple):
        for i, v in enumerate(state):
            check_plain(v, f"{where}[{i}]")
        return
    raise TypeError(
        f"checkpoint entry {where!r} is a {type(state).__module__}.{type(state).__qualname__}; checkpoints "
        "hold only tensors and plain Python values (dict, list, tuple, str, int, float, bool, None): "
        "convert it (e.g. torch.as_tensor, .tolist(), a config's to_dict())"
    )


def save_checkpoint(path: str | os.PathLike, state: Mapping[str, Any]) -> Path:
    """Write ``state`` with ``torch.save`` atomically: a temporary file in the same folder, fsync,
    then ``os.replace``. A kill at any moment leaves either the old checkpoint or the new one,
    never a truncated file.

    Raises:
        TypeError: an entry of ``state`` is not a tensor or a plain Python value (:func:`check_plain`);
            nothing is written.
    """
    check_plain(dict(state))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(dict(state), f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def load_checkpoint(
    path: str | os.PathLike, *, map_location="cpu", expect_format: str | None = None
) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint` with ``torch.load(weights_only=True)``
    (through :func:`tclewm_rl.safe_io.load_torch`, the package's one safe reader).

    Args:
        path: the checkpoint file.
        map_location: where tensors go.
        expect_format: when given, the checkpoint's ``"format"`` entry must equal it.

    Raises:
        FileNotFoundError: no such file.
        UnsafeCheckpointError: the file needs more than tensors and plain values to load: it is not
            a safe tclewm-rl checkpoint (a crafted file could run code; it is not opened).
        CheckpointError: the file is unreadable (truncated, not a torch file), not a checkpoint
            dict, or of another format than ``expect_format``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist; check the path or train one first")
    try:
        state = load_torch(path, map_location=map_location)
    except UnreadableFileError:  # not a pickle of objects at all (random bytes, another file type)
        raise CheckpointError(
            f"checkpoint {str(path)!r} could not be read (it is not a torch file); it may be truncated "
            "or not a tclewm-rl checkpoint"
        ) from None
    except UnsafeFileError as e:
        # weights_only refuses any global it does not know (a class, a function such as exec or
        # os.system) before calling it: the file's code never runs.
        what = f" (it asks for {e.wanted})" if getattr(e, "wanted", None) else ""
        raise UnsafeCheckpointError(
            f"{str(path)!r} is not a safe tclewm-rl checkpoint: loading it needs Python objects other than "
            f"tensors and plain values{what}, which could run code, so it was not loaded. tclewm-rl "
            "checkpoints hold only tensors and plain values (torch.load(weights_only=True)); checkpoints "
            "written by tclewm-rl before this rule must be re-created (re-train, or re-run the stage)"
        ) from None
    except Exception as e:  # noqa: BLE001 - re-raised with context
        raise CheckpointError(
            f"checkpoint {str(path)!r} could not be read ({type(e).__name__}: {e}); it may be truncated "
            "or not a tclewm-rl checkpoint"
        ) from e
    if not isinstance(state, dict):
        raise CheckpointError(
            f"{str(path)!r} holds a {type(state).__name__}, not a tclewm-rl checkpoint (a dict with a "
            "'format' entry)"
        )
    if expect_format is not None and state.get("format") != expect_format:
        raise CheckpointError(
            f"{str(path)!r} is not a {expect_format!r} checkpoint (format={state.get('format')!r})"
        )
    return state


# ----------------------------------------------------------------------------------------------
# World model
# ----------------------------------------------------------------------------------------------
def build_world_model(
    model_cfg, action_mean: torch.Tensor, action_std: torch.Tensor, *, targets_only: bool = False
) -> TensorDictSequential:
    """Action standardiser → encoder → predictor, as one TensorDictSequential.

    ``wm["encoder"]`` and ``wm["predictor"]`` are the TensorDictModules of
    :func:`tclewm_rl.modules.make_world_model`; ``wm["action_norm"]`` z-scores ``"action"``. With
    ``targets_only`` (what training uses) the predictor predicts only the T-1 frames of a clip that
    have a target: run it on [B] tensordicts of [B, T] windows, as
    :class:`~tclewm_rl.losses.LeWMLoss` does. The weights are the same either way.
    """
    from tclewm_rl.modules import make_world_model
    from tclewm_rl.modules.action_norm import StackedActionStandardizer

    core = make_world_model(model_cfg, targets_only=targets_only)
    norm = TensorDictModule(
        StackedActionStandardizer(action_mean, action_std), in_keys=[keys.ACTION], out_keys=[keys.ACTION]
    )
    return TensorDictSequential(
        {"action_norm": norm, "encoder": core["encoder"], "predictor": core["predictor"]}
    )


def load_world_model(path: str | os.PathLike, *, device="cpu") -> tuple[TensorDictSequential, dict[str, Any]]:
    """Load a trained world model (eval mode) and its checkpoint metadata from ``checkpoint.pt``
    (or a run directory holding one)."""
    from tclewm_rl.modules.presets import WorldModelConfig

    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    state = load_checkpoint(path, map_location=device)
    if state.get("format") != WM_CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a world-model checkpoint (format={state.get('format')!r})")
    _check_fields(state, path, _WM_FIELDS, "world-model")
    with _malformed(path, "world-model"):
        mc = WorldModelConfig(**state["model_config"])
        stats = state["action_stats"]
        wm = build_world_model(mc, torch.tensor(stats["mean"]), torch.tensor(stats["std"]))
        wm.load_state_dict(state["world_model"])
    wm.to(device).eval()
    meta = {k: state[k] for k in ("step", "train_config", "model_config", "dataset", "action_stats")}
    return wm, meta


# what a checkpoint of each kind holds (checked before any of it is used: a weights-only file may
# still be malformed); the shapes of tclewm_rl.safe_io.check_shape
_WM_FIELDS = {"model_config": dict, "action_stats": {"mean": None, "std": None}, "world_model": dict,
              "step": int, "train_config": None, "dataset": None}  # fmt: skip
_BC_FIELDS = {"policy": {"kind": str, "hparams": dict, "encoder": dict, "head": dict, "normalizer": dict,
                         "env": None}, "step": int, "train_config": None}  # fmt: skip


def _check_fields(state: dict, path: Path, shape: dict, kind: str) -> None:
    try:
        check_shape(state, shape, f"{kind} checkpoint {str(path)!r}")
    except UnreadableFileError as e:
        raise CheckpointError(
            f"{e} (a damaged checkpoint, or one of another version: re-create it)"
        ) from None


@contextlib.contextmanager
def _malformed(path: Path, kind: str):
    """Turn what a malformed (but weights-only, so harmless) checkpoint raises while a model is rebuilt
    from it (an unknown config field, a missing entry, a tensor of the wrong shape) into a
    :class:`CheckpointError` naming the file."""
    try:
        yield
    except (KeyError, TypeError, AttributeError, IndexError, RuntimeError) as e:
        # (a ValueError is already a user error with its own message: a config value, a changed digest)
        raise CheckpointError(
            f"{kind} checkpoint {str(path)!r} is malformed ({type(e).__name__}: {e}); it is damaged or of "
            "another version of tclewm-rl: re-create it"
        ) from None


def _wm_checkpoint_file(path: str | os.PathLike) -> Path:
    return resolve_checkpoint(
        path, hint="train one with examples/train_wm.py or pass the right --wm-checkpoint"
    )


def state_digest(module: nn.Module) -> str:
    """SHA-256 of a module's state dict (names, shapes and bytes), e.g. of a random encoder."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.detach().cpu().reshape(-1).contiguous().view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def build_frozen_encoder(
    kind: str,
    wm_checkpoint: str | os.PathLike | None = None,
    *,
    encoder_config: dict | None = None,
    seed: int = 0,
    device="cpu",
):
    """The frozen multi-view encoder of a world-model checkpoint (``kind="wm"``) or a randomly
    initialised one of the same architecture (``kind="random"``: the architecture comes from
    ``wm_checkpoint`` or from ``encoder_config``; the weights from ``seed``).

    Returns:
        ``(encoder, info)``: a :class:`~tclewm_rl.modules.policy.ViewTokensAdapter` around the
        ``MultiViewEncoder`` (eval mode, ``requires_grad=False``) and a dict with ``kind``,
        ``checkpoint`` (resolved path, ``wm`` only), ``digest`` (SHA-256 of the checkpoint file for
        ``wm``, of the weights for ``random``), ``encoder_config`` and ``seed``.
    """
    from tclewm_rl.modules.factories import make_encoder
    from tclewm_rl.modules.policy import ViewTokensAdapter
    from tclewm_rl.modules.presets import EncoderConfig, WorldModelConfig

    if kind == "wm":
        if wm_checkpoint is None:
            raise ValueError("kind='wm' needs the world-model checkpoint")
        path = _wm_checkpoint_file(wm_checkpoint)
        wm, meta = load_world_model(path, device=device)
        net = wm["encoder"].module
        enc_cfg = WorldModelConfig(**meta["model_config"]).encoder
        info = {"checkpoint": str(path.resolve()), "digest": file_digest(path)}
    elif kind == "random":
        if encoder_config is not None:
            enc_cfg = EncoderConfig(**encoder_config)
        elif wm_checkpoint is not None:
            state = load_checkpoint(_wm_checkpoint_file(wm_checkpoint), expect_format=WM_CHECKPOINT_FORMAT)
            enc_cfg = WorldModelConfig(**state["model_config"]).encoder
        else:
            raise ValueError("kind='random' needs wm_checkpoint or encoder_config for the architecture")
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            net = make_encoder(enc_cfg)
        net.to(device)
        info = {"checkpoint": None, "digest": state_digest(net)}
    else:
        raise ValueError(f"{kind=} must be 'wm' or 'random'")
    net.requires_grad_(False)
    net.eval()
    info.update(kind=kind, encoder_config=dataclasses.asdict(enc_cfg), seed=seed)
    return ViewTokensAdapter(net, cameras=enc_cfg.views), info


# ----------------------------------------------------------------------------------------------
# BC policy
# ----------------------------------------------------------------------------------------------
def load_bc_policy(
    path: str | os.PathLike, *, device="cpu", encoder_checkpoint: str | os.PathLike | None = None
) -> tuple[TensorDictModuleBase, dict[str, Any]]:
    """Rebuild a trained BC policy for rollouts from ``checkpoint.pt`` (or a run directory).

    The returned module reads env observations (pixels through the frozen encoder, or proprio +
    privileged state for the oracle) and ``keys.TASK_ID`` and writes ``keys.ACTION_CHUNK``
    [*, H, 7]; wrap it in :class:`~tclewm_rl.modules.policy.ActionChunkExecutor` for an env. It has
    ``.horizon``.

    Args:
        path: the BC checkpoint.
        device: where the policy runs.
        encoder_checkpoint: override the world-model checkpoint path stored in the BC checkpoint
            (e.g. after moving files); its SHA-256 must still match.

    Returns:
        ``(policy, meta)`` with ``meta = {"kind", "env", "step", "encoder", "train_config"}``.

    Raises:
        FileNotFoundError: the BC checkpoint or the world-model checkpoint it needs is missing.
        ValueError: not a BC checkpoint, not a safe checkpoint (:class:`UnsafeCheckpointError`), or
            the encoder checkpoint changed since training.
    """

    p = Path(path)
    if p.is_dir():
        p = p / CHECKPOINT_NAME
    state = load_checkpoint(p, map_location=device)
    if state.get("format") != BC_CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{p} is not a BC policy checkpoint (format={state.get('format')!r}, expected "
            f"{BC_CHECKPOINT_FORMAT!r}); train one with examples/train_bc.py"
        )
    _check_fields(state, p, _BC_FIELDS, "BC policy")
    with _malformed(p, "BC policy"):
        return _rebuild_bc_policy(p, state, device, encoder_checkpoint)


def _rebuild_bc_policy(p: Path, state: dict, device, encoder_checkpoint) -> tuple[TensorDictModuleBase, dict]:
    from tclewm_rl.modules.dit_policy import DiTHeadConfig
    from tclewm_rl.modules.oracle import OracleStateHead, StateFeatures
    from tclewm_rl.modules.policy import ActionNormalizer, FlowMatchingPolicy, make_bc_policy_from_hparams

    rec = state["policy"]
    kind = rec["kind"]
    hp = rec["hparams"]
    enc = rec["encoder"]
    if kind == "oracle":
        cfg = DiTHeadConfig(**hp["head"])
        dims = enc["dims"]
        head = OracleStateHead(cfg, dims, torch.zeros(sum(dims)), torch.ones(sum(dims)))
        head.load_state_dict(rec["head"])
        core = FlowMatchingPolicy(
            head, ActionNormalizer(torch.zeros(cfg.action_dim), torch.ones(cfg.action_dim)),
            num_steps=hp["num_steps"], grid=hp["grid"], action_low=hp["action_low"],
            action_high=hp["action_high"],
        )  # fmt: skip
        core.normalizer.load_state_dict(rec["normalizer"])
        policy = TensorDictSequential(StateFeatures([tuple(k) for k in enc["state_keys"]]), core)
        policy.horizon = core.horizon
    else:
        if kind == "random":
            # the weights come from the seed; the digest proves they are the ones trained on
            encoder, info = build_frozen_encoder(
                "random", encoder_config=enc["encoder_config"], seed=enc.get("seed", 0), device=device
            )
        else:
            ckpt = Path(encoder_checkpoint) if encoder_checkpoint else Path(enc["checkpoint"])
            if not (ckpt.is_file() or (ckpt / CHECKPOINT_NAME).is_file()):
                raise FileNotFoundError(
                    f"the policy {p} reads the frozen encoder of the world-model checkpoint {str(ckpt)!r}, "
                    "which does not exist; restore it or pass its new location (--encoder-checkpoint)"
                )
            encoder, info = build_frozen_encoder("wm", ckpt, device=device)
        if info["digest"] != enc["digest"]:
            what = "world-model checkpoint " + str(info["checkpoint"]) if kind == "wm" else "random encoder"
            raise ValueError(
                f"the {what} changed since the policy was trained (SHA-256 {info['digest'][:12]} != "
                f"{enc['digest'][:12]}); the policy only works with the encoder it was trained on"
            )
        hp = {**hp, "cameras": list(info["encoder_config"]["views"])}
        if rec.get("head_kind") == "mlp":  # CortexBench's MLP head (trainers/bc_mlp.py)
            from tclewm_rl.modules.mlp_policy import mlp_rollout_policy

            policy = mlp_rollout_policy(hp, rec, encoder=encoder)
        else:
            policy = make_bc_policy_from_hparams(hp, encoder=encoder)
            policy.head.load_state_dict(rec["head"])
            policy.normalizer.load_state_dict(rec["normalizer"])
    policy.to(device).eval()
    meta = {
        "kind": kind,
        "env": rec["env"],
        "step": state["step"],
        "encoder": enc,
        "train_config": state["train_config"],
        "checkpoint": str(p),
    }
    return policy, meta
