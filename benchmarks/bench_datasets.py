"""LeRobot v3.0 import and export speed (formats/lerobot.py), on synthetic demos written here.

export:  demo files (128 px, both cameras) -> a LeRobot dataset: frames/s (one frame = both cameras of
         one step), and encoding thread-seconds over the wall time (the two cameras encode on two
         threads, so up to 200%; AV1 libsvtav1 preset 12, H.264 libx264 veryfast, PNG in the table).
import:  a LeRobot dataset at LeRobot's LIBERO size (256 px, AV1 video or PNG in the table, as
         lerobot/libero and HuggingFaceVLA/libero) -> demo files at 128 px: frames/s (one frame = both
         cameras of one step), and the decode share: decoding thread-seconds over the wall time, and over
         all the work's thread-seconds (decode, rotate + resize, parquet reads, HDF5 writes).
Images are smooth gradients with moving squares and a fixed fine texture (closer to renders than
noise, which no codec compresses). Every cell is the best of `--repeats` runs.

    python -m benchmarks.bench_datasets [--episodes 6] [--frames 100] [--repeats 2]
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import numpy as np

from policy.preprocess import resize_frames
from formats.demos import Demo, DemoWriter, demo_path
from formats.lerobot import ImportOptions, LeRobotDataset, export_demos, import_dataset, plan_import
from sims import suites
from sims.suites import list_tasks


def frames(T: int, size: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size]
    texture = rng.integers(-12, 12, (size, size, 3))
    out = np.empty((T, size, size, 3), np.uint8)
    for t in range(T):
        im = np.stack([(xx * 200 // size + 2 * t) % 256, yy * 200 // size, (xx + yy) * 100 // size + 40], -1)
        im = np.clip(im + texture, 0, 255).astype(np.uint8)
        s = size // 8
        for k in range(3):
            y, x = (size // 4 + 3 * t * (k + 1)) % (size - s), (size // 3 + 2 * t * k) % (size - s)
            im[y:y + s, x:x + s] = (220 - 60 * k, 60 + 70 * k, 40)
        out[t] = im
    return out


def write_demos(folder: Path, episodes: int, T: int, size: int) -> list[tuple[Path, str]]:
    tasks = list_tasks("object")[:2]
    rng = np.random.default_rng(0)
    for i, t in enumerate(tasks):
        with DemoWriter(demo_path(folder, t.name), t, image_size=size) as w:
            for j in range(episodes // 2):
                img = frames(T, size, 2 * i + j)
                w.add(Demo(actions=rng.uniform(-1, 1, (T, 7)), states=np.zeros((T, 1)), agentview=img,
                           wrist=np.ascontiguousarray(img[:, ::-1]), ee_states=rng.normal(size=(T, 6)),
                           gripper_states=rng.uniform(0, 0.04, (T, 2))))
    return [(demo_path(folder, t.name), t.language) for t in tasks]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=6, help="episodes (split over two tasks)")
    p.add_argument("--frames", type=int, default=100, help="frames per episode")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--workers", type=int, default=2)
    a = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bench_datasets_"))
    try:
        small = write_demos(tmp / "demos128", a.episodes, a.frames, 128)
        large = write_demos(tmp / "demos256", a.episodes, a.frames, 256)
        n = a.episodes // 2 * 2 * a.frames
        print(f"{n} frames (x 2 cameras), {a.episodes} episodes of {a.frames}; best of {a.repeats}")
        print("\nexport (128 px demo files -> LeRobot v3.0)")
        print(f"{'encoding':<8} {'frames/s':>9} {'wall s':>7} {'encode/wall':>12} {'MiB':>7}")
        for enc in ("av1", "h264", "png"):
            best = None
            for r in range(a.repeats):
                out = tmp / f"out_{enc}_{r}"
                res = export_demos(small, out, ["original"], encoding=enc, progress=False)
                mib = sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) / 2**20
                if best is None or res.wall_s < best[0].wall_s:
                    best = (res, mib)
                shutil.rmtree(out)
            res, mib = best
            print(f"{enc:<8} {res.frames / res.wall_s:>9.0f} {res.wall_s:>7.2f} {res.encode_s / res.wall_s:>11.0%} {mib:>7.2f}")
        print(f"\nimport (256 px LeRobot dataset -> 128 px demo files, {a.workers} image threads)")
        print(f"{'encoding':<8} {'frames/s':>9} {'wall s':>7} {'decode/wall':>12} {'decode/work':>12} {'resize/work':>12}")
        for enc in ("av1", "png"):
            src = export_demos(large, tmp / f"src_{enc}", ["original"], encoding=enc, progress=False).path
            best = None
            for r in range(a.repeats):
                opts = ImportOptions(workers=a.workers)
                out = tmp / f"imp_{enc}_{r}"
                plan = plan_import(LeRobotDataset(src), "bench", lambda s: out, "object", None, opts, catalogue=suites)
                res = import_dataset(plan, resize_frames, opts, progress=False)
                if best is None or res.wall_s < best.wall_s:
                    best = res
                shutil.rmtree(out)
            res = best
            work = res.decode_s + res.convert_s + res.table_s + res.write_s
            print(f"{enc:<8} {res.frames / res.wall_s:>9.0f} {res.wall_s:>7.2f} {res.decode_s / res.wall_s:>12.0%} "
                  f"{res.decode_s / work:>12.0%} {res.convert_s / work:>12.0%}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
