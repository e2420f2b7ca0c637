import dataclasses
import os
from typing import Literal

import pytest
import torch

from tclewm_rl.cli import UsageError
from tclewm_rl.trainers.common import (
    config_from_args,
    config_parser,
    load_checkpoint,
    resolve_precision,
    rng_state,
    save_checkpoint,
    set_rng_state,
    warmup_cosine,
)


@dataclasses.dataclass(frozen=True)
class _Cfg:
    steps: int = dataclasses.field(default=10, metadata={"help": "training steps"})
    method: Literal["raw", "tc"] = dataclasses.field(default="tc", metadata={"help": "SIGReg target"})
    lr: float = 1e-3
    amp: bool = False
    windows: tuple[int, ...] = (4,)

    def __post_init__(self):
        if self.steps < 1:
            raise ValueError(f"{self.steps=} must be >= 1")


def test_config_cli_overrides_only_given_options():
    p = config_parser(_Cfg)
    cfg = config_from_args(_Cfg(lr=0.5), p.parse_args(["--steps", "3", "--amp", "--windows", "2", "8"]))
    assert cfg == _Cfg(steps=3, lr=0.5, amp=True, windows=(2, 8))


def test_config_cli_rejects_unknown_and_bad_values(capsys):
    p = config_parser(_Cfg)
    with pytest.raises(UsageError, match="unrecognized arguments: --stpes 3"):
        p.parse_args(["--stpes", "3"])
    with pytest.raises(UsageError, match="invalid choice: 'both'"):
        p.parse_args(["--method", "both"])
    with pytest.raises(ValueError, match="steps"):
        config_from_args(_Cfg(), p.parse_args(["--steps", "0"]))


def test_help_shows_field_docs():
    assert "SIGReg target" in config_parser(_Cfg).format_help()


def test_warmup_cosine_shape():
    f = warmup_cosine(1000, 0.01)
    vals = [f(s) for s in range(1000)]
    assert vals[0] == pytest.approx(0.1)
    assert max(vals) == pytest.approx(1.0)
    assert all(a >= b for a, b in zip(vals[10:], vals[11:]))  # monotone decay after warm-up


def test_checkpoint_atomic_and_roundtrip(tmp_path):
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, {"w": torch.arange(3), "rng": rng_state()})
    assert sorted(os.listdir(tmp_path)) == ["ckpt.pt"]  # no temp files left behind
    state = load_checkpoint(path)
    assert torch.equal(state["w"], torch.arange(3))
    a = torch.rand(3)
    set_rng_state(state["rng"])
    set_rng_state(state["rng"])
    b = torch.rand(3)
    set_rng_state(state["rng"])
    assert torch.equal(torch.rand(3), b)
    del a


def test_checkpoint_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="could not be read"):
        load_checkpoint(bad)


def test_precision_validation():
    with pytest.raises(ValueError, match="precision"):
        resolve_precision("fp16", torch.device("cpu"))
    assert resolve_precision("auto", torch.device("cpu")) in ("fp32", "bf16")


def test_save_if_finite_keeps_the_last_good_checkpoint(tmp_path):
    from tclewm_rl.trainers.common import NonFiniteLossError, save_if_finite

    net, path = torch.nn.Linear(2, 1), tmp_path / "checkpoint.pt"
    save_if_finite(path, net, 3, {"w": net.weight.detach().clone(), "step": 3})
    with torch.no_grad():
        net.bias.fill_(float("nan"))
    with pytest.raises(NonFiniteLossError, match="bias is not finite at step 4"):
        save_if_finite(path, net, 4, {"w": net.weight.detach().clone(), "step": 4})
    assert load_checkpoint(path)["step"] == 3
