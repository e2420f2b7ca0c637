"""Fixed, versioned evaluation initial states (LIBERO's ``init_files``, for this benchmark).

For every task, ``N_INIT_STATES = 50`` states are drawn once from the task's own layout with a seed
derived from ``"<suite>/<task>/v<INIT_STATES_VERSION>"`` and stored in the package as
``tclewm_rl/envs/init_state_files/<suite>/<task>.npz`` (arrays ``qpos [50, nq]``, ``mocap_pos``,
``mocap_quat`` plus metadata ``version``, ``suite``, ``task``, ``objects``). Resetting to such a state is
exact: :meth:`~tclewm_rl.envs.core.TableTopSim.reset` applies it and settles deterministically.

Regenerate (only when a task's scene changes; bump ``INIT_STATES_VERSION`` then)::

    python -m tclewm_rl.envs.init_states                  # every registered task, missing files only
    python -m tclewm_rl.envs.init_states --suite spatial --force
"""

from __future__ import annotations

import argparse
import logging
import zlib
from pathlib import Path

import numpy as np

from tclewm_rl.envs import registry
from tclewm_rl.envs.core import SimState, TableTopSim

logger = logging.getLogger(__name__)

INIT_STATES_VERSION = 1
N_INIT_STATES = 50
INIT_STATES_DIR = Path(__file__).parent / "init_state_files"


def init_state_path(suite: str, task: str, root: Path | None = None) -> Path:
    return (root or INIT_STATES_DIR) / suite / f"{task}.npz"


def init_state_seed(suite: str, task: str, version: int = INIT_STATES_VERSION) -> int:
    """Deterministic seed of a task's evaluation states (stable across Python processes)."""
    return zlib.crc32(f"{suite}/{task}/v{version}".encode())


def generate_init_states(suite: str, task: str, n: int = N_INIT_STATES) -> dict[str, np.ndarray]:
    """Draw ``n`` initial states for ``suite/task`` (arrays ready for ``np.savez``)."""
    spec = registry.get_task(suite, task)
    sim = TableTopSim(spec, cameras=())
    rng = np.random.default_rng(init_state_seed(suite, task))
    states = [sim.sample_state(rng) for _ in range(n)]
    return {
        "qpos": np.stack([s.qpos for s in states]),
        "mocap_pos": np.stack([s.mocap_pos for s in states]),
        "mocap_quat": np.stack([s.mocap_quat for s in states]),
        "version": np.array(INIT_STATES_VERSION),
        "suite": np.array(suite),
        "task": np.array(task),
        "objects": np.array([o.name for o in spec.objects]),
    }


def save_init_states(suite: str, task: str, *, root: Path | None = None, force: bool = False) -> Path:
    path = init_state_path(suite, task, root)
    if path.exists() and not force:
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **generate_init_states(suite, task))
    logger.info("wrote %s", path)
    return path


def load_init_states(suite: str, task: str, *, root: Path | None = None) -> list[SimState]:
    """The task's evaluation states; raises with the regeneration command if missing or stale."""
    path = init_state_path(suite, task, root)
    if not path.exists():
        raise FileNotFoundError(
            f"no evaluation init states for {suite}/{task} at {path}; generate them with "
            f"`python -m tclewm_rl.envs.init_states --suite {suite} --task {task}`"
        )
    with np.load(path) as f:
        version = int(f["version"])
        objects = [str(o) for o in f["objects"]]
        arrays = (f["qpos"], f["mocap_pos"], f["mocap_quat"])
    spec = registry.get_task(suite, task)
    if version != INIT_STATES_VERSION or objects != [o.name for o in spec.objects]:
        raise ValueError(
            f"init states {path} are stale (version {version}, objects {objects}) for the current task "
            f"(version {INIT_STATES_VERSION}, objects {[o.name for o in spec.objects]}); regenerate with "
            f"`python -m tclewm_rl.envs.init_states --suite {suite} --task {task} --force`"
        )
    return [SimState(q.copy(), mp.copy(), mq.copy()) for q, mp, mq in zip(*arrays)]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suite", action="append", help="suite(s) to generate (default: all + smoke)")
    parser.add_argument("--task", action="append", help="task name(s) within the suite(s)")
    parser.add_argument("--force", action="store_true", help="overwrite existing files")
    parser.add_argument("--root", type=Path, default=None, help="output root (default: the package)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    suites = args.suite or list(registry.SUITES + registry.EXTRA_SUITES)
    for suite in suites:
        for task in registry.list_tasks(suite):
            if args.task and task not in args.task:
                continue
            save_init_states(suite, task, root=args.root, force=args.force)


if __name__ == "__main__":
    main()
