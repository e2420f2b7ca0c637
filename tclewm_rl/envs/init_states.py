"""Fixed, versioned evaluation initial states (LIBERO's ``init_files``, for this benchmark).

For every task, ``N_INIT_STATES = 50`` states are drawn once from the task's own layout with a seed
derived from ``"<suite>/<task>/v<INIT_STATES_VERSION>"`` and stored in the package as
``tclewm_rl/envs/init_state_files/<suite>/<task>.npz`` (arrays ``qpos [50, nq]``, ``mocap_pos``,
``mocap_quat`` plus metadata ``version``, ``suite``, ``task``, ``objects``). Resetting to such a state is
exact: :meth:`~tclewm_rl.envs.core.TableTopSim.reset` applies it and settles deterministically.

Demonstrations must never start where an evaluation starts: :func:`eval_layouts` gives the settled
object positions of every evaluation state and :func:`matching_init_state` says whether a layout
coincides with one of them (every object within ``LAYOUT_TOL``); demonstration collection skips such
episodes (:class:`tclewm_rl.envs.tabletop.EvalLayoutGuard`).

Regenerate (only when a task's scene changes; bump ``INIT_STATES_VERSION`` then)::

    python -m tclewm_rl.envs.init_states                  # every registered task, missing files only
    python -m tclewm_rl.envs.init_states --suite spatial --force
"""

from __future__ import annotations

import argparse
import logging
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from tclewm_rl.envs import registry
from tclewm_rl.envs.core import SimState, TableTopSim
from tclewm_rl.safe_io import load_npz

logger = logging.getLogger(__name__)

INIT_STATES_VERSION = 1
N_INIT_STATES = 50
INIT_STATES_DIR = Path(__file__).parent / "init_state_files"
# Two layouts coincide when every object's settled position agrees within this [m]. Layouts are drawn
# from continuous regions several cm wide, so an independent draw comes this close to a stored state
# with negligible probability; a hit means the same generator stream (e.g. a collection seed equal to
# the evaluation seed) or a copy of the state.
LAYOUT_TOL = 0.005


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
    f = load_npz(path)  # allow_pickle=False: an object array is refused, never unpickled
    missing = sorted({"version", "objects", "qpos", "mocap_pos", "mocap_quat"} - set(f))
    if missing:
        raise ValueError(
            f"init states {path} lack the arrays {missing}; regenerate them with "
            f"`python -m tclewm_rl.envs.init_states --suite {suite} --task {task} --force`"
        )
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


def object_positions(privileged: Mapping[str, np.ndarray], objects: Sequence[str]) -> np.ndarray:
    """Positions [n_objects, 3] of ``objects`` from privileged observations ``{"<object>_pose": [7]}``
    (position + quaternion, as :meth:`~tclewm_rl.envs.core.TableTopSim.privileged` writes them)."""
    missing = [o for o in objects if f"{o}_pose" not in privileged]
    if missing:
        raise KeyError(
            f"privileged state lacks the poses of {missing} (have {sorted(privileged)}); the layout check "
            "needs every object's '<object>_pose'"
        )
    return np.stack([np.asarray(privileged[f"{o}_pose"], dtype=np.float64).reshape(-1)[:3] for o in objects])


def eval_layouts(suite: str, task: str, *, root: Path | None = None) -> np.ndarray:
    """Settled positions [n_states, n_objects, 3] of the task's objects (``TaskSpec.objects`` order)
    after a reset to each evaluation init state: what the first observation of such an episode shows.

    Examples:
        >>> eval_layouts("smoke", "pick_place_bowl").shape  # 50 states x (red_block, bowl) x xyz
        (50, 2, 3)
    """
    spec = registry.get_task(suite, task)
    states = load_init_states(suite, task, root=root)
    sim = TableTopSim(spec, cameras=())
    names = [o.name for o in spec.objects]
    try:
        out = []
        for state in states:
            sim.reset(state=state)
            out.append(object_positions(sim.privileged(), names))
    finally:
        sim.close()
    return np.stack(out)


def matching_init_state(positions: np.ndarray, layouts: np.ndarray, tol: float = LAYOUT_TOL) -> int | None:
    """Index of the evaluation layout in ``layouts`` [n_states, n_objects, 3] that ``positions``
    [n_objects, 3] coincides with (every coordinate within ``tol``), or ``None``.

    Examples:
        >>> layouts = np.zeros((3, 2, 3)); layouts[1] += 0.1
        >>> matching_init_state(layouts[1] + 0.001, layouts), matching_init_state(layouts[1] + 0.05, layouts)
        (1, None)
    """
    positions = np.asarray(positions, dtype=np.float64)
    if layouts.ndim != 3 or positions.shape != layouts.shape[1:]:
        raise ValueError(
            f"positions {positions.shape} must be [n_objects, 3] matching layouts {layouts.shape}"
        )
    dist = np.abs(layouts - positions).max(axis=(1, 2))  # [n_states]
    i = int(dist.argmin())
    return i if dist[i] <= tol else None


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
