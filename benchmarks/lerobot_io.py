"""Export/import speed (frames/s) and size on disk: our format against MCAP and LeRobot v3.0.

    python examples/collect_demos.py --suite spatial --demos-per-task 2 --out data/spatial_small
    python benchmarks/lerobot_io.py data/spatial_small

For one dataset, in this process, in interleaved rounds (median over --repeats; a shared machine
makes timings noisy, so the load average is printed with them):
  ours                 the dataset's own folder (manifest + memory maps; du, i.e. blocks in use)
  mcap (png)           export_mcap / import_mcap, lossless PNG images
  lerobot <codec>      export_lerobot / import_lerobot for the h264 (default) and lossless codecs,
                       with the mean absolute pixel error of the round trip (0-255 scale)
Sizes are bytes on disk; ratios are against our format.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import argparse  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402


def du(path: Path) -> int:
    return int(subprocess.run(["du", "-sb", "--apparent-size", str(path)], capture_output=True,
                              text=True, check=True).stdout.split()[0])  # fmt: skip


def du_blocks(path: Path) -> int:
    return 1024 * int(subprocess.run(["du", "-sk", str(path)], capture_output=True, text=True,
                                     check=True).stdout.split()[0])  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("dataset", help="a DemoDataset directory")
    parser.add_argument("--codecs", nargs="+", default=["h264", "av1", "lossless"])
    parser.add_argument("--repeats", type=int, default=3, help="rounds; the median time is printed")
    args = parser.parse_args()
    import tclewm_rl.envs  # noqa: F401  (the export reads task instructions from it: not timed)
    from tclewm_rl import keys as K
    from tclewm_rl.data import DemoDataset, export_mcap, import_mcap
    from tclewm_rl.data.lerobot import LeRobotExportConfig, export_lerobot, import_lerobot

    ds = DemoDataset.open(args.dataset)
    n = ds.num_frames
    ours = du_blocks(ds.path)
    print(f"{ds}: {n} frames, image size {ds.schema['pixels/agentview']['shape'][1:]}")
    print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(
        f"{'format':18s} {'export fr/s':>11s} {'import fr/s':>11s} {'size MB':>8s} {'x ours':>7s}  pixel err"
    )
    print(f"{'ours':18s} {'':>11s} {'':>11s} {ours / 1e6:8.1f} {1.0:7.2f}")
    px = ds.schema["pixels/agentview"]["shape"][1]
    contenders = {"mcap (png)": None, **{f"lerobot {c}": c for c in args.codecs}}
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in contenders}
    sizes, errors = {}, {}
    with tempfile.TemporaryDirectory(dir=Path(args.dataset).parent) as tmp:
        tmp = Path(tmp)
        for r in range(args.repeats):  # interleaved rounds spread a shared machine's load evenly
            for name, codec in contenders.items():
                out, back_dir = (
                    tmp / f"{name.replace(' ', '_')}_{r}",
                    tmp / f"back_{name.replace(' ', '_')}_{r}",
                )
                t0 = time.perf_counter()
                if codec is None:
                    (out,) = export_mcap(ds, out.with_suffix(".mcap"), progress=False)
                else:
                    export_lerobot(ds, out, config=LeRobotExportConfig(video_codec=codec), progress=False)
                t1 = time.perf_counter()
                if codec is None:
                    back = import_mcap(out, back_dir)
                else:
                    back = import_lerobot(out, back_dir, image_size=px, progress=False)
                t2 = time.perf_counter()
                times[name].append((t1 - t0, t2 - t1))
                sizes[name] = du(out)
                errors[name] = max(
                    float((ds.data[k].float() - back.data[k].float()).abs().mean())
                    for k in (K.PIXELS_AGENTVIEW, K.PIXELS_WRIST)
                )
                shutil.rmtree(back_dir)
                shutil.rmtree(out) if out.is_dir() else out.unlink()
    for name in contenders:
        t_exp = statistics.median(t for t, _ in times[name])
        t_imp = statistics.median(t for _, t in times[name])
        print(f"{name:18s} {n / t_exp:11.0f} {n / t_imp:11.0f} {sizes[name] / 1e6:8.1f} "
              f"{sizes[name] / ours:7.2f}  {errors[name]:.2f}")  # fmt: skip
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
