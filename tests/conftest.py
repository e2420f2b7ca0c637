"""Fixtures shared by test folders: a tiny moving-square dataset in the real on-disk format, and the
config-dict -> CLI-argv translation of the example scripts' tests."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from tclewm_rl import keys


def _square_episode(n: int, size: int, task: int, gen: torch.Generator, bad_action: bool = False):
    # A moving bright square: frames change with the actions, like a real episode would.
    px = torch.zeros(n, 3, size, size, dtype=torch.uint8)
    pos = torch.randint(0, size - 8, (2,), generator=gen)
    act = torch.rand(n, 7, generator=gen) * 2 - 1
    for t in range(n):
        pos = (pos + (act[t, :2] * 2).round().long()).clamp(0, size - 8)
        px[t, :, pos[0] : pos[0] + 8, pos[1] : pos[1] + 8] = 255
    if bad_action:
        act[3, 0] = math.inf
    return TensorDict(
        {
            keys.ACTION: act,
            keys.TASK_ID: torch.full((n,), task, dtype=torch.long),
            keys.PIXELS_AGENTVIEW: px,
            keys.PIXELS_WRIST: px.flip(-1),
            keys.EE_POS: torch.rand(n, 3, generator=gen),
            (keys.NEXT, keys.DONE): torch.arange(n).eq(n - 1).unsqueeze(-1),
        },
        [n],
    )


def _make_square_dataset(
    path: Path,
    *,
    episodes: int = 10,
    length: int = 40,
    size: int = 64,
    info: dict | None = None,
    bad: bool = False,
) -> Path:
    from tclewm_rl.data import DemoDataset

    gen = torch.Generator().manual_seed(0)
    info = {"suite": "synthetic"} if info is None else info
    ds = DemoDataset.create(path, capacity=episodes * length, info=info, val_fraction=0.2)
    ds.append_episodes(
        [_square_episode(length, size, i % 2, gen, bad_action=bad and i == 0) for i in range(episodes)]
    )
    return path


@pytest.fixture(scope="session")
def make_square_dataset():
    """``make_square_dataset(path, *, episodes=10, length=40, size=64, info=None, bad=False) -> path``:
    ``episodes`` episodes of ``length`` frames (tasks alternate 0, 1), a bright 8-px square moved by
    random actions in both views (wrist = agentview mirrored), written as a ``DemoDataset`` (20 % val)
    with manifest ``info`` (default ``{"suite": "synthetic"}``). Seeded: the same call, the same data.
    ``bad=True`` puts an ``inf`` into the first episode's actions."""
    return _make_square_dataset


def _cli_args(cfg: dict, out: Path) -> list[str]:
    args = ["--out", str(out)]
    for k, v in cfg.items():
        flag = "--" + k.replace("_", "-")
        if isinstance(v, bool):
            args.append(flag if v else "--no-" + k.replace("_", "-"))
        elif isinstance(v, list):
            args += [flag, *map(str, v)]
        else:
            args += [flag, str(v)]
    return args


@pytest.fixture(scope="session")
def cli_args():
    """``cli_args(cfg, out) -> list[str]``: a config dict as an example script's argv, ``--out out``
    first; ``a_b=x`` -> ``--a-b x``, a list -> ``--a-b x y``, a bool -> ``--a-b`` / ``--no-a-b``."""
    return _cli_args
