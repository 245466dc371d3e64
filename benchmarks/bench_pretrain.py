"""`make bench-pretrain`: one pretraining step (policy/backbones/pretrain_run.py) against this CPU's ceiling.

For each precision (fp32, bf16 autocast) and config: the step's FLOPs (torch's FlopCounterMode: matmuls
and convolutions, forward and backward, aggregator and heads), seconds per step (median of --steps after
one warm-up, synthetic sets of the real shapes: 126 px, 4 views), images/s, GFLOP/s and that as a fraction
of a bare fp32 matmul on the same threads (bench_train's ceiling), and what STEPS=3000 costs at that rate.

    python -m benchmarks.bench_pretrain [--config vggt-s] [--batch 4] [--steps 3]
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from benchmarks.bench_train import _matmul_flops


def synthetic_sets(n: int, views: int = 4, size: int = 126, n_classes: int = 87):
    """Sets of the real shapes and plausible values (cameras looking at a plane 1-2 m away)."""
    from policy.backbones.pretrain_run import Sets
    rng = np.random.default_rng(0)
    K = np.array([[152.1, 0, 63.0], [0, 152.1, 63.0], [0, 0, 1]], np.float32)
    T = np.tile(np.eye(4, dtype=np.float32), (n, views, 1, 1))
    T[..., :3, 3] = rng.normal(0, 0.3, (n, views, 3))
    return Sets(rng.integers(0, 255, (n, views, size, size, 3), dtype=np.uint8),
                rng.uniform(1.0, 2.0, (n, views, size, size)).astype(np.float16),
                rng.integers(0, n_classes, (n, views, size, size), dtype=np.uint8),
                np.tile(K, (n, views, 1, 1)), T, np.arange(n), np.full((n, views), "v"), "synthetic",
                tuple(f"c{i}" for i in range(n_classes)))


def step_once(model, opt, sets, idx, spec):
    from policy.backbones.pretrain_run import autocast, batch_tensors
    from policy.backbones.pretraining import total_loss
    images, target = batch_tensors(sets, idx, spec.n_classes, model.cfg.patch_size)
    with autocast(spec.precision):
        out = model(images)
    loss, _ = total_loss(out, target, spec.seg_weight)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def bench(config: str, batch: int, steps: int, run_steps: int = 3000) -> None:
    from torch.utils.flop_counter import FlopCounterMode

    from policy.backbones.pretrain_run import PretrainSpec, build_model
    sets = synthetic_sets(2 * batch)
    ceiling = _matmul_flops()
    print(f"pretraining step, {config}, batch {batch} sets x 4 views at 126 px, {torch.get_num_threads()} threads; "
          f"bare fp32 matmul {ceiling / 1e9:.0f} GFLOP/s:")
    print(f"| precision | GFLOP/step | s/step | images/s | GFLOP/s | of the matmul ceiling | {run_steps} steps |")
    print("|---|---|---|---|---|---|---|")
    for precision in ("fp32", "bf16"):
        spec = PretrainSpec(config=config, batch=batch, precision=precision, n_classes=87)
        model = build_model(spec)
        opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
        idx = np.arange(batch)
        with FlopCounterMode(display=False) as counter:
            step_once(model, opt, sets, idx, spec)
        flops = float(counter.get_total_flops())
        times = []
        for _ in range(steps):
            t = time.perf_counter()
            step_once(model, opt, sets, idx, spec)
            times.append(time.perf_counter() - t)
        s = statistics.median(times)
        print(f"| {precision} | {flops / 1e9:.1f} | {s:.2f} | {batch * 4 / s:.1f} | {flops / s / 1e9:.0f} | "
              f"{flops / s / ceiling:.2f} | {run_steps * s / 3600:.1f} h |")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="make bench-pretrain", description=__doc__.split("\n")[0])
    p.add_argument("--config", default="vggt-s")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--steps", type=int, default=3)
    a = p.parse_args(argv)
    bench(a.config, a.batch, a.steps)


if __name__ == "__main__":
    main()
