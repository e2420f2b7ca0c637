"""Import LIBERO / robomimic HDF5 demonstrations into a :class:`DemoDataset`.

Expected layout (one file per task, as LIBERO ships them)::

    data                      attrs: problem_info (JSON, "language_instruction"), bddl_file_name,
                                     env_args (JSON), macros_image_convention ("opengl" | "opencv")
    data/demo_N               attrs: num_samples, init_state (optional)
    data/demo_N/actions       float64 [L, 7]: dpos, daxis-angle, gripper (-1 open / +1 close)
    data/demo_N/obs/...       agentview_rgb, eye_in_hand_rgb   uint8 [L, H, W, 3]
                              ee_pos [L, 3], ee_ori [L, 3] (axis-angle, optional),
                              gripper_states [L, 2], joint_states [L, n]
    data/demo_N/rewards, dones (optional)

robomimic names (``agentview_image``, ``robot0_eye_in_hand_image``, ``robot0_eef_pos``,
``robot0_eef_quat`` (x, y, z, w), ``robot0_gripper_qpos``, ``robot0_joint_pos``,
``robot0_joint_vel``) are accepted as well.

Image convention: robosuite renders with OpenGL's bottom-left origin, so frames in files whose
``macros_image_convention`` is ``"opengl"`` (and, by robosuite's default, files without the
attribute) are upside down; they are flipped vertically here so that imported frames are upright.
This is a vertical flip, not the 180-degree turn of OpenVLA's RLDS conversion: point clouds from
LIBERO's two cameras line up with the recorded camera poses only after a vertical flip
(openvla/openvla#295; the upside-down demo frames: Lifelong-Robot-Learning/LIBERO#11), while the turn
also mirrors left and right.
Images are then resized to ``image_size`` (``cv2.INTER_AREA``) and stored as uint8 [3, H, W].
Quaternions are stored w, x, y, z (MuJoCo order). Entries the file does not have (LIBERO has no
joint velocities) are left out of the dataset rather than invented.
"""

from __future__ import annotations

import logging
import math
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from tclewm_rl import keys as K
from tclewm_rl.data.dataset import DatasetError, DemoDataset, UnsafeDatasetError
from tclewm_rl.data.libero_tasks import LIBERO_TASKS, libero_suite_of
from tclewm_rl.errors import UnreadableFileError, UnsafeFileError
from tclewm_rl.safe_io import check_hdf5, parse_json

logger = logging.getLogger(__name__)

# dataset key -> candidate HDF5 obs names (LIBERO first, robomimic second)
OBS_ALIASES: dict = {
    K.PIXELS_AGENTVIEW: ("agentview_rgb", "agentview_image"),
    K.PIXELS_WRIST: ("eye_in_hand_rgb", "robot0_eye_in_hand_image"),
    K.EE_POS: ("ee_pos", "robot0_eef_pos"),
    K.GRIPPER_QPOS: ("gripper_states", "robot0_gripper_qpos"),
    K.JOINT_POS: ("joint_states", "robot0_joint_pos"),
    K.JOINT_VEL: ("joint_vel", "robot0_joint_vel"),
}
REQUIRED_OBS = (K.PIXELS_AGENTVIEW, K.PIXELS_WRIST)


def _h5py():
    try:
        import h5py
    except ImportError as err:  # optional extra
        raise ImportError("HDF5 import needs h5py: pip install 'tclewm-rl[hdf5]'") from err
    return h5py


def axis_angle_to_quat_wxyz(aa: np.ndarray) -> np.ndarray:
    """Axis-angle [..., 3] -> unit quaternion [..., 4] (w, x, y, z)."""
    angle = np.linalg.norm(aa, axis=-1, keepdims=True)
    half = angle / 2
    # sin(x/2)/x -> 1/2 as x -> 0
    scale = np.where(angle > 1e-8, np.sin(half) / np.maximum(angle, 1e-12), 0.5)
    return np.concatenate([np.cos(half), aa * scale], axis=-1)


def _demo_sort_key(name: str):
    m = re.search(r"(\d+)$", name)
    return (int(m.group(1)) if m else math.inf, name)


def _resize_upright(frames: np.ndarray, size: int, flip: bool) -> torch.Tensor:
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise DatasetError(f"expected images of shape [L, H, W, 3], got {frames.shape}")
    if flip:
        frames = frames[:, ::-1]
    import cv2  # where used: importing OpenCV sets LD_LIBRARY_PATH, and importing tclewm_rl sets nothing

    out = np.empty((frames.shape[0], size, size, 3), dtype=np.uint8)
    for i, img in enumerate(frames):
        img = np.ascontiguousarray(img)
        out[i] = (
            img
            if img.shape[:2] == (size, size)
            else cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
        )
    return torch.from_numpy(out).permute(0, 3, 1, 2).contiguous()


def _task_name(data_group, path: Path) -> tuple[str, str]:
    """(task name, language instruction) from problem_info / bddl_file_name, else the file name."""
    attrs = data_group.attrs
    instruction = ""
    if "problem_info" in attrs:
        try:
            info = parse_json(attrs["problem_info"], where=f"{path}: data attribute problem_info", shape=dict)
            instruction = str(info.get("language_instruction", ""))
        except (UnreadableFileError, TypeError):  # not JSON, or not a JSON object
            logger.warning("%s: data attribute problem_info is not a JSON object; ignoring it", path)
    if "bddl_file_name" in attrs:
        bddl = attrs["bddl_file_name"]
        bddl = bddl.decode() if isinstance(bddl, bytes) else str(bddl)
        return Path(bddl).stem, instruction
    if instruction:
        return instruction.replace(" ", "_"), instruction
    return path.stem.removesuffix("_demo"), instruction


def peek_hdf5_task(path: str | os.PathLike) -> str:
    """The task name of one LIBERO/robomimic file, read from its attributes alone (no frames)."""
    path = Path(path)
    with _open_file(path) as f:
        return _task_name(f["data"], path)[0]


def _open_file(path: Path):
    """The open h5py file at ``path``, checked to hold the LIBERO/robomimic ``data`` group."""
    h5py = _h5py()
    if not path.exists():
        raise FileNotFoundError(f"HDF5 file {path} does not exist")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise DatasetError(f"{path} is not a readable HDF5 file ({err})") from err
    try:  # its data must be its own: no external link, external storage or virtual dataset
        check_hdf5(f, f"HDF5 file {path}")
    except UnsafeFileError as err:
        f.close()
        raise UnsafeDatasetError(str(err)) from None
    if "data" not in f:
        keys = list(f.keys())
        f.close()
        raise DatasetError(
            f"{path} has no 'data' group (top-level groups: {keys}); expected the "
            "LIBERO/robomimic layout data/demo_N/{actions, obs/...}"
        )
    return f


def _order_tasks(paths: list[Path], task_order: str) -> tuple[list[Path], str | None]:
    """(the files in task-id order, the LIBERO suite whose benchmark ids they follow or None)."""
    if task_order not in ("auto", "libero", "files"):
        raise ValueError(f"{task_order=} must be 'auto', 'libero' or 'files'")
    if task_order == "files":
        return paths, None
    tasks = [peek_hdf5_task(p) for p in paths]
    suite = libero_suite_of(tasks)
    if suite is None:
        if task_order == "libero":
            known = sorted({t for names in LIBERO_TASKS.values() for t in names})
            unknown = [t for t in tasks if t not in known]
            twice = sorted({t for t in tasks if tasks.count(t) > 1})
            raise DatasetError(
                "task_order='libero' needs files of one LIBERO suite, each task once; "
                + (f"not LIBERO tasks: {unknown}; " if unknown else "")
                + (f"tasks given twice: {twice}; " if twice else "")
                + ("" if unknown or twice else f"the tasks {tasks} span several suites; ")
                + "import one suite at a time, or pass task_order='files' (--task-order files) to number "
                "the tasks in the order of the files"
            )
        logger.info("tasks are not one LIBERO suite's; task ids follow the order of the files")
        return paths, None
    rank = {name: i for i, name in enumerate(LIBERO_TASKS[suite])}
    order = sorted(range(len(paths)), key=lambda i: rank[tasks[i]])
    return [paths[i] for i in order], suite


def read_hdf5_demos(
    path: str | os.PathLike,
    *,
    image_size: int = 64,
    task_id: int = 0,
    image_convention: str = "auto",
    max_demos: int | None = None,
) -> tuple[dict, list[TensorDict], list[dict]]:
    """Read one LIBERO/robomimic file.

    Returns:
        (file info: task, instruction, image convention, env_args; episodes [L] in the dataset's key
        layout; per-episode info: demo name, num_samples, init_state).
    """
    if image_convention not in ("auto", "opengl", "opencv"):
        raise ValueError(f"{image_convention=} must be 'auto', 'opengl' or 'opencv'")
    path = Path(path)
    with _open_file(path) as f:
        data = f["data"]
        convention = image_convention
        if convention == "auto":
            conv = data.attrs.get("macros_image_convention", None)
            if conv is None:
                logger.warning(
                    "%s: no macros_image_convention attribute; assuming robosuite's default 'opengl'", path
                )
                convention = "opengl"
            else:
                convention = conv.decode() if isinstance(conv, bytes) else str(conv)
        if convention not in ("opengl", "opencv"):
            raise DatasetError(
                f"{path}: unknown macros_image_convention {convention!r} (expected opengl/opencv)"
            )
        task, instruction = _task_name(data, path)
        env_args = data.attrs.get("env_args", None)
        demos = sorted((k for k in data.keys() if k.startswith("demo")), key=_demo_sort_key)
        if not demos:
            raise DatasetError(f"{path}: group 'data' holds no demo_N groups (found {list(data.keys())[:5]})")
        if max_demos is not None:
            demos = demos[:max_demos]
        episodes, infos = [], []
        for name in demos:
            g = data[name]
            for sub in ("actions", "obs"):
                if sub not in g:
                    raise DatasetError(f"{path}: data/{name} has no '{sub}' (found {list(g.keys())})")
            obs = g["obs"]
            actions = np.asarray(g["actions"], dtype=np.float64)
            n = actions.shape[0]
            if actions.ndim != 2 or actions.shape[1] != K.ACTION_DIM:
                raise DatasetError(f"{path}: data/{name}/actions has shape {actions.shape}, expected [L, 7]")
            num_samples = int(g.attrs.get("num_samples", n))
            if num_samples != n:
                raise DatasetError(f"{path}: data/{name} says num_samples={num_samples} but has {n} actions")
            td = TensorDict({K.ACTION: torch.from_numpy(actions).to(torch.float32)}, batch_size=[n])
            for key, aliases in OBS_ALIASES.items():
                src = next((a for a in aliases if a in obs), None)
                if src is None:
                    if key in REQUIRED_OBS:
                        raise DatasetError(
                            f"{path}: data/{name}/obs lacks {aliases[0]!r} (or {aliases[1]!r}); "
                            f"found {list(obs.keys())}"
                        )
                    continue
                arr = np.asarray(obs[src])
                if arr.shape[0] != n:
                    raise DatasetError(
                        f"{path}: data/{name}/obs/{src} has {arr.shape[0]} steps, actions have {n}"
                    )
                if key[0] == K.PIXELS:
                    td.set(key, _resize_upright(arr, image_size, flip=convention == "opengl"))
                else:
                    td.set(key, torch.from_numpy(arr.astype(np.float32)).reshape(n, -1))
            if "ee_ori" in obs:
                td.set(
                    K.EE_QUAT,
                    torch.from_numpy(axis_angle_to_quat_wxyz(np.asarray(obs["ee_ori"], np.float64))).float(),
                )
            elif "robot0_eef_quat" in obs:
                xyzw = np.asarray(obs["robot0_eef_quat"], np.float32)
                td.set(K.EE_QUAT, torch.from_numpy(xyzw[:, [3, 0, 1, 2]].copy()))
            last = torch.arange(n).eq(n - 1).unsqueeze(-1)
            td.set((K.NEXT, K.DONE), last)
            td.set((K.NEXT, K.TERMINATED), last.clone())
            td.set((K.NEXT, K.TRUNCATED), torch.zeros(n, 1, dtype=torch.bool))
            td.set((K.NEXT, K.SUCCESS), last.clone())  # LIBERO/robomimic keep successful demos only
            if "rewards" in g:
                td.set(
                    (K.NEXT, K.REWARD), torch.from_numpy(np.asarray(g["rewards"], np.float32)).reshape(n, 1)
                )
            td.set(K.TASK_ID, torch.full((n,), task_id, dtype=torch.long))
            info = {"source_file": str(path), "demo": name, "num_samples": num_samples}
            if "init_state" in g.attrs:
                info["init_state"] = np.asarray(g.attrs["init_state"]).astype(float).tolist()
            episodes.append(td)
            infos.append(info)
    file_info = {
        "task": task,
        "instruction": instruction,
        "image_convention": convention,
        "env_args": env_args.decode() if isinstance(env_args, bytes) else env_args,
        "file": str(path),
    }
    return file_info, episodes, infos


def import_hdf5(
    paths: str | os.PathLike | Sequence[str | os.PathLike],
    out: str | os.PathLike,
    *,
    image_size: int = 64,
    suite: str = "libero",
    image_convention: str = "auto",
    max_demos_per_file: int | None = None,
    overwrite: bool = False,
    val_fraction: float = 0.1,
    split_seed: int = 0,
    control_hz: float = 20.0,
    task_order: str = "auto",
    progress: bool = True,
) -> DemoDataset:
    """Import LIBERO/robomimic HDF5 file(s) (one task per file) into a new dataset at ``out``.

    A directory is expanded to its sorted ``*.hdf5`` files. Task ids: with ``task_order="auto"``
    (the default), files whose tasks all belong to one LIBERO suite (:data:`LIBERO_TASKS`) are
    numbered in that suite's benchmark order, so that with the whole suite task ``i`` is LIBERO's
    task ``i`` whatever order the files came in (with part of a suite, the ids are 0..n-1 in
    LIBERO's order; ``manifest["source"]["libero_task_ids"]`` has LIBERO's own); other files are
    numbered in the order of ``paths``. ``"libero"`` insists on one LIBERO suite (a clear error
    otherwise); ``"files"`` always follows ``paths``.
    """
    if isinstance(paths, (str, os.PathLike)):
        p = Path(paths)
        paths = sorted([*p.glob("*.hdf5"), *p.glob("*.h5")]) if p.is_dir() else [p]
        if not paths:
            raise DatasetError(f"no .hdf5 files in {p}")
    paths = [Path(p) for p in paths]
    paths, libero_suite = _order_tasks(paths, task_order)
    files, episodes, infos = [], [], []
    for task_id, path in enumerate(tqdm(paths, desc="import hdf5", unit="file", disable=not progress)):
        info, eps, ep_infos = read_hdf5_demos(
            path,
            image_size=image_size,
            task_id=task_id,
            image_convention=image_convention,
            max_demos=max_demos_per_file,
        )
        files.append(info)
        episodes += eps
        infos += ep_infos
    cameras = sorted(
        {k[1] for ep in episodes for k in ep.keys(True, True) if isinstance(k, tuple) and k[0] == K.PIXELS}
    )
    ds = DemoDataset.create(
        out,
        capacity=sum(ep.shape[0] for ep in episodes),
        overwrite=overwrite,
        val_fraction=val_fraction,
        split_seed=split_seed,
        info={
            "suite": suite,
            "tasks": [f["task"] for f in files],
            "instructions": [f["instruction"] for f in files],
            "env_config": {"image_size": image_size, "cameras": cameras, "control_hz": control_hz},
            "source": {
                "kind": "hdf5",
                "files": files,
                "task_order": "libero" if libero_suite else "files",
                **(
                    {
                        "libero_suite": libero_suite,
                        "libero_task_ids": [LIBERO_TASKS[libero_suite].index(f["task"]) for f in files],
                    }
                    if libero_suite
                    else {}
                ),
            },
        },
    )
    ds.append_episodes(episodes, episode_info=infos, status="complete")
    return ds
