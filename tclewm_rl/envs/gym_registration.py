"""gymnasium interface for users outside TorchRL.

``register_envs()`` registers every task as ``"tclewm/<suite>-<task>-v0"`` (idempotent; called on
import of this module)::

    import gymnasium as gym
    import tclewm_rl.envs.gym_registration  # noqa: F401  (registers the ids)
    env = gym.make("tclewm/spatial-pick_block_next_to_can-v0", image_size=64)
    obs, info = env.reset(seed=0)

Observations are a flat ``Dict``: ``agentview``/``wrist`` uint8 ``[H, W, 3]`` (gymnasium's image
convention), ``ee_pos``, ``ee_quat``, ``gripper_qpos``, ``joint_pos``, ``joint_vel`` (float32);
``info`` holds ``success``, ``grasped``, ``privileged`` and ``task_id``. ``terminated`` = success,
``truncated`` = the task's ``max_steps``; reward 1.0 on success. ``reset(options={"init_state_index": i})``
starts from the fixed evaluation state ``i``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from tclewm_rl import keys
from tclewm_rl.envs import registry
from tclewm_rl.envs.core import TableTopSim

_PROPRIO = ("ee_pos", "ee_quat", "gripper_qpos", "joint_pos", "joint_vel")


class TableTopGymEnv(gym.Env):
    """A task as a gymnasium env (see the module docstring).

    Examples:
        >>> env = TableTopGymEnv("smoke", "pick_place_bowl", cameras=())
        >>> obs, info = env.reset(seed=0)
        >>> obs["ee_pos"].shape, info["success"]
        ((3,), False)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self, suite: str, task: str, *, image_size: int = 64, cameras=keys.CAMERAS, render_mode=None
    ):
        self.spec_task = registry.get_task(suite, task)
        self.task_id = registry.task_id(suite, task)
        self.sim = TableTopSim(self.spec_task, image_size=image_size, cameras=tuple(cameras))
        self.render_mode = render_mode
        s = image_size
        obs = {c: spaces.Box(0, 255, (s, s, 3), np.uint8) for c in cameras}
        dims = {"ee_pos": 3, "ee_quat": 4, "gripper_qpos": 2, "joint_pos": 6, "joint_vel": 6}
        obs.update({k: spaces.Box(-np.inf, np.inf, (d,), np.float32) for k, d in dims.items()})
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Box(-1.0, 1.0, (keys.ACTION_DIM,), np.float32)
        self._rng = np.random.default_rng()
        self._states = None
        self._last_frames: dict[str, np.ndarray] = {}

    def _obs(self, raw):
        out = {k: np.asarray(raw[k], dtype=np.float32) for k in _PROPRIO}
        self._last_frames = {c: img.transpose(1, 2, 0) for c, img in self.sim.render().items()}
        out.update(self._last_frames)
        info = {"success": raw["success"], "grasped": raw["grasped"], "privileged": raw["privileged"],
                "task_id": self.task_id}  # fmt: skip
        return out, info

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        index = (options or {}).get("init_state_index")
        if index is not None:
            if self._states is None:
                from tclewm_rl.envs.init_states import load_init_states

                self._states = load_init_states(self.spec_task.suite, self.spec_task.name)
            self.sim.reset(state=self._states[int(index)])
        else:
            self.sim.reset(rng=self._rng)
        return self._obs(self.sim.observe())

    def step(self, action):
        raw = self.sim.step(np.asarray(action, dtype=np.float64))
        obs, info = self._obs(raw)
        terminated = bool(raw["success"])
        truncated = self.sim.steps >= self.spec_task.max_steps and not terminated
        return obs, float(terminated), terminated, truncated, info

    def render(self):
        return self._last_frames.get(keys.AGENTVIEW)

    def close(self):
        self.sim.close()


def env_id(suite: str, task: str) -> str:
    return f"tclewm/{suite}-{task}-v0"


def register_envs() -> list[str]:
    """Register every task of every available suite with gymnasium; returns the ids."""
    ids = []
    for suite in registry.SUITES + registry.EXTRA_SUITES:
        for task in registry.list_tasks(suite):
            i = env_id(suite, task)
            if i not in gym.registry:
                gym.register(
                    id=i,
                    entry_point="tclewm_rl.envs.gym_registration:TableTopGymEnv",
                    kwargs={"suite": suite, "task": task},
                    max_episode_steps=None,
                )
            ids.append(i)
    return ids


register_envs()
