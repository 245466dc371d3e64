"""Backbone speed: time per timestep (S views at H x W) and achieved GFLOP/s vs the bare matmul rate.

    python -m benchmarks.bench_backbone                 # vggt-tiny + full-size random, CPU fp32/bf16 (+CUDA)
    python -m benchmarks.bench_backbone --quick         # vggt-tiny only
    python -m benchmarks.bench_backbone --load-memory   # also: peak RSS of loading a full checkpoint file

"Bare" = the machine's fastest F.linear rate at the model's own shapes (one trunk block's qkv, proj,
fc1, fc2 on S*P tokens): model GFLOP / that rate is the time the matmuls alone would take. Times are
medians (and fastest) of a few calls: on shared CPUs the spread is large.
FLOPs count matmuls and convs only (2 per multiply-add); see policy.backbones.vggt.gflops_per_timestep.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import torch
import torch.nn.functional as F

from policy.backbones import CONFIGS, load_backbone, random_state_dict, resolve_layers
from policy.backbones.vggt import gflops_per_timestep

# Dense (no sparsity) bf16 tensor-core peaks, TFLOP/s, for the "% of peak" column on CUDA.
GPU_BF16_PEAK_TFLOPS = {"H100 80GB HBM3": 989.4, "H100 SXM": 989.4, "H100 PCIe": 756.0, "H200": 989.4,
                        "H100 NVL": 835.0, "A100": 312.0, "L40S": 362.0, "L4": 121.0}


def sync(device: str):
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def timeit(fn, device: str, iters: int, warmup: int = 1, min_time: float = 0.0) -> tuple[float, float]:
    """(median, fastest) seconds per call. Shared CPUs are noisy: the median is the number to quote."""
    for _ in range(warmup):
        fn()
    sync(device)
    times = []
    start = time.perf_counter()
    while len(times) < iters or time.perf_counter() - start < min_time:
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2], times[0]


def bare_matmul_gflops(cfg, tokens: int, device: str, precision: str) -> float:
    """GFLOP/s of F.linear at one trunk block's shapes (qkv, proj, fc1, fc2) on `tokens` rows."""
    C, hidden = cfg.embed_dim, cfg.mlp_ratio * cfg.embed_dim
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    x = torch.randn(tokens, C, device=device, dtype=dtype)
    h = torch.randn(tokens, hidden, device=device, dtype=dtype)
    w = {name: torch.randn(o, i, device=device, dtype=dtype) * 0.02
         for name, (o, i) in {"qkv": (3 * C, C), "proj": (C, C), "fc1": (hidden, C), "fc2": (C, hidden)}.items()}

    def run():
        F.linear(x, w["qkv"]), F.linear(x, w["proj"]), F.linear(x, w["fc1"]), F.linear(h, w["fc2"])

    flops = 2 * tokens * (3 * C * C + C * C + 2 * C * hidden)
    return flops / timeit(run, device, iters=10, warmup=2, min_time=1.5)[1] / 1e9  # fastest: the hardware's rate


def square_matmul_gflops(n: int, device: str, precision: str) -> float:
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    a, b = torch.randn(n, n, device=device, dtype=dtype), torch.randn(n, n, device=device, dtype=dtype)
    return 2 * n**3 / timeit(lambda: a @ b, device, iters=5, warmup=2, min_time=0.5)[1] / 1e9


def time_model(model, device: str, batch: int, views: int, size: int, iters: int) -> tuple[float, float, float]:
    """(median s, fastest s, GFLOP) of one call on a batch of `batch` timesteps."""
    x = torch.rand(batch, views, 3, size, size, device=device)
    seconds, fastest = timeit(lambda: model(x), device, iters=iters)
    gflop = batch * gflops_per_timestep(model.config, size, size, views, layers_run=max(model.layers) + 1)
    return seconds, fastest, gflop


def report(cfg_name: str, layers: str, precision: str, device: str, batch: int, seconds: float, fastest: float,
           gflop: float, bare: float) -> None:
    rate, best = gflop / seconds, gflop / fastest
    line = (f"{cfg_name:9s} {device:4s} {precision:4s} layers={layers:5s} B={batch:<3d}"
            f"{seconds / batch * 1e3:9.1f} ms/timestep (fastest {fastest / batch * 1e3:.1f})"
            f"{gflop / batch:7.1f} GFLOP/timestep {rate:7.1f} GFLOP/s (fastest {best:.1f} = {best / bare:.0%} of "
            f"bare matmul {bare:.0f} GFLOP/s)")
    if device.startswith("cuda"):
        name = torch.cuda.get_device_name()
        peak = next((v for k, v in GPU_BF16_PEAK_TFLOPS.items() if k in name), None)
        if peak and precision == "bf16":
            line += f"; median = {rate / (peak * 1e3):.1%} of {name} dense bf16 peak"
    print(line, flush=True)


def load_memory_check() -> None:
    """Save a full-size random checkpoint, load it in a fresh process, report peak RSS / weights size."""
    cfg = CONFIGS["vggt-1b"]
    with tempfile.TemporaryDirectory(dir=os.environ.get("TMPDIR")) as tmp:
        path = os.path.join(tmp, "model.pt")
        state = random_state_dict(cfg, seed=0)
        weight_bytes = sum(t.numel() * t.element_size() for t in state.values())
        torch.save(state, path)
        del state
        # VmHWM (peak RSS, anonymous + file-backed pages) of a fresh process; ru_maxrss would be inherited.
        code = (
            "import sys, torch\n"
            "def hwm():\n"
            "    line = next(l for l in open('/proc/self/status') if l.startswith('VmHWM'))\n"
            "    return int(line.split()[1]) * 1024\n"
            "base = hwm()\n"
            "if sys.argv[1] != '-':\n"
            "    from policy.backbones import load_backbone\n"
            "    m = load_backbone(sys.argv[1], device='cpu'); loaded = hwm()\n"
            "    m(torch.rand(1, 2, 3, 126, 126)); print(base, loaded, hwm())\n"
            "else: print(base, base, base)\n"
        )
        t0 = time.perf_counter()
        out = subprocess.run([sys.executable, "-c", code, path], capture_output=True, text=True, check=True)
        elapsed = time.perf_counter() - t0
        base, loaded, forward = (int(v) for v in out.stdout.split())
        print(f"load memory: weights {weight_bytes / 2**30:.2f} GiB; peak RSS above `import torch` "
              f"({base / 2**30:.2f} GiB): after load_backbone {(loaded - base) / 2**30:.2f} GiB "
              f"({(loaded - base) / weight_bytes:.2f}x), after a forward {(forward - base) / 2**30:.2f} GiB "
              f"({(forward - base) / weight_bytes:.2f}x); load + sha256 + forward {elapsed:.1f} s", flush=True)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="vggt-tiny only")
    ap.add_argument("--iters", type=int, default=3, help="timed calls per setting (median reported)")
    ap.add_argument("--size", type=int, default=126)
    ap.add_argument("--views", type=int, default=2)
    ap.add_argument("--gpu-batch", type=int, default=32, help="timesteps per call on CUDA")
    ap.add_argument("--load-memory", action="store_true", help="also measure peak RSS of loading a full checkpoint")
    args = ap.parse_args(argv)

    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    print(f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads; S={args.views} views at "
          f"{args.size}x{args.size}; time per timestep is the median of {args.iters} calls", flush=True)
    configs = ["vggt-tiny"] if args.quick else ["vggt-tiny", "vggt-1b"]
    for device in devices:
        precisions = ["fp32", "bf16"]
        batch = 1 if device == "cpu" else args.gpu_batch
        for cfg_name in configs:
            cfg = CONFIGS[cfg_name]
            P = cfg.patch_start_idx + (args.size // cfg.patch_size) ** 2
            t0 = time.perf_counter()
            model = load_backbone(f"random:{cfg_name}", layers="even4", device=device, precision="fp32")
            print(f"# {cfg_name}: built random weights in {time.perf_counter() - t0:.1f} s", flush=True)
            for precision in precisions:
                if device == "cuda" and precision == "fp32" and cfg_name == "vggt-1b":
                    continue  # on CUDA the default (and the one that matters) is bf16
                model.precision = precision
                bare = bare_matmul_gflops(cfg, batch * args.views * P, device, precision)
                layer_sets = ["even4"]
                if cfg_name == "vggt-1b" and precision == "fp32":
                    layer_sets += ["all", "4"]  # all 24 outputs (same compute), and stopping at layer 4
                results = []
                for layers in layer_sets:
                    model.layers = resolve_layers(layers, cfg)
                    iters = args.iters if cfg_name == "vggt-1b" else max(args.iters, 20)  # tiny is cheap
                    results.append((layers, *time_model(model, device, batch, args.views, args.size, iters)))
                # measured before and after: the better of the two (a busy neighbour only slows things down)
                bare = max(bare, bare_matmul_gflops(cfg, batch * args.views * P, device, precision))
                for layers, seconds, fastest, gflop in results:
                    report(cfg_name, layers, precision, device, batch, seconds, fastest, gflop, bare)
            del model
        for precision in ("fp32", "bf16"):
            n = 2048 if device == "cpu" else 8192
            print(f"# {device} square {n}x{n} matmul {precision}: {square_matmul_gflops(n, device, precision):.0f} "
                  f"GFLOP/s", flush=True)
    if args.load_memory:
        load_memory_check()


if __name__ == "__main__":
    main()
