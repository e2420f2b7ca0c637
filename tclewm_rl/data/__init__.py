"""tclewm_rl.data: demonstrations on disk, windowed sampling, MCAP export/import, HDF5 import.

- :class:`DemoDataset`: a ``TensorDictReplayBuffer`` over ``LazyMemmapStorage`` + JSON manifest.
- :class:`WindowSampler`: [B, T] windows with frame skip on TorchRL's ``SliceSampler``.
- :func:`export_mcap` / :func:`import_mcap`: Foxglove-viewable MCAP and back.
- :func:`import_hdf5`: LIBERO / robomimic HDF5 (needs the ``hdf5`` extra).
- :data:`LIBERO_TASKS`: LIBERO's task names per suite, in its benchmark order.
- :func:`export_lerobot` / :func:`import_lerobot`: LeRobot v3.0 datasets (parquet + MP4) and back.
"""

# torchrl.envs, imported below, imports MuJoCo, which fixes its GL backend then (tclewm_rl.gl).
from tclewm_rl.gl import default_headless_gl

default_headless_gl()

from tclewm_rl.data.dataset import (  # noqa: E402
    MANIFEST_NAME,
    STORAGE_DIRNAME,
    DatasetError,
    DemoDataset,
    UnsafeDatasetError,
    read_manifest,
    select_step_keys,
    split_episodes,
)
from tclewm_rl.data.hdf5_import import import_hdf5, read_hdf5_demos  # noqa: E402
from tclewm_rl.data.lerobot import export_lerobot, import_lerobot  # noqa: E402
from tclewm_rl.data.libero_tasks import LIBERO_TASKS, libero_suite_of  # noqa: E402
from tclewm_rl.data.mcap_io import export_mcap, import_mcap, mcap_summary, read_mcap_episodes  # noqa: E402
from tclewm_rl.data.sampler import WindowConfig, WindowSampler, window_table  # noqa: E402

__all__ = [
    "MANIFEST_NAME",
    "STORAGE_DIRNAME",
    "DatasetError",
    "DemoDataset",
    "LIBERO_TASKS",
    "UnsafeDatasetError",
    "WindowConfig",
    "WindowSampler",
    "export_lerobot",
    "export_mcap",
    "import_hdf5",
    "import_lerobot",
    "import_mcap",
    "libero_suite_of",
    "mcap_summary",
    "read_hdf5_demos",
    "read_manifest",
    "read_mcap_episodes",
    "select_step_keys",
    "split_episodes",
    "window_table",
]
