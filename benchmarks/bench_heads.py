"""Action-head cost: head=vqbet against head=mlp in the full GeoAware policy (ratios in one run).

train step:   forward + backward + AdamW step of the whole policy (stage 2 for VQ-BeT: its VQ-VAE is
              frozen, the targets are encoded by it in every step), default training sizes.
action query: policy.predict at batch 1 (one environment) and batch 8 (eight eval workers batched).
stage 1:      one VQ-VAE step (vqvae_loss + backward + Adam) on the batch's chunks, VQ-BeT only.
Synthetic float32 tokens shaped as a vggt-tiny store gives them (2 views x 4 layers x 86 tokens x
128 channels, 126 px); policy sizes from TrainConfig's defaults. Repeats interleave the two heads;
each cell is the median over repeats of the mean over `--iters` calls.

    python -m benchmarks.bench_heads [--repeats 5] [--batch 64] [--iters 3]
"""
from __future__ import annotations

import argparse
import statistics
import time
from types import SimpleNamespace

import torch

from policy.training import TrainConfig, make_optimizer, policy_config
from policy.factory import build_policy

V, L, P, C = 2, 4, 86, 128  # vggt-tiny: out_dim 2 x 64, 1 camera + 4 register + 9 x 9 patch tokens at 126 px


def batch_of(n: int, g: torch.Generator) -> dict:
    return {"tokens": torch.randn(n, V, L, P, C, generator=g), "lang": torch.randn(n, 384, generator=g),
            "proprio": torch.randn(n, 8, generator=g), "actions": torch.rand(n, 10, 7, generator=g) * 2 - 1,
            "mask": torch.ones(n, 10, dtype=torch.bool)}


def build(head: str, batch: dict) -> tuple[torch.nn.Module, torch.optim.Optimizer]:
    cfg = TrainConfig(head=head)
    torch.manual_seed(0)
    model = build_policy(policy_config(cfg, SimpleNamespace(V=V, C=C, L=L))).train()
    if getattr(model.head, "needs_stage1", False):
        loss, _ = model.head.vqvae_loss(batch["actions"], batch["mask"])  # one stage-1 step, then frozen
        loss.backward()
        model.head.freeze_vqvae()
    return model, make_optimizer(model, cfg)


def timed(fn, iters: int) -> float:
    t = time.perf_counter()
    for _ in range(iters):
        fn()
    return (time.perf_counter() - t) / iters


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--iters", type=int, default=3, help="calls per repeat (x10 for the action queries)")
    a = p.parse_args(argv)
    g = torch.Generator().manual_seed(0)
    train_batch = batch_of(a.batch, g)
    queries = {n: batch_of(n, g) for n in (1, 8)}
    heads = ("mlp", "vqbet")
    models = {h: build(h, train_batch) for h in heads}

    def train_step(h):
        model, opt = models[h]
        model.train()
        loss, _ = model(train_batch)
        opt.zero_grad()
        loss.backward()
        opt.step()

    def query(h, n):
        model = models[h][0].eval()
        q = queries[n]
        model.predict(q)

    stage1 = VQBeTStage1(models["vqbet"][0].head.cfg, train_batch)
    cases = {"train step": (lambda h: train_step(h), a.iters),
             "action query, batch 1": (lambda h: query(h, 1), 10 * a.iters),
             "action query, batch 8": (lambda h: query(h, 8), 10 * a.iters)}
    times = {(c, h): [] for c in cases for h in heads}
    stage1_times = []
    for fn, _ in cases.values():  # warm-up
        for h in heads:
            fn(h)
    stage1.step()
    for _ in range(a.repeats):
        for c, (fn, iters) in cases.items():
            for h in heads:
                times[c, h].append(timed(lambda: fn(h), iters))
        stage1_times.append(timed(stage1.step, a.iters))

    med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    print(f"action heads, GeoAware policy at the default training sizes, CPU ({torch.get_num_threads()} threads), "
          f"train batch {a.batch}, {a.repeats} interleaved repeats, median:")
    print("| measurement | mlp ms | vqbet ms | vqbet / mlp |\n|---|---|---|---|")
    for c in cases:
        print(f"| {c} | {med[c, 'mlp']:.1f} | {med[c, 'vqbet']:.1f} | {med[c, 'vqbet'] / med[c, 'mlp']:.2f} |")
    s1 = statistics.median(stage1_times) * 1e3
    print(f"| stage 1: VQ-VAE step (vqbet only), batch {a.batch} | - | {s1:.1f} | "
          f"{s1 / med['train step', 'mlp']:.2f} of an mlp train step |")


class VQBeTStage1:
    """A separate, untrained VQ-BeT head for timing stage-1 steps (its VQ-VAE + Adam)."""

    def __init__(self, cfg, batch: dict):
        from policy.vqbet import VQBeTHead
        torch.manual_seed(0)
        self.head = VQBeTHead(cfg).train()
        self.opt = torch.optim.Adam(self.head.vqvae_parameters(), lr=1e-3, weight_decay=1e-4)
        self.chunks, self.mask = batch["actions"], batch["mask"]

    def step(self) -> None:
        loss, _ = self.head.vqvae_loss(self.chunks, self.mask)
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()


if __name__ == "__main__":
    main()
