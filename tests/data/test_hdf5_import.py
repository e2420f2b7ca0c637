"""LIBERO / robomimic HDF5 import on small synthetic files written in that layout."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tclewm_rl import keys as K
from tclewm_rl.data import DatasetError, import_hdf5, read_hdf5_demos
from tclewm_rl.data.hdf5_import import axis_angle_to_quat_wxyz
from tclewm_rl.data.libero_tasks import LIBERO_TASKS

h5py = pytest.importorskip("h5py")

H = 32  # stored resolution; imported at 16


def _upright_frame(n_steps: int) -> np.ndarray:
    """[L, H, W, 3]: top half bright, bottom half dark, a red left column (checks orientation)."""
    img = np.zeros((n_steps, H, H, 3), np.uint8)
    img[:, : H // 2] = 200
    img[:, :, :4, 0] = 255
    return img


def write_libero_file(
    path, *, demos=(12, 9), convention="opengl", bddl="libero/KITCHEN_SCENE3_turn_on_the_stove.bddl"
):
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        if convention is not None:
            data.attrs["macros_image_convention"] = convention
        data.attrs["problem_info"] = json.dumps(
            {"language_instruction": "turn on the stove", "problem_name": "x"}
        )
        data.attrs["bddl_file_name"] = bddl
        data.attrs["env_args"] = json.dumps({"env_name": "x"})
        for i, n in enumerate(demos):
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = n
            g.attrs["init_state"] = rng.normal(size=10)
            actions = rng.uniform(-1, 1, size=(n, 7))
            actions[:, -1] = np.where(np.arange(n) < n // 2, -1.0, 1.0)
            g.create_dataset("actions", data=actions.astype(np.float64))
            g.create_dataset("rewards", data=(np.arange(n) == n - 1).astype(np.uint8))
            g.create_dataset("dones", data=(np.arange(n) == n - 1).astype(np.uint8))
            obs = g.create_group("obs")
            up = _upright_frame(n)
            stored = up[:, ::-1] if convention in ("opengl", None) else up
            obs.create_dataset("agentview_rgb", data=stored)
            obs.create_dataset("eye_in_hand_rgb", data=stored)
            obs.create_dataset("ee_pos", data=rng.normal(size=(n, 3)))
            obs.create_dataset("ee_ori", data=rng.normal(size=(n, 3)))
            obs.create_dataset("gripper_states", data=rng.uniform(0, 0.04, size=(n, 2)))
            obs.create_dataset("joint_states", data=rng.normal(size=(n, 7)))
    return path


@pytest.mark.parametrize("convention", ["opengl", "opencv", None])
def test_import_upright_resized_and_faithful(tmp_path, convention):
    path = write_libero_file(tmp_path / "task.hdf5", convention=convention)
    ds = import_hdf5(path, tmp_path / "ds", image_size=16, progress=False)
    assert ds.num_episodes == 2 and ds.episode_lengths.tolist() == [12, 9]
    assert ds.manifest["tasks"] == ["KITCHEN_SCENE3_turn_on_the_stove"]
    assert ds.manifest["instructions"] == ["turn on the stove"]
    img = ds.episode(0)[K.PIXELS_AGENTVIEW][0]  # [3, 16, 16]
    assert img.shape == (3, 16, 16) and img.dtype == torch.uint8
    assert img[:, :8].float().mean() > 150 and img[1:, 8:].float().mean() < 50, "frame is upside down"
    assert img[0, :, 0].min() == 255 and img[1, 8:, 0].max() == 0, "frame is mirrored or channels swapped"
    with h5py.File(path) as f:
        actions = torch.from_numpy(f["data/demo_1/actions"][()]).float()
        ori = f["data/demo_1/obs/ee_ori"][()]
        joints = torch.from_numpy(f["data/demo_1/obs/joint_states"][()]).float()
        init_state = f["data/demo_1"].attrs["init_state"].tolist()
    ep = ds.episode(1)
    assert torch.equal(ep[K.ACTION], actions)
    assert ep[K.ACTION][0, -1] == -1 and ep[K.ACTION][-1, -1] == 1  # gripper -1 open / +1 close kept
    assert torch.equal(ep[K.JOINT_POS], joints)
    torch.testing.assert_close(ep[K.EE_QUAT], torch.from_numpy(axis_angle_to_quat_wxyz(ori)).float())
    assert bool(ep[(K.NEXT, K.DONE)][-1]) and not bool(ep[(K.NEXT, K.DONE)][:-1].any())
    assert bool(ep[(K.NEXT, K.SUCCESS)][-1])
    assert K.JOINT_VEL not in ds.keys  # LIBERO stores none; nothing is invented
    assert ds.manifest["episodes"]["info"][1]["init_state"] == pytest.approx(init_state)


def test_axis_angle_quaternion():
    q = axis_angle_to_quat_wxyz(np.array([[0.0, 0.0, np.pi / 2], [0.0, 0.0, 0.0]]))
    np.testing.assert_allclose(q, [[np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)], [1, 0, 0, 0]], atol=1e-12)


def test_two_files_two_tasks(tmp_path):
    write_libero_file(tmp_path / "a.hdf5", bddl="x/TASK_A.bddl")
    write_libero_file(tmp_path / "b.hdf5", demos=(7,), bddl="x/TASK_B.bddl")
    ds = import_hdf5(tmp_path, tmp_path / "ds", image_size=16, progress=False)
    assert ds.manifest["tasks"] == ["TASK_A", "TASK_B"]
    assert ds.episode_task_ids.tolist() == [0, 0, 1]


def test_libero_files_are_numbered_in_libero_benchmark_order(tmp_path):
    """Task ids follow LIBERO's benchmark ids, whatever order the files come in; others, the files'."""
    goal = LIBERO_TASKS["libero_goal"]
    # given in reverse alphabetical order of file names, which is not LIBERO's order either
    picks = [
        goal[7],
        goal[1],
        goal[4],
    ]  # turn_on_the_stove, put_the_bowl_on_the_stove, ..._on_top_of_the_cabinet
    paths = [
        write_libero_file(tmp_path / f"{name}_demo.hdf5", demos=(5 + i,), bddl=f"libero_goal/{name}.bddl")
        for i, name in enumerate(picks)
    ]
    ds = import_hdf5(paths, tmp_path / "ds", image_size=8, progress=False)
    assert ds.manifest["tasks"] == [goal[1], goal[4], goal[7]]
    src = ds.manifest["source"]
    assert src["task_order"] == "libero" and src["libero_suite"] == "libero_goal"
    assert src["libero_task_ids"] == [1, 4, 7]
    # each task's episodes kept their own file: lengths 6 (goal[1]), 7 (goal[4]), 5 (goal[7])
    assert ds.episode_lengths.tolist() == [6, 7, 5] and ds.episode_task_ids.tolist() == [0, 1, 2]
    files = [f["file"] for f in src["files"]]
    assert files == [str(paths[1]), str(paths[2]), str(paths[0])]
    # the order of the files does not matter
    again = import_hdf5(paths[::-1], tmp_path / "ds2", image_size=8, progress=False)
    assert again.manifest["tasks"] == ds.manifest["tasks"]
    # task_order="files" keeps the order given
    kept = import_hdf5(paths, tmp_path / "ds3", image_size=8, task_order="files", progress=False)
    assert kept.manifest["tasks"] == picks and kept.manifest["source"]["task_order"] == "files"
    assert "libero_suite" not in kept.manifest["source"]


def test_libero_task_order_bad_inputs_are_clear_and_write_nothing(tmp_path):
    goal, spatial = LIBERO_TASKS["libero_goal"], LIBERO_TASKS["libero_spatial"]
    a = write_libero_file(tmp_path / "a.hdf5", demos=(4,), bddl=f"x/{goal[0]}.bddl")
    b = write_libero_file(tmp_path / "b.hdf5", demos=(4,), bddl=f"x/{spatial[0]}.bddl")
    c = write_libero_file(tmp_path / "c.hdf5", demos=(4,), bddl="x/MY_OWN_TASK.bddl")
    d = write_libero_file(tmp_path / "d.hdf5", demos=(4,), bddl=f"y/{goal[0]}.bddl")
    for paths, match in [
        ([a, b], "span several suites"),
        ([a, c], "not LIBERO tasks: .'MY_OWN_TASK'"),
        ([a, d], "tasks given twice"),
    ]:
        with pytest.raises(DatasetError, match=match):
            import_hdf5(paths, tmp_path / "out", image_size=8, task_order="libero", progress=False)
        assert not (tmp_path / "out").exists()
    # auto falls back to the files' order for a mix
    ds = import_hdf5([c, a], tmp_path / "mixed", image_size=8, progress=False)
    assert ds.manifest["tasks"] == ["MY_OWN_TASK", goal[0]] and ds.manifest["source"]["task_order"] == "files"
    with pytest.raises(ValueError, match="task_order="):
        import_hdf5([a], tmp_path / "out", task_order="alphabetical", progress=False)


def test_missing_groups_are_clear_errors(tmp_path):
    empty = tmp_path / "empty.hdf5"
    with h5py.File(empty, "w") as f:
        f.create_group("mask")
    with pytest.raises(DatasetError, match="no 'data' group"):
        read_hdf5_demos(empty)
    path = write_libero_file(tmp_path / "t.hdf5")
    with h5py.File(path, "a") as f:
        del f["data/demo_1/obs"]
    with pytest.raises(DatasetError, match="demo_1 has no 'obs'"):
        read_hdf5_demos(path)
    path = write_libero_file(tmp_path / "t2.hdf5")
    with h5py.File(path, "a") as f:
        del f["data/demo_0/obs/eye_in_hand_rgb"]
    with pytest.raises(DatasetError, match="lacks 'eye_in_hand_rgb'"):
        read_hdf5_demos(path)
    path = write_libero_file(tmp_path / "t3.hdf5")
    with h5py.File(path, "a") as f:
        f["data/demo_0"].attrs["num_samples"] = 99
    with pytest.raises(DatasetError, match="num_samples=99"):
        read_hdf5_demos(path)
    (tmp_path / "junk.hdf5").write_bytes(b"not hdf5 at all")
    with pytest.raises(DatasetError, match="not a readable HDF5"):
        read_hdf5_demos(tmp_path / "junk.hdf5")
    good = write_libero_file(tmp_path / "good.hdf5")
    with pytest.raises(FileExistsError, match="not a tclewm dataset"):
        import_hdf5(good, tmp_path, overwrite=True, progress=False)  # tmp_path holds files, not a dataset
    assert good.exists()
