"""Trainer benchmarks (ratios in one run, this machine):

loader:   train step time reading batches from the zarr store (prefetched, as `make train` does)
          against the same batches already in memory: the loader must not be the bottleneck (<= 1.2x).
cache:    the same step with the frozen backbone run live on the batch's images, i.e. what the cache
          saves. The live backbone cost is measured on a few timesteps and scaled to the batch (on the
          CPU its time is linear in timesteps).
memory:   peak RSS of a short training run on a small and on a 4x larger store (must not grow).
policies: train step per policy (GeoAware, BAKU, Evo-0 BAKU, blind; MLP head) at `--policy-batch`
          (default 64, the paper's) on in-memory batches, as a ratio to the GeoAware step; and BAKU's
          step with bf16 autocast against fp32 (is bf16 faster on this CPU?).
wait:     OpenMP wait policy (sims/threads.py): the blind and the GeoAware step at the learn-check's size
          (vggt-tiny tokens, 2 x 4 x 86 x 128, batch 64) in a child process with OMP_WAIT_POLICY=PASSIVE
          (every process here), with libgomp's default (spin, then sleep), with a short spin
          (GOMP_SPINCOUNT=10000) and with 1 thread, each alone and beside one busy process; ratios to PASSIVE.
roofline: BAKU's train step (the learn-check's recipe: 64 px, batch 32; the paper's: 128 px, batch 64) against
          this CPU's own ceiling: the step's FLOPs (torch's FlopCounterMode: convolutions and matmuls, forward and
          backward) over its time, as a fraction of a bare fp32 matmul's FLOP/s in the same process; and what a
          run of --roofline-steps such steps costs at the measured rate.
Synthetic fp16 tokens at the real size (2 x 4 x 86 x 2048; Evo-0: the final layer, 2 x 1 x 86 x 2048),
128 px uint8 frames, full-size policies.

    python -m benchmarks.bench_train [--part all|loader|policies|wait|roofline] [--batch 16] [--steps 6] [--policy-batch 64]
"""
from __future__ import annotations

import argparse
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.bench_cache import synthetic_store
from cache.dataset import Prefetcher, TimestepBatches, to_torch
from policy.language import LANG_DIM
from common.conventions import ACTION_DIM, PROPRIO_DIM

ROOT = Path(__file__).resolve().parent.parent


def _model_and_batches(store_path: Path, batch: int, policy: str):
    """A policy in train mode, its optimizer and its store's batches, as `make train` builds them."""
    from policy.training import TrainConfig, make_optimizer, policy_config
    from cache.store import FeatureStore
    from policy.factory import build_policy
    store = FeatureStore(store_path)
    torch.manual_seed(0)
    cfg = TrainConfig(batch=batch, policy=policy)
    model = build_policy(policy_config(cfg, store)).train()
    data = TimestepBatches(store, batch_size=batch, chunk=10, seed=0, tokens="tokens" in model.obs_keys,
                           images="images" in model.obs_keys)
    return model, make_optimizer(model, cfg), data


def _train_steps(store_path: Path, batch: int, steps: int, in_memory: bool, policy: str = "geoaware",
                 bf16: bool = False) -> float:
    model, opt, data = _model_and_batches(store_path, batch, policy)
    cached = [data.batch(s) for s in range(steps + 1)] if in_memory else None
    source = (lambda s: cached[s]) if in_memory else None
    pre = None if in_memory else Prefetcher(data.batch, 0, steps + 1)

    def one(s):
        b = to_torch(source(s) if in_memory else pre.get(s))
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss, _ = model(b)
        opt.zero_grad()
        loss.backward()
        opt.step()

    one(0)  # warm-up
    t = time.perf_counter()
    for s in range(1, steps + 1):
        one(s)
    return (time.perf_counter() - t) / steps


def _live_backbone_per_timestep(n: int = 2) -> float:
    from policy.backbones import load_backbone
    model = load_backbone("random:vggt-1b", "even4", device="cpu")
    x = torch.rand(n, 2, 3, 126, 126)
    with torch.inference_mode():
        model(x[:1])
        t = time.perf_counter()
        model(x)
    return (time.perf_counter() - t) / n


def synthetic_policy_store(root: Path, demos: int, steps: int, layers: list[int] | None, images: bool, dim: int = 2048,
                           size: int = 128):
    """A store of random tokens of `layers` (None: none; width `dim`) and / or random `size` px frames."""
    from cache.store import DemoRef, FeatureStore
    frames = (2, size, size, 3)
    rng = np.random.default_rng(0)
    refs = [DemoRef(0, "synthetic_demo.hdf5", f"demo_{i}", steps) for i in range(demos)]
    shape = (2, len(layers), 86, dim) if layers else None
    fp = {"suite": "object", "backbone": {"weights": "synthetic"} if layers else None, "layers": layers,
          "image_size": 126 if layers else None, "views": ["agentview", "wrist"], "dtype": "fp16" if layers else None,
          "sources": {}, "preprocess": "synthetic" if layers else None}
    if images:
        fp["images"] = {"size": size, "views": ["agentview", "wrist"], "preprocess": "synthetic"}
    name = ("tokens" if layers else "") + ("images" if images else "") + (f"{dim}" if dim != 2048 else "") + (
        f"_{size}px" if images and size != 128 else "")
    store = FeatureStore.create_or_open(root / f"{name}.zarr", fp, refs, [{"name": "t", "instruction": "x"}],
                                        np.zeros((1, LANG_DIM), np.float32), shape)
    for i in range(demos):
        x = rng.standard_normal((steps, *shape), dtype=np.float32).astype(np.float16) if layers else None
        im = rng.integers(0, 256, (steps, *frames), dtype=np.uint8) if images else None
        store.write_demo(i, x, rng.uniform(-1, 1, (steps, ACTION_DIM)), rng.standard_normal((steps, PROPRIO_DIM)), images=im)
    return store.path


def bench_policies(root: Path, batch: int, steps: int) -> None:
    tokens = synthetic_policy_store(root, 4, 32, [4, 11, 17, 23], False)
    frames = synthetic_policy_store(root, 4, 32, None, True)
    evo = synthetic_policy_store(root, 4, 32, [23], True)
    t = {"geoaware": _train_steps(tokens, batch, steps, True, "geoaware"),
         "blind": _train_steps(tokens, batch, steps, True, "blind"),
         "baku": _train_steps(frames, batch, steps, True, "baku"),
         "evo0": _train_steps(evo, batch, steps, True, "evo0")}
    bf16 = _train_steps(frames, batch, steps, True, "baku", bf16=True)
    print(f"train step per policy, batch {batch}, in-memory batches, CPU ({torch.get_num_threads()} threads), {steps} steps:")
    print("| policy | s/step | ratio to GeoAware |\n|---|---|---|")
    for k, v in t.items():
        print(f"| {k} | {v:.3f} | {v / t['geoaware']:.2f} |")
    print(f"| baku, bf16 autocast | {bf16:.3f} | {bf16 / t['geoaware']:.2f} (bf16 / fp32 = {bf16 / t['baku']:.2f}) |")


def _matmul_flops(n: int = 4096, k: int = 512, reps: int = 30) -> float:
    """FLOP/s of a bare fp32 [n, k] @ [k, k] matmul on this process's threads: the ceiling a step is held to."""
    a, w = torch.randn(n, k), torch.randn(k, k)
    for _ in range(3):
        a @ w
    t = time.perf_counter()
    for _ in range(reps):
        a @ w
    return 2 * n * k * k * reps / (time.perf_counter() - t)


def _step_flops(store_path: Path, batch: int, policy: str) -> float:
    """FLOPs of one training step's forward and backward (FlopCounterMode: convolutions and matmuls)."""
    from torch.utils.flop_counter import FlopCounterMode
    model, _, data = _model_and_batches(store_path, batch, policy)
    with FlopCounterMode(display=False) as counter:
        loss, _ = model(to_torch(data.batch(0)))
        loss.backward()
    return float(counter.get_total_flops())


def bench_roofline(root: Path, steps: int, run_steps: int) -> None:
    recipes = {"learn-check (64 px, batch 32)": (64, 32), "paper (128 px, batch 64)": (128, 64)}
    ceiling = _matmul_flops()
    print(f"BAKU train step against this CPU's ceiling ({torch.get_num_threads()} threads; bare fp32 matmul "
          f"{ceiling / 1e9:.0f} GFLOP/s), in-memory batches, {steps} steps:")
    print(f"| recipe | GFLOP/step | s/step | GFLOP/s | of the matmul ceiling | {run_steps} steps |\n|---|---|---|---|---|---|")
    for label, (size, batch) in recipes.items():
        store = synthetic_policy_store(root, 4, 32, None, True, size=size)
        flops = _step_flops(store, batch, "baku")
        t = _train_steps(store, batch, steps, True, "baku")
        print(f"| {label} | {flops / 1e9:.1f} | {t:.3f} | {flops / t / 1e9:.0f} | {flops / t / ceiling:.2f} | "
              f"{run_steps * t / 3600:.1f} h |")


def _wait_child(spec: str) -> None:
    """`policy,store,batch,steps`: one step time (s) on stdout, in this process's OpenMP wait policy."""
    policy, store, batch, steps = spec.split(",")
    print(_train_steps(Path(store), int(batch), int(steps), True, policy))


def bench_wait(root: Path, batch: int, steps: int) -> None:
    import os

    from sims.threads import CHOSEN, WAIT, spinning_environ
    store = synthetic_policy_store(root, 4, 32, [0, 1, 2, 3], False, dim=128)   # vggt-tiny's token width
    passive = {**os.environ, WAIT: "PASSIVE", CHOSEN: "passive", "OMP_NUM_THREADS": str(torch.get_num_threads())}
    spin = spinning_environ(passive)
    envs = {"PASSIVE": passive, "spin (libgomp default)": spin, "GOMP_SPINCOUNT=10000": {**spin, "GOMP_SPINCOUNT": "10000"},
            "1 thread": {**passive, "OMP_NUM_THREADS": "1"}}

    def step(policy: str, env: dict) -> float:
        out = subprocess.run([sys.executable, "-m", "benchmarks.bench_train", "--wait-child",
                              f"{policy},{store},{batch},{steps}"], cwd=ROOT, env=env, capture_output=True, text=True,
                             check=True).stdout.split()
        return float(out[-1])

    t = {}
    for beside in (False, True):
        busy = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if beside else None
        try:
            for policy in ("blind", "geoaware"):
                for label, env in envs.items():
                    t[beside, policy, label] = step(policy, env)
        finally:
            if busy is not None:
                busy.kill()
                busy.wait()
    print(f"OpenMP wait policy: train step at batch {batch}, vggt-tiny tokens, {passive['OMP_NUM_THREADS']} threads, "
          f"{steps} steps, in-memory batches ({os.cpu_count()} CPU cores):")
    print("| policy | case | " + " | ".join(f"{k} s/step (/ PASSIVE)" for k in envs) + " |\n|---|---|" + "---|" * len(envs))
    for beside in (False, True):
        for policy in ("blind", "geoaware"):
            a = t[beside, policy, "PASSIVE"]
            print(f"| {policy} | {'beside one busy process' if beside else 'alone'} | "
                  + " | ".join(f"{t[beside, policy, k]:.3f} ({t[beside, policy, k] / a:.2f})" for k in envs) + " |")


def _rss_child(store: str, batch: int) -> None:
    _train_steps(Path(store), batch, 3, in_memory=False)
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--part", default="all", choices=("all", "loader", "policies", "wait", "roofline"))
    p.add_argument("--policy-batch", type=int, default=64)
    p.add_argument("--policy-steps", type=int, default=3)
    p.add_argument("--wait-steps", type=int, default=30)
    p.add_argument("--roofline-steps", type=int, default=50000, help="run length the roofline part projects (h)")
    p.add_argument("--rss-child", default=None, help=argparse.SUPPRESS)
    p.add_argument("--wait-child", default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.rss_child:
        return _rss_child(a.rss_child, a.batch)
    if a.wait_child:
        return _wait_child(a.wait_child)
    base = ROOT / "artifacts" / "bench"
    base.mkdir(parents=True, exist_ok=True)
    root = Path(tempfile.mkdtemp(dir=base))
    try:
        if a.part in ("all", "wait"):
            bench_wait(root, a.policy_batch, a.wait_steps)
        if a.part in ("all", "policies"):
            bench_policies(root, a.policy_batch, a.policy_steps)
        if a.part in ("all", "roofline"):
            bench_roofline(root, a.policy_steps, a.roofline_steps)
        if a.part in ("policies", "wait", "roofline"):
            return
        small = synthetic_store(root / "small", demos=4, steps=32).path
        large = synthetic_store(root / "large", demos=16, steps=32).path
        rss = {}  # first: Linux keeps a process's peak RSS across exec, so spawn before loading big models
        for name, s in (("small", small), ("large", large)):
            out = subprocess.run([sys.executable, "-m", "benchmarks.bench_train", "--rss-child", str(s), "--batch", str(a.batch)],
                                 cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
            rss[name] = int(out[-1]) / 1024
        t_store = _train_steps(large, a.batch, a.steps, in_memory=False)
        t_mem = _train_steps(large, a.batch, a.steps, in_memory=True)
        t_live = _live_backbone_per_timestep()
        print(f"train step, batch {a.batch}, full-size policy, CPU ({torch.get_num_threads()} threads), {a.steps} steps:")
        print("| case | s/step | ratio |\n|---|---|---|")
        print(f"| batches in memory | {t_mem:.3f} | 1.00 |")
        print(f"| batches from the zarr store (prefetched) | {t_store:.3f} | {t_store / t_mem:.2f} |")
        live = t_mem + a.batch * t_live
        print(f"| backbone live on the batch (VGGT-1B random, {t_live:.2f} s/timestep x {a.batch}) | {live:.1f} | {live / t_mem:.0f} |")
        print(f"peak RSS: store of 4 demos {rss['small']:.0f} MiB, 16 demos {rss['large']:.0f} MiB "
              f"({rss['large'] / rss['small']:.2f}x)")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
