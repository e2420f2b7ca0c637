"""Our LIBERO-shaped suites (spatial, object, goal, long; dev suite smoke) as one :class:`Benchmark`.

``TableTopBenchmark(suite)`` is what ``get_benchmark("spatial")`` returns: its spec holds the facts the
rest of the pipeline used to read from :mod:`tclewm_rl.keys` and the simulator directly (two cameras,
7-D end-effector-delta actions with the gripper at index 6, five proprio keys, 20 Hz control, frame
skip 4, 50 stored evaluation init states per task, only successful demonstrations kept, success
terminating the episode). Everything that needs our simulator's internals (the expert, the evaluation
layout guard, the goal protocol's scene) stays here, inside ``envs/``.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from tensordict import TensorDictBase

from tclewm_rl import keys
from tclewm_rl.envs import registry
from tclewm_rl.envs.benchmark import Benchmark, BenchmarkSpec, bind_env

logger = logging.getLogger(__name__)

# one control step = CONTROL_SUBSTEPS physics steps of PHYSICS_TIMESTEP (scene.py): 10 x 5 ms = 20 Hz
_FRAME_SKIP = 4  # the paper's k (TrainWMConfig.frame_skip's default)
_GRIPPER_INDEX = 6  # action = dpos(3), daxis-angle(3), gripper (-1 open / +1 close)


def _control_hz() -> float:
    from tclewm_rl.envs import scene

    return round(1.0 / (scene.PHYSICS_TIMESTEP * scene.CONTROL_SUBSTEPS), 6)


class TableTopBenchmark(Benchmark):
    """One of our suites (``"spatial"``, ``"object"``, ``"goal"``, ``"long"``, ``"smoke"``).

    Examples:
        >>> from tclewm_rl.envs import get_benchmark
        >>> bench = get_benchmark("spatial")
        >>> bench.spec.action_dim, bench.spec.cameras, bench.spec.gripper_index, bench.spec.n_init_states
        (7, ('agentview', 'wrist'), 6, 50)
    """

    def __init__(self, suite: str):
        from tclewm_rl.envs.core import SUPPORTED_IMAGE_SIZES
        from tclewm_rl.envs.init_states import N_INIT_STATES

        if suite not in registry.SUITES + registry.EXTRA_SUITES:
            raise registry.UnknownNameError(
                f"unknown suite {suite!r}; valid suites: {list(registry.SUITES)} "
                f"(and dev: {list(registry.EXTRA_SUITES)})"
            )
        self.suite = suite
        self.spec = BenchmarkSpec(
            name=suite,
            cameras=keys.CAMERAS,
            action_dim=keys.ACTION_DIM,
            proprio_keys=keys.PROPRIO_KEYS,
            control_hz=_control_hz(),
            frame_skip=_FRAME_SKIP,
            n_init_states=N_INIT_STATES,
            gripper_index=_GRIPPER_INDEX,
            keep_failed_demos=False,
            terminate_on_success=True,
            privileged=True,
            image_sizes=tuple(SUPPORTED_IMAGE_SIZES),
        )

    def __repr__(self) -> str:
        return f"TableTopBenchmark({self.suite!r})"

    def __reduce__(self):  # workers rebuild it by name (cheap, and no module state is pickled)
        return (TableTopBenchmark, (self.suite,))

    # ------------------------------------------------------------------ the interface
    def list_tasks(self) -> list[str]:
        return registry.list_tasks(self.suite)

    def task_id(self, task: str) -> int:
        return registry.task_id(self.suite, task)

    def episode_length(self, task: str) -> int:
        return int(registry.get_task(self.suite, task).max_steps)

    def make_env(self, task: str, *, image_size: int = 64, seed: int | None = None, **kwargs):
        from tclewm_rl.envs.torchrl_env import make_env

        return bind_env(make_env(self.suite, task, image_size=image_size, seed=seed, **kwargs), self, task)

    def make_expert(self, env, *, seed: int | None = None):
        from tclewm_rl.envs.experts import make_expert_module

        base = _table_top_env(env)
        return make_expert_module(base.task, base.privileged_keys, seed=seed)

    # ------------------------------------------------------------------ optional parts
    def has_lift_stage(self, task: str) -> bool:
        return bool(registry.get_task(self.suite, task).has_lift_stage)

    def task_language(self, task: str) -> str:
        return registry.get_task(self.suite, task).language

    def eval_start_guard(self, task: str):
        return EvalLayoutGuard(self.suite, task)

    def scene(self, env) -> dict[str, Any]:
        """EE position, movable objects' positions, fixture joints as fractions of their range, and
        whether the gripper is commanded closed (the goal protocol's success test compares these)."""
        from tclewm_rl.envs.robot import FINGER_RANGE

        base = _table_top_env(env)
        sim = base.sim
        obs = sim.observe()
        priv = obs["privileged"]
        movable = [o.name for o in base.task.objects if not o.fixed]
        joints = {}
        for name, value in priv.items():
            if name.endswith("_pose"):
                continue
            lo, hi = sim.joint_range(name)
            joints[name] = (float(value[0]) - lo) / (hi - lo)
        return {
            "ee_pos": np.asarray(obs["ee_pos"], dtype=np.float64),
            "objects": {n: np.asarray(priv[f"{n}_pose"][:3], dtype=np.float64) for n in movable},
            "joints": joints,
            "gripper_closed": bool(sim.controller.finger_target < FINGER_RANGE[1] / 2),
        }


def _table_top_env(env):
    """The ``TableTopEnv`` inside ``env`` (itself, or under ``TransformedEnv`` layers)."""
    from tclewm_rl.envs.torchrl_env import _base_env

    return _base_env(env)


class EvalLayoutGuard:
    """Tells whether an episode starts at one of ``suite/task``'s fixed evaluation init states.

    The initial layout (every object's position in the episode's first privileged observation) is
    compared with the settled layouts of the evaluation states
    (:func:`~tclewm_rl.envs.init_states.eval_layouts`), within ``tol`` metres per coordinate. A task
    without stored evaluation states has nothing to collide with (a warning says so).

    Examples:
        >>> from tclewm_rl.envs import make_env
        >>> guard = EvalLayoutGuard("smoke", "pick_place_bowl")
        >>> env = make_env("smoke", "pick_place_bowl", cameras=(), seed=0)
        >>> guard.match(env.reset(init_state_index=7)), guard.match(env.reset())
        (7, None)
    """

    def __init__(self, suite: str, task: str, tol: float | None = None):
        from tclewm_rl.envs import registry
        from tclewm_rl.envs.init_states import LAYOUT_TOL, eval_layouts

        self.task = f"{suite}/{task}"
        self.objects = [o.name for o in registry.get_task(suite, task).objects]
        self.tol = LAYOUT_TOL if tol is None else float(tol)
        try:
            self.layouts = eval_layouts(suite, task)
        except FileNotFoundError as e:
            logger.warning("%s; demonstrations of %s are not checked against evaluation states", e, self.task)
            self.layouts = None

    def match(self, episode: TensorDictBase) -> int | None:
        """The evaluation init state ``episode`` (a trajectory [T] or one observation []) starts at."""
        from tclewm_rl.envs.init_states import matching_init_state, object_positions

        if self.layouts is None:
            return None
        first = episode[0] if episode.batch_dims else episode
        priv = first.get(keys.PRIVILEGED, None)
        if priv is None:
            raise KeyError(
                f"the episode of {self.task} has no {keys.PRIVILEGED!r} observations, so its initial layout "
                "cannot be checked against the evaluation init states; collect with privileged state"
            )
        pos = object_positions({k: priv.get(k).cpu().numpy() for k in priv.keys()}, self.objects)
        return matching_init_state(pos, self.layouts, self.tol)
