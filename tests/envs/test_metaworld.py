"""Meta-World v3 behind the benchmark interface: spec and keys, the MuJoCo 4 weld mend, the scripted
experts' success, fixed evaluation init states, and frames compared with Meta-World's own renderer."""

from __future__ import annotations

import numpy as np
import pytest
import torch

metaworld = pytest.importorskip("metaworld", reason="an optional extra: TCLEWM_EXTRAS=...,metaworld")

import mujoco  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from tclewm_rl import keys  # noqa: E402
from tclewm_rl.envs.benchmark import get_benchmark  # noqa: E402
from tclewm_rl.envs.metaworld import CORTEXBENCH_TASKS, MetaWorldBenchmark  # noqa: E402
from tclewm_rl.envs.metaworld import env as mw_env  # noqa: E402
from tclewm_rl.envs.metaworld.mend import MetaWorldMendError, mended_class, weld_row  # noqa: E402
from tclewm_rl.envs.scene import RenderConfig  # noqa: E402


@pytest.fixture(scope="module")
def bench():
    return get_benchmark("metaworld")


def _expert_successes(bench, task, indices):
    env = bench.make_env(task, cameras=(), seed=0)
    expert = bench.make_expert(env)
    out = []
    for i in indices:
        td = env.reset(init_state_index=i)
        for _ in range(bench.episode_length(task)):
            td = env.step(expert(td))
            td = td["next"]
        assert bool(td[keys.TRUNCATED]) and not bool(td[keys.TERMINATED])  # runs all 500 steps
        out.append(bool(td[keys.SUCCESS]))  # success read at the last step, as CortexBench does
    env.close()
    return out


# ---------------------------------------------------------------- spec, keys, shapes


def test_registry_builds_the_benchmark_with_metaworlds_task_names(bench):
    assert isinstance(bench, MetaWorldBenchmark)
    tasks = bench.list_tasks()
    assert len(tasks) == 50 and set(CORTEXBENCH_TASKS) <= set(tasks)
    assert tasks == list(metaworld.env_dict.MT50_V3)
    assert bench.episode_length("hammer-v3") == 500
    with pytest.raises(KeyError, match="valid tasks"):
        bench.task_id("drawer-open-v2")
    spec = bench.spec
    assert (spec.action_dim, spec.gripper_index, spec.cameras) == (4, 3, ("top_cap2",))
    assert spec.proprio_keys == (keys.EE_POS, ("proprio", "gripper_distance"))
    assert not spec.terminate_on_success and spec.privileged


def test_env_keys_shapes_and_specs(bench):
    env = bench.make_env("drawer-open-v3", image_size=32, seed=0)
    check_env_specs(env, seed=0)
    td = env.reset(init_state_index=0)
    assert td["pixels", "top_cap2"].shape == (3, 32, 32) and td["pixels", "top_cap2"].dtype == torch.uint8
    state = td["privileged", "state"]
    assert state.shape == (39,) and state.dtype == torch.float32
    # proprio = CortexBench's first 4 values of the observation (hand xyz, gripper)
    proprio = torch.cat([td["proprio", "ee_pos"], td["proprio", "gripper_distance"]])
    torch.testing.assert_close(proprio, state[:4])
    assert int(td[keys.TASK_ID]) == bench.task_id("drawer-open-v3")
    # goal-observable: the goal is in the state, not zeroed (the scripted experts read it)
    assert state[-3:].abs().sum() > 0
    out = env.rollout(3, break_when_any_done=False)
    assert out["next", keys.STEP].tolist() == [1, 2, 3]
    assert out["action"].shape == (3, 4)
    # the control rate the spec states is the simulator's
    assert bench.spec.control_hz == pytest.approx(1.0 / env.control_dt)
    env.close()


def test_bad_arguments_are_refused(bench):
    with pytest.raises(ValueError, match="cameras"):
        bench.make_env("reach-v3", cameras=("agentview",))
    with pytest.raises(ValueError, match="max_steps"):
        bench.make_env("reach-v3", cameras=(), max_steps=501)
    env = bench.make_env("reach-v3", cameras=())
    with pytest.raises(IndexError, match="50 evaluation init states"):
        env.reset(init_state_index=50)
    with pytest.raises(ValueError, match="shape"):
        env.reset()
        env.step(env.reset().set("action", torch.zeros(7)))
    with pytest.raises(TypeError, match="MetaWorldEnv"):
        bench.make_expert(object())
    with pytest.raises(KeyError, match="camera"):
        MetaWorldBenchmark(camera="agentview")


def test_episode_truncates_at_max_steps_and_does_not_end_on_success(bench):
    env = bench.make_env("reach-v3", cameras=(), max_steps=4)
    out = env.rollout(10, bench.make_expert(env), break_when_any_done=True)
    assert out.shape == (4,) and out["next", keys.TRUNCATED][-1].item()
    assert not out["next", keys.TERMINATED].any()


# ---------------------------------------------------------------- the weld mend


def test_metaworld_env_fails_on_mujoco4_without_the_mend():
    assert int(mujoco.__version__.split(".")[0]) >= 4, "this project pins MuJoCo 4"
    cls = metaworld.env_dict.ALL_V3_ENVIRONMENTS["reach-v3"]
    with pytest.raises(ValueError, match="broadcast"):
        cls()
    env = mended_class(cls)()  # the same class with our reset_mocap_welds builds
    weld = [i for i in range(env.model.neq) if env.model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD]
    assert weld and all(np.array_equal(env.model.eq_data[i], weld_row(mujoco.mjNEQDATA)) for i in weld)
    env.close()


def test_mended_row_is_what_mujoco_compiles_for_metaworlds_weld():
    # Meta-World's weld: hand on the mocap body, no offset, identity rotation (-1 0 0 0), torque scale 5.
    xml = """<mujoco><worldbody><body name="mocap" mocap="true"/><body name="hand"><freejoint/>
      <geom size=".05"/></body></worldbody><equality><weld body1="mocap" body2="hand"
      relpose="0 0 0 -1 0 0 0" torquescale="5"/></equality></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    np.testing.assert_array_equal(model.eq_data[0], weld_row(model.eq_data.shape[1]))


def test_mend_refuses_an_unknown_row_length():
    with pytest.raises(MetaWorldMendError, match="13"):
        weld_row(13)
    with pytest.raises(MetaWorldMendError, match="reset_mocap_welds"):
        mended_class(type("NotMetaWorld", (), {}))


# ---------------------------------------------------------------- experts


def test_expert_succeeds_on_drawer_open(bench):
    assert _expert_successes(bench, "drawer-open-v3", [0, 1]) == [True, True]


@pytest.mark.slow
@pytest.mark.parametrize("task", CORTEXBENCH_TASKS)
def test_expert_success_table(bench, task):
    successes = _expert_successes(bench, task, range(20))
    assert np.mean(successes) >= 0.95, f"{task}: {successes}"


def test_expert_is_batched(bench):
    env = bench.make_env("reach-v3", cameras=())
    expert = bench.make_expert(env)
    td = torch.stack([env.reset(init_state_index=i) for i in range(3)])
    actions = expert(td)["action"]
    assert actions.shape == (3, 4) and actions.abs().max() <= 1
    single = expert(env.reset(init_state_index=1))["action"]
    torch.testing.assert_close(actions[1], single)


# ---------------------------------------------------------------- init states


def test_eval_init_states_are_fixed_and_distinct(bench):
    a = bench.make_env("pick-place-v3", image_size=32, seed=0)
    b = bench.make_env("pick-place-v3", image_size=32, seed=123)
    first = a.reset(init_state_index=3)
    a.rollout(5)  # another episode in between
    a.reset()
    again = a.reset(init_state_index=3)
    other = b.reset(init_state_index=3)
    for td in (again, other):
        torch.testing.assert_close(td["privileged", "state"], first["privileged", "state"], rtol=0, atol=0)
        assert torch.equal(td["pixels", "top_cap2"], first["pixels", "top_cap2"])
    states = torch.stack([a.reset(init_state_index=i)["privileged", "state"] for i in range(4)])
    assert torch.unique(states, dim=0).shape[0] == 4
    # eval_init_states walks them in turn
    c = bench.make_env("pick-place-v3", cameras=(), eval_init_states=True)
    walked = torch.stack([c.reset()["privileged", "state"] for _ in range(4)])
    torch.testing.assert_close(walked, states)


def test_training_resets_follow_the_env_seed_and_avoid_eval_states(bench):
    def layouts(seed):
        env = bench.make_env("push-v3", cameras=(), seed=seed)
        return torch.stack([env.reset()["privileged", "state"] for _ in range(3)])

    torch.testing.assert_close(layouts(7), layouts(7))
    assert not torch.equal(layouts(7), layouts(8))
    env = bench.make_env("push-v3", cameras=())
    evals = torch.stack([env.reset(init_state_index=i)["privileged", "state"] for i in range(3)])
    assert not any(torch.equal(s, e) for s in layouts(7) for e in evals)


# ---------------------------------------------------------------- pixels


def test_frames_are_not_blank_and_match_metaworlds_own_renderer():
    # Meta-World's default scene settings, so its gymnasium renderer and ours draw the same frame.
    default_scene = RenderConfig(shadows=True, reflections=True, multisamples=4)
    env = mw_env.MetaWorldEnv("drawer-open-v3", cameras=("corner4",), image_size=64, render=default_scene)
    ours = env.reset(init_state_index=0)["pixels", "corner4"].permute(1, 2, 0).numpy().astype(int)
    assert ours.std() > 20 and len(np.unique(ours.reshape(-1, 3), axis=0)) > 100  # not blank, not flat
    theirs_env = mended_class(metaworld.env_dict.ALL_V3_ENVIRONMENTS["drawer-open-v3"])(
        render_mode="rgb_array", camera_name="corner4", width=64, height=64
    )
    theirs_env.model.vis.quality.offsamples = 4
    mujoco.mj_resetData(theirs_env.model, theirs_env.data)
    theirs_env.set_state(env.mw.data.qpos.copy(), env.mw.data.qvel.copy())
    theirs_env.data.mocap_pos[:] = env.mw.data.mocap_pos
    theirs_env.data.mocap_quat[:] = env.mw.data.mocap_quat
    mujoco.mj_forward(theirs_env.model, theirs_env.data)
    theirs = theirs_env.render().astype(int)
    assert np.abs(ours - theirs).mean() < 2.0
    theirs_env.close()
    env.close()


def test_renders_at_cortexbenchs_size():
    env = mw_env.MetaWorldEnv("hammer-v3", image_size=256)  # CortexBench's 256 x 256
    frame = env.reset(init_state_index=0)["pixels", "top_cap2"]
    assert frame.shape == (3, 256, 256) and frame.float().std() > 20
    env.close()


def test_top_cap2_is_the_forks_targetbody_camera():
    """Our free camera is the ``targetbody`` camera CortexBench's fork defines: same eye, axes, fovy."""
    env = mw_env.MetaWorldEnv("drawer-open-v3", cameras=("top_cap2",), image_size=64)
    frame = env.reset(init_state_index=0)["pixels", "top_cap2"]
    assert frame.float().std() > 20
    # the cameras the last frame was drawn with: two eyes ipd apart, whose mean a mono frame uses
    eyes = env._renderer.scene.camera
    gl_cam = eyes[0]
    spec = mujoco.MjSpec.from_file(env.mw.model_name)
    spec.worldbody.add_camera(
        name="top_cap2_fork",
        mode=mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODY,
        targetbody=mw_env.TOP_CAP2_TARGET_BODY,
        pos=list(mw_env.TOP_CAP2_POS),
    )
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    cam = model.camera("top_cap2_fork").id
    xmat = data.cam_xmat[cam].reshape(3, 3)  # columns: camera x, y (up), z (backwards)
    np.testing.assert_allclose((np.array(eyes[0].pos) + eyes[1].pos) / 2, data.cam_xpos[cam], atol=1e-5)
    np.testing.assert_allclose(gl_cam.forward, -xmat[:, 2], atol=1e-5)
    np.testing.assert_allclose(gl_cam.up, xmat[:, 1], atol=1e-5)
    half_height = gl_cam.frustum_top / gl_cam.frustum_near
    assert np.degrees(2 * np.arctan(half_height)) == pytest.approx(model.cam_fovy[cam], abs=1e-3)
    env.close()
