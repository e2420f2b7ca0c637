"""Meta-World v3 (Farama-Foundation/Metaworld 3.1.1) as a tclewm_rl benchmark: ``--suite metaworld``.

Tasks are Meta-World's own v3 names (all 50 of MT50, e.g. ``drawer-open-v3``); the envs follow the
contract of :mod:`tclewm_rl.envs.benchmark` (:mod:`.env`); the expert is Meta-World's scripted policy
for the task (:mod:`.expert`); building an env applies the one mend Meta-World needs on our MuJoCo 4
(:mod:`.mend`). Installed by ``TCLEWM_EXTRAS=...,metaworld bash scripts/setup.sh`` (docs/metaworld.md).

Protocol facts, following CortexBench (facebookresearch/eai-vc, ``cortexbench/mujoco_vc``, the VC-1
paper's Meta-World benchmark) where it fixes them: 4-D actions in [-1, 1] (hand dx, dy, dz, gripper:
index 3), 500-step episodes, success read at the last step (so an episode does not end on success),
proprioception = the first 4 values of Meta-World's observation, the camera ``top_cap2`` (rebuilt
here from its definition in the fork CortexBench pins; Farama's ``corner4`` and Meta-World's other
cameras are there too: ``MetaWorldBenchmark(camera="corner4")``). Why ``top_cap2``: the reason to run
Meta-World here is to sit beside CortexBench's published encoders, and their figures are of that view
(a camera across the table, looking down at the robot at 63 degrees); ``corner4`` is what Farama's v3
and MoDem/TD-MPC2 (as corner2 moved) use, a different view, and a policy's success depends on it.

Control: Meta-World steps 5 physics steps of 2.5 ms per action, 80 Hz. The world model's default
frame skip is 4 (20 Hz between the frames it sees, as on our own suites, where one control step is
50 ms); BC acts at every step, as CortexBench's policy does.
"""

from __future__ import annotations

import functools

from tclewm_rl.envs.benchmark import Benchmark, BenchmarkError, BenchmarkSpec
from tclewm_rl.errors import UnknownNameError

# Not importing metaworld here: tclewm_rl.envs.benchmark resolves this module lazily and a missing
# install must surface as the BenchmarkError below, with the command that installs it.
INSTALL_HINT = (
    "Meta-World is not installed; install it with `TCLEWM_EXTRAS=dev,metaworld bash scripts/setup.sh` "
    "(docs/metaworld.md: it goes in without its mujoco==3.3.0 pin)"
)
# The five tasks of CortexBench's Meta-World benchmark.
CORTEXBENCH_TASKS = (
    "assembly-v3",
    "bin-picking-v3",
    "button-press-topdown-v3",
    "drawer-open-v3",
    "hammer-v3",
)
CORTEXBENCH_IMAGE_SIZE = 256  # cortexbench/mujoco_vc Metaworld_BC_config.yaml: image_width/height 256


def _require_metaworld():
    try:
        import metaworld  # noqa: F401
    except ModuleNotFoundError as e:
        if e.name != "metaworld":
            raise
        raise BenchmarkError(INSTALL_HINT) from None


@functools.cache
def all_tasks() -> tuple[str, ...]:
    """Meta-World's v3 task names (MT50), in Meta-World's own order."""
    _require_metaworld()
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return tuple(ALL_V3_ENVIRONMENTS)


class MetaWorldBenchmark(Benchmark):
    """Meta-World v3 behind the benchmark interface (module docstring for the protocol).

    Args:
        camera: the one camera rendered (:data:`.env.CAMERAS`; default CortexBench's ``top_cap2``).

    Examples:
        >>> bench = MetaWorldBenchmark()
        >>> bench.spec.action_dim, bench.spec.gripper_index, bench.spec.cameras
        (4, 3, ('top_cap2',))
        >>> bench.task_id("drawer-open-v3") == bench.list_tasks().index("drawer-open-v3")
        True
    """

    def __init__(self, camera: str | None = None):
        from tclewm_rl.envs.metaworld import env as mw_env

        camera = camera or mw_env.DEFAULT_CAMERA
        if camera not in mw_env.CAMERAS:
            valid = list(mw_env.CAMERAS)
            raise UnknownNameError(f"unknown Meta-World camera {camera!r}; valid cameras: {valid}")
        self.spec = BenchmarkSpec(
            name="metaworld",
            cameras=(camera,),
            action_dim=mw_env.ACTION_DIM,
            proprio_keys=mw_env.PROPRIO_KEYS,
            control_hz=80.0,
            frame_skip=4,
            n_init_states=mw_env.N_INIT_STATES,
            gripper_index=mw_env.GRIPPER_INDEX,
            keep_failed_demos=False,
            terminate_on_success=False,
            privileged=True,
            image_sizes=None,
        )

    def list_tasks(self) -> list[str]:
        return list(all_tasks())

    def episode_length(self, task: str) -> int:
        from tclewm_rl.envs.metaworld.env import EPISODE_LENGTH

        self.task_id(task)
        return EPISODE_LENGTH

    def make_env(self, task: str, *, image_size: int = 64, seed: int | None = None, **kwargs):
        """``task`` as a :class:`~.env.MetaWorldEnv` (``kwargs``: its other arguments).

        Examples:
            >>> env = MetaWorldBenchmark().make_env("drawer-open-v3", seed=0)
            >>> env.reset(init_state_index=0)["pixels", "top_cap2"].shape
            torch.Size([3, 64, 64])
        """
        from tclewm_rl.envs.metaworld.env import MetaWorldEnv

        task_id = self.task_id(task)
        kwargs.setdefault("cameras", self.spec.cameras)
        kwargs.setdefault("terminate_on_success", self.spec.terminate_on_success)
        return MetaWorldEnv(task, task_id=task_id, image_size=image_size, seed=seed, **kwargs)

    def make_expert(self, env, *, seed: int | None = None):
        """Meta-World's scripted policy for ``env``'s task (deterministic: ``seed`` is not used)."""
        from tclewm_rl.envs.metaworld.env import MetaWorldEnv
        from tclewm_rl.envs.metaworld.expert import make_scripted_expert

        seen = env
        while not isinstance(seen, MetaWorldEnv):
            nxt = getattr(seen, "base_env", None)
            if nxt is None or nxt is seen:
                raise TypeError(
                    f"the Meta-World expert needs a MetaWorldEnv (or a TransformedEnv around one), got "
                    f"{type(env).__name__}; for ParallelEnv/SerialEnv of one task pass one single env of "
                    "that task: the expert is batched"
                )
            seen = nxt
        return make_scripted_expert(seen.task)
