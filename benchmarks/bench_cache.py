"""Feature-cache benchmarks, each a ratio measured in one run on this machine.

reader:     random-batch throughput (timesteps/s, batches of 64 random timesteps) of
            `cache.reader.TokenReader` against raw `os.preadv` of the same bytes from one flat file
            on the same disk (same thread count), cold (pages dropped with posix_fadvise) and warm;
            plus zarr's own per-timestep read path for reference. Synthetic fp16 tokens at the real
            size: 2 views x 4 layers x 86 tokens x 2048 channels = 2.8 MB per timestep.
images:     random-batch throughput of image batches (64 random timesteps, uint8 frames of 2 views
            x 128 x 128 x 3 = 96 KiB per timestep, the `images` array of `make features IMAGES=1`):
            `cache.reader.ChunkReader(store, "images")` and the whole training batch
            (`TimestepBatches(tokens=False, images=True).batch_at`) against raw `os.preadv` of the
            same bytes from one flat file (same threads), cold (posix_fadvise) and warm; target >= 50%.
extraction: `make features` (pipeline.features.run, encode phase: read + preprocess + forward +
            write) against the bare backbone forward over the same frames, and the store size per
            dtype with int8's error against fp16. Uses the architecture-exact VGGT-1B with random
            weights (no pretrained weights here) unless --backbone names a checkpoint.

    python -m benchmarks.bench_cache [--part reader|images|extraction|all] [--frames 24]
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from cache.dataset import TimestepBatches
from cache.reader import ChunkReader, TokenReader
from cache.store import DemoRef, FeatureStore
from policy.language import LANG_DIM
from common.conventions import ACTION_DIM, PROPRIO_DIM

SHAPE = (2, 4, 86, 2048)  # views, layers, tokens, channels (VGGT-1B, even4, 126 px)
FRAMES = (2, 128, 128, 3)  # views, rows, columns, rgb: the stored frames at BAKU's 128 px


def _drop_cache(paths) -> None:
    for p in paths:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.fsync(fd)
        except OSError:
            pass
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        os.close(fd)


def synthetic_store(root: Path, demos: int, steps: int, flat: Path | None = None) -> FeatureStore:
    """An fp16 store of random tokens at the real size (and, optionally, the same bytes in one flat file)."""
    rng = np.random.default_rng(0)
    refs = [DemoRef(0, "synthetic_demo.hdf5", f"demo_{i}", steps) for i in range(demos)]
    fp = {"suite": "object", "backbone": {"weights": "synthetic"}, "layers": [4, 11, 17, 23], "image_size": 126,
          "views": ["agentview", "wrist"], "dtype": "fp16", "sources": {}, "preprocess": "synthetic"}
    store = FeatureStore.create_or_open(root / "bench.zarr", fp, refs, [{"name": "t", "instruction": "x"}],
                                        np.zeros((1, LANG_DIM), np.float32), SHAPE)
    f = open(flat, "wb") if flat else None
    for i in range(demos):
        x = rng.standard_normal((steps, *SHAPE), dtype=np.float32).astype(np.float16)
        store.write_demo(i, x, rng.uniform(-1, 1, (steps, ACTION_DIM)), rng.standard_normal((steps, PROPRIO_DIM)))
        if f:
            f.write(x.tobytes())
    if f:
        f.close()
    return store


def synthetic_image_store(root: Path, demos: int, steps: int, flat: Path) -> FeatureStore:
    """An image-only store (backbone none) of random uint8 frames, and the same bytes in one flat file."""
    rng = np.random.default_rng(0)
    refs = [DemoRef(0, "synthetic_demo.hdf5", f"demo_{i}", steps) for i in range(demos)]
    fp = {"suite": "object", "backbone": None, "layers": None, "image_size": None, "views": ["agentview", "wrist"],
          "dtype": None, "sources": {}, "preprocess": None,
          "images": {"size": FRAMES[1], "views": ["agentview", "wrist"], "preprocess": "synthetic"}}
    store = FeatureStore.create_or_open(root / "images.zarr", fp, refs, [{"name": "t", "instruction": "x"}],
                                        np.zeros((1, LANG_DIM), np.float32), None)
    with open(flat, "wb") as f:
        for i in range(demos):
            x = rng.integers(0, 256, (steps, *FRAMES), dtype=np.uint8)
            store.write_demo(i, None, rng.uniform(-1, 1, (steps, ACTION_DIM)), rng.standard_normal((steps, PROPRIO_DIM)), images=x)
            f.write(x.tobytes())
    return store


def bench_images(root: Path, demos: int = 16, steps: int = 64, batches: int = 20, batch: int = 64,
                 threads: int = 16, rounds: int = 5) -> dict:
    """ts/s of image batches (median of `rounds` interleaved rounds; each round per path: drop the
    pages, a cold pass over `batches` batches, then the same pass warm). Paths: raw preadv from a flat
    file, one pool task per read and one task per slice of the batch (the limit is the faster);
    ChunkReader; the whole TimestepBatches batch (images + actions, proprio, language)."""
    rng = np.random.default_rng(0)
    flat = root / "flat_images.bin"
    root.mkdir(parents=True, exist_ok=True)
    synthetic_image_store(root, demos, steps, flat)
    chunk = int(np.prod(FRAMES))
    shard_files = [p for p in (root / "images.zarr" / "images").rglob("*") if p.is_file() and p.name != "zarr.json"]
    plan = [(rng.integers(demos, size=batch), rng.integers(steps, size=batch)) for _ in range(batches)]
    store = FeatureStore(root / "images.zarr")
    reader = ChunkReader(store, "images", threads=threads)
    ds = TimestepBatches(store, batch_size=batch, tokens=False, images=True, threads=threads)
    out = np.empty((batch, *FRAMES), np.uint8)
    pool = ThreadPoolExecutor(threads)
    fd = os.open(flat, os.O_RDONLY)
    buf = np.empty((batch, chunk), np.uint8)
    slices = [(j * batch // threads, (j + 1) * batch // threads) for j in range(min(threads, batch))]

    def raw_per_read(d, s):
        offs = ((d * steps + s) * chunk).tolist()
        list(pool.map(lambda b: os.preadv(fd, [memoryview(buf[b])], offs[b]), range(batch)))

    def raw_sliced(d, s):
        offs = ((d * steps + s) * chunk).tolist()

        def part(lh):
            for b in range(*lh):
                os.preadv(fd, [memoryview(buf[b])], offs[b])
        list(pool.map(part, slices))

    paths = {"raw_per_read": raw_per_read, "raw_sliced": raw_sliced,
             "reader": lambda d, s: reader.read(d, s, out=out), "batch": lambda d, s: ds.batch_at(d, s)}
    d0, s0 = plan[0]
    assert np.array_equal(reader.read(d0, s0), np.stack([store.images[int(a), int(b)] for a, b in zip(d0, s0)]))

    def one_pass(step) -> float:
        t = time.perf_counter()
        for d, s in plan:
            step(d, s)
        return batches * batch / (time.perf_counter() - t)

    runs = {f"{name}_{mode}": [] for name in paths for mode in ("cold", "warm")}
    for _ in range(rounds):
        for name, step in paths.items():
            _drop_cache(shard_files + [flat])
            runs[f"{name}_cold"].append(one_pass(step))
            runs[f"{name}_warm"].append(one_pass(step))
    os.close(fd)
    reader.close()
    pool.shutdown()
    res = {k: float(np.median(v)) for k, v in runs.items()}
    for mode in ("cold", "warm"):
        res[f"raw_{mode}"] = max(res[f"raw_per_read_{mode}"], res[f"raw_sliced_{mode}"])
    res["kib_per_timestep"] = chunk / 1024
    res["rounds"] = rounds
    return res


def bench_reader(root: Path, demos: int = 16, steps: int = 64, batches: int = 12, batch: int = 64,
                 threads: int = 16) -> dict:
    rng = np.random.default_rng(0)
    flat = root / "flat.bin"
    root.mkdir(parents=True, exist_ok=True)
    synthetic_store(root, demos, steps, flat)
    chunk = int(np.prod(SHAPE)) * 2
    shard_files = [p for p in (root / "bench.zarr" / "tokens").rglob("*") if p.is_file() and p.name != "zarr.json"]
    plan = [(rng.integers(demos, size=batch), rng.integers(steps, size=batch)) for _ in range(batches)]

    reader = TokenReader(FeatureStore(root / "bench.zarr"), threads=threads)
    out = np.empty((batch, *SHAPE), np.float16)
    pool = ThreadPoolExecutor(threads)
    fd = os.open(flat, os.O_RDONLY)
    buf = np.empty((batch, chunk), np.uint8)

    def ours():
        t = time.perf_counter()
        for d, s in plan:
            reader.read(d, s, out=out)
        return batches * batch / (time.perf_counter() - t)

    def raw():
        t = time.perf_counter()
        for d, s in plan:
            offs = (d * steps + s) * chunk
            list(pool.map(lambda b: os.preadv(fd, [memoryview(buf[b])], int(offs[b])), range(batch)))
        return batches * batch / (time.perf_counter() - t)

    def plain_zarr():
        arr = FeatureStore(root / "bench.zarr").tokens
        t = time.perf_counter()
        for d, s in plan[:2]:
            for b in range(batch):
                arr[int(d[b]), int(s[b])]
        return 2 * batch / (time.perf_counter() - t)

    res = {}
    for mode in ("cold", "warm"):
        for name, fn in (("ours", ours), ("raw", raw)):
            if mode == "cold":
                _drop_cache(shard_files + [flat])
            fn() if mode == "warm" else None  # warm: one pass to fill the page cache first
            res[f"{name}_{mode}"] = fn()
    res["zarr_warm"] = plain_zarr()
    os.close(fd)
    reader.close()
    res["mb_per_timestep"] = chunk / 1e6
    return res


def bench_extraction(root: Path, frames: int, backbone: str) -> dict:
    import torch

    from pipeline.features import FeaturesConfig, run
    from policy.backbones import load_backbone
    from formats.demos import DemoWriter, demo_path
    from sims.suites import get_task

    task = get_task("object", 0)
    rng = np.random.default_rng(0)
    data = root / "demos"
    T = frames
    # A demo with real-looking structure is not needed for timing: random images, correct layout.
    from formats.demos import Demo
    demo = Demo(actions=rng.uniform(-1, 1, (T, ACTION_DIM)), states=np.zeros((T, 110)),
                agentview=rng.integers(0, 255, (T, 128, 128, 3), dtype=np.uint8),
                wrist=rng.integers(0, 255, (T, 128, 128, 3), dtype=np.uint8),
                ee_states=np.zeros((T, 6)), gripper_states=np.zeros((T, 2)))
    with DemoWriter(demo_path(data, task.name), task, image_size=128) as w:
        w.add(demo)
        w.add(demo)
    source = backbone if backbone != "vggt-1b-random" else "random:vggt-1b"
    model = load_backbone(source, "even4", device="cpu", seed=0)
    from policy.preprocess import prepare_views
    x = prepare_views(demo.agentview, demo.wrist)
    batch = 8

    def bare_forward() -> float:
        with torch.inference_mode():
            model(x[:1])  # warm-up
            t = time.perf_counter()
            for _ in range(2):  # the same two demos the pipeline encodes
                for s in range(0, T, batch):
                    model(x[s:s + batch]).float().cpu()
            return time.perf_counter() - t

    res = {"timesteps": 2 * T}
    bare = []
    for dtype in ("fp16", "int8"):  # interleaved with bare passes: machine noise hits both alike
        bare.append(bare_forward())
        r = run(FeaturesConfig(suite="object", data=str(data), backbone=source, dtype=dtype, batch=batch,
                               out=str(root / f"{dtype}.zarr")), progress=False)
        res[f"{dtype}_encode_s"] = r.wall_s
        res[f"{dtype}_bytes_per_timestep"] = FeatureStore(r.path).disk_bytes() / (2 * T)
    bare.append(bare_forward())
    res["bare_forward_s"] = float(np.mean(bare))
    res["bare_forward_range"] = (min(bare), max(bare))
    del model
    a = FeatureStore(root / "fp16.zarr").read_demo_tokens(0)
    b = FeatureStore(root / "int8.zarr").read_demo_tokens(0)
    ra, rb = a.reshape(-1, a.shape[-1]).astype(np.float64), b.reshape(-1, b.shape[-1]).astype(np.float64)
    cos = (ra * rb).sum(1) / np.maximum(np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1), 1e-30)
    res["int8_cosine_vs_fp16"] = float(cos.mean())
    res["int8_rel_l2_vs_fp16"] = float(np.linalg.norm(ra - rb) / np.linalg.norm(ra))
    return res


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--part", default="all", choices=("reader", "images", "extraction", "all"))
    p.add_argument("--frames", type=int, default=16, help="timesteps per demo in the extraction benchmark (2 demos)")
    p.add_argument("--backbone", default="vggt-1b-random", help="vggt-1b-random (architecture-exact, random weights), vggt-tiny or a checkpoint")
    p.add_argument("--dir", default=None, help="scratch folder on the disk to measure (default: a temp dir under ./artifacts)")
    a = p.parse_args(argv)
    base = Path(a.dir) if a.dir else Path(__file__).resolve().parent.parent / "artifacts" / "bench"
    base.mkdir(parents=True, exist_ok=True)
    root = Path(tempfile.mkdtemp(dir=base))
    try:
        if a.part in ("reader", "all"):
            r = bench_reader(root / "reader")
            print(f"reader: {r['mb_per_timestep']:.2f} MB timesteps, batches of 64 random timesteps, 16 threads")
            print("| path | cold ts/s | warm ts/s |\n|---|---|---|")
            print(f"| raw os.preadv, flat file | {r['raw_cold']:.0f} | {r['raw_warm']:.0f} |")
            print(f"| cache.reader.TokenReader | {r['ours_cold']:.0f} ({100 * r['ours_cold'] / r['raw_cold']:.0f}% of raw) "
                  f"| {r['ours_warm']:.0f} ({100 * r['ours_warm'] / r['raw_warm']:.0f}% of raw) |")
            print(f"| zarr, one timestep per call | - | {r['zarr_warm']:.0f} ({100 * r['zarr_warm'] / r['raw_warm']:.0f}% of raw) |")
        if a.part in ("images", "all"):
            r = bench_images(root / "images")
            print(f"images: {r['kib_per_timestep']:.0f} KiB timesteps (2 views x 128 x 128 x 3 uint8), batches of 64 "
                  f"random timesteps, 16 threads, median of {r['rounds']} interleaved rounds; target >= 50% of raw")
            print("| path | cold ts/s | warm ts/s |\n|---|---|---|")
            print(f"| raw os.preadv, flat file, one task per read | {r['raw_per_read_cold']:.0f} | {r['raw_per_read_warm']:.0f} |")
            print(f"| raw os.preadv, flat file, one task per slice | {r['raw_sliced_cold']:.0f} | {r['raw_sliced_warm']:.0f} |")
            for key, label in (("reader", "cache.reader.ChunkReader(store, 'images')"),
                               ("batch", "TimestepBatches(tokens=False, images=True) batch")):
                print(f"| {label} | {r[key + '_cold']:.0f} ({100 * r[key + '_cold'] / r['raw_cold']:.0f}% of raw) "
                      f"| {r[key + '_warm']:.0f} ({100 * r[key + '_warm'] / r['raw_warm']:.0f}% of raw) |")
        if a.part in ("extraction", "all"):
            r = bench_extraction(root / "extraction", a.frames, a.backbone)
            print(f"extraction: {a.backbone}, {r['timesteps']} timesteps (2 demos), batch 8, CPU")
            print(f"| | seconds | ratio to bare forward | bytes/timestep |\n|---|---|---|---|")
            lo, hi = r["bare_forward_range"]
            print(f"| bare backbone forward (mean of 3 interleaved passes, {lo:.1f}-{hi:.1f}) | {r['bare_forward_s']:.1f} | 1.00 | |")
            for dt in ("fp16", "int8"):
                print(f"| make features, {dt} | {r[f'{dt}_encode_s']:.1f} | {r[f'{dt}_encode_s'] / r['bare_forward_s']:.2f} "
                      f"| {r[f'{dt}_bytes_per_timestep']:.0f} |")
            print(f"int8 vs fp16: size {r['int8_bytes_per_timestep'] / r['fp16_bytes_per_timestep']:.2f}x, "
                  f"cosine {r['int8_cosine_vs_fp16']:.5f}, rel. L2 {r['int8_rel_l2_vs_fp16']:.2e}")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
