"""Evaluation throughput: environment steps per second with N worker processes against one worker
(target: at least 0.8 x N x one worker while CPU cores are free), and the per-step time breakdown.

Builds a tiny pipeline on the spot (a recorded rollout -> vggt-tiny features -> a few training
steps: random weights, a smoke policy) so that the numbers measure the loop, not the policy.

With `--policies geoaware,baku,evo0,blind` (default: geoaware only), also the per-step breakdown of each
policy with one worker (BAKU: frames resized and its ResNet encoder; Evo-0: both, plus the backbone's
final layer; blind: nothing rendered).

    python -m benchmarks.bench_eval [--workers 2[,3]] [--episodes 4] [--max-steps 40] [--policies geoaware,baku,evo0,blind]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _tiny_checkpoint(root: Path) -> Path:
    from pipeline.features import FeaturesConfig, run
    from policy.training import TrainConfig, train
    from formats.demos import DemoWriter, demo_path
    from sims.libero.env import LiberoEnv
    from sims.libero.record import Recorder
    rng = np.random.default_rng(0)
    with LiberoEnv("object", 0) as env:
        with DemoWriter(demo_path(root / "demos", env.task.name), env.task, image_size=128) as w:
            for k in range(2):
                obs = env.reset(k)
                rec = Recorder(env)
                rec.start(obs)
                for _ in range(10):
                    a = np.r_[rng.uniform(-0.5, 0.5, 6), -1.0]
                    rec.add(obs, a)
                    obs, _, _ = env.step(a)
                w.add(rec.demo())
    store = run(FeaturesConfig(suite="object", data=str(root / "demos"), backbone="vggt-tiny",
                               out=str(root / "tiny.zarr")), progress=False).path
    return train(TrainConfig(steps=2, batch=4), store, root / "runs" / "bench",
                 progress=False)


def _policy_checkpoint(root: Path, policy: str) -> Path:
    """A 2-step run of `policy` on the demos _tiny_checkpoint wrote. Its store: tiny.zarr (vggt-tiny tokens)
    for GeoAware and the blind control; BAKU a 128 px frames store (no backbone); Evo-0, as in the paper
    plan (pipeline/experiment.py), vggt-tiny's final layer (`last1`) plus the frames."""
    from pipeline.features import FeaturesConfig, run
    from policy.training import TrainConfig, train
    if policy == "geoaware":
        return root / "runs" / "bench" / "last.pt"
    store = root / "tiny.zarr"
    if policy == "baku":
        store = run(FeaturesConfig(suite="object", data=str(root / "demos"), backbone="none", images=True,
                                   out=str(root / "frames.zarr")), progress=False).path
    elif policy == "evo0":
        store = run(FeaturesConfig(suite="object", data=str(root / "demos"), backbone="vggt-tiny", layers="last1",
                                   images=True, out=str(root / "evo0.zarr")), progress=False).path
    return train(TrainConfig(steps=2, batch=4, policy=policy), store, root / "runs" / f"bench_{policy}", progress=False)


def _throughput(ckpt: Path, a, workers: int, loop: str) -> tuple[float, dict]:
    """Env steps per second of one evaluation and its per-step breakdown. `lockstep` replaces the pool's
    `ready` (the workers that have replied) by every running worker: the loop waits for the slowest."""
    from pipeline.eval import EvalConfig, evaluate
    from sims.pool import SimPool
    ready = SimPool.ready
    if loop == "lockstep":
        SimPool.ready = lambda self, busy: sorted(busy)
    try:
        t = time.perf_counter()
        out = evaluate(EvalConfig(suite="object", ckpt=str(ckpt), views="original", episodes=a.episodes,
                                  max_steps=a.max_steps, workers=workers, name=f"w{workers}_{loop}"), progress=False)
        wall = time.perf_counter() - t
    finally:
        SimPool.ready = ready
    eps = json.loads((out / "eval.json").read_text())
    steps = sum(e["steps"] for e in eps["episodes"].values())
    return steps / wall, eps["meta"]["timing"]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workers", type=lambda v: [int(x) for x in v.split(",")], default=[os.cpu_count() or 2],
                   help="worker counts to compare with one worker, comma-separated (e.g. 2,3)")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--max-steps", type=int, default=40)
    p.add_argument("--policies", default="geoaware", help="policies whose 1-worker step breakdown to print")
    a = p.parse_args(argv)
    from pipeline.eval import EvalConfig, evaluate
    base = ROOT / "artifacts" / "bench"
    base.mkdir(parents=True, exist_ok=True)
    root = Path(tempfile.mkdtemp(dir=base))
    try:
        ckpt = _tiny_checkpoint(root)
        rows = {}
        for n in sorted({1, *a.workers}):
            for loop in (("ready",) if n == 1 else ("lockstep", "ready")):
                rows[n, loop] = _throughput(ckpt, a, n, loop)
        one = rows[1, "ready"][0]
        print(f"\neval throughput, LIBERO-Object task 0, {a.episodes} episodes x {a.max_steps} steps, 2 cams 128 px, "
              f"vggt-tiny (random weights), {os.cpu_count()} CPU cores; loop `ready` (eval's: act on the workers "
              f"that replied, one query each) against `lockstep` (wait for every worker first)")
        print("| workers | loop | env steps/s | vs N x one worker | vs lockstep |\n|---|---|---|---|---|")
        for (n, loop), (sps, _) in rows.items():
            lock = rows.get((n, "lockstep"), (sps,))[0]
            print(f"| {n} | {loop} | {sps:.2f} | {sps / (n * one):.2f} | {sps / lock:.2f} |")
        print("per-step breakdown, 1 worker: " + ", ".join(f"{k} {1e3 * v:.1f} ms" for k, v in rows[1, "ready"][1].items()))
        timing1 = rows[1, "ready"][1]
        policies = [x.strip() for x in a.policies.split(",") if x.strip()]
        if policies != ["geoaware"]:
            print("\nper-step breakdown per policy, 1 worker (ms):")
            print("| policy | " + " | ".join(timing1) + " |\n|" + "---|" * (len(timing1) + 1))
            for pol in policies:
                out = evaluate(EvalConfig(suite="object", ckpt=str(_policy_checkpoint(root, pol)), views="original",
                                          episodes=a.episodes, max_steps=a.max_steps, workers=1, name=f"p_{pol}"),
                               progress=False)
                timing = json.loads((out / "eval.json").read_text())["meta"]["timing"]
                print(f"| {pol} | " + " | ".join(f"{1e3 * timing.get(k, float('nan')):.1f}" for k in timing1) + " |")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
