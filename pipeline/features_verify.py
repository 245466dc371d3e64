"""`make features-verify STORE=<path>` (or SUITE=.. to check every store of a suite).

Reports per store: demos complete, timesteps, bytes on disk, bytes per timestep, and a fidelity
check: a sample of timesteps is recomputed with the recorded backbone (float32) and compared with
what the store serves, as cosine similarity per token and relative L2 error; for int8 and bf16
stores also against the fp16 rounding of the same tokens. A store with frames (IMAGES=1) has the same
sample's frames recomputed from the demo files with the shared resize (policy_frames) and compared
byte for byte: `frames equal` is the fraction of sampled frames that are identical.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from cache.dataset import TimestepBatches, to_torch
from cache.store import FeatureStore
from formats.demos import DemoFile

from .config import parse
from policy.preprocess import prepare_views

from .paths import demos_dir, suite_stores


@dataclass
class VerifyConfig:
    """Check a feature store: completeness, size, and numerical fidelity on a sample."""
    store: str | None = field(default=None, metadata={"help": "store path (default: every store of --suite)"})
    suite: str = field(default="object", metadata={"help": "suite whose stores to check when --store is not given"})
    data: str | None = field(default=None, metadata={"help": "demo folder for the fidelity sample (default $ARTIFACTS/demos/<suite>)"})
    backbone: str | None = field(default=None, metadata={"help": "checkpoint path of the real weights for the sample (default: vggt-1b from the hub cache; random weights are rebuilt from the fingerprint; an oracle store re-renders the demos' states)"})
    sample: int = field(default=8, metadata={"help": "timesteps to recompute (0 = skip the fidelity check)"})
    artifacts: str | None = field(default=None, metadata={"help": "data root"})


def _metrics(ref: np.ndarray, got: np.ndarray) -> tuple[float, float]:
    """Mean per-token cosine and relative L2 error, ref/got [N, V, L, P, C]."""
    r = ref.reshape(-1, ref.shape[-1]).astype(np.float64)
    g = got.reshape(-1, got.shape[-1]).astype(np.float64)
    cos = (r * g).sum(1) / np.maximum(np.linalg.norm(r, axis=1) * np.linalg.norm(g, axis=1), 1e-30)
    return float(cos.mean()), float(np.linalg.norm(r - g) / max(np.linalg.norm(r), 1e-30))


def verify(path: Path, cfg: VerifyConfig) -> dict:
    s = FeatureStore(path)
    done = s.done_flags()
    steps = int(s.lengths[done].sum())
    disk = s.disk_bytes()
    rep = {"store": str(path), "dtype": s.dtype, "demos_done": int(done.sum()), "demos": len(done),
           "timesteps": steps, "disk_bytes": disk, "bytes_per_timestep": disk / max(steps, 1),
           "nominal_bytes_per_timestep": s.bytes_per_timestep}
    if not (cfg.sample and done.any()):
        return rep
    data = Path(cfg.data) if cfg.data else demos_dir(s.fingerprint["suite"], cfg.artifacts)
    batches = TimestepBatches(s, demos=np.flatnonzero(done), batch_size=cfg.sample, seed=1234,
                              tokens=s.has_tokens, images=s.has_images)
    demos, ts = batches.sample(0)
    raw, states = [], []
    for d, t in zip(demos, ts):
        ref = s.demos[int(d)]
        with DemoFile(data / ref.file) as df:
            demo = df.demo(ref.key)
        raw.append((demo.agentview[t], demo.wrist[t]))
        states.append((s.tasks[ref.task_index], demo.states[t]))
    if s.has_images:
        from cache.reader import ChunkReader
        from policy.preprocess import policy_frames
        stored = ChunkReader(s, "images", threads=2).read(np.asarray(demos), np.asarray(ts))
        fresh_frames = np.stack([policy_frames(a[None], w[None], s.image_size)[0] for a, w in raw])
        equal = [bool(np.array_equal(x, y)) for x, y in zip(stored, fresh_frames)]
        rep["frames_equal"] = float(np.mean(equal))
        rep["frames_max_abs_diff"] = int(np.abs(stored.astype(np.int16) - fresh_frames.astype(np.int16)).max())
    if s.has_tokens:   # an image-only store has no tokens to recompute
        from policy.backbones import backbone_from_fingerprint
        model = backbone_from_fingerprint(s.fingerprint["backbone"], s.fingerprint["layers"], source=cfg.backbone,
                                          device="cpu", precision="fp32")
        served = to_torch(batches.batch_at(demos, ts))["tokens"].numpy()
        if getattr(model, "is_oracle", False):   # the oracle re-renders the stored states' geometry
            from .features import OracleRenderer
            renderer = OracleRenderer(s.fingerprint["suite"], s.fingerprint["image_size"], s.fingerprint["source_image_size"])
            try:
                fresh = np.concatenate([renderer.tokens(task, state[None]) for task, state in states])
            finally:
                renderer.close()
        else:
            frames = [prepare_views(a, w, s.fingerprint["image_size"]) for a, w in raw]
            with torch.inference_mode():
                fresh = model(torch.stack(frames)).float().numpy()
        rep["cosine_vs_fp32"], rep["rel_l2_vs_fp32"] = _metrics(fresh, served)
        if s.dtype != "fp16":
            rep["cosine_vs_fp16"], rep["rel_l2_vs_fp16"] = _metrics(fresh.astype(np.float16).astype(np.float32), served)
    return rep


def main(argv: list[str] | None = None) -> None:
    cfg = parse(VerifyConfig, argv, prog="make features-verify")
    if cfg.store:
        stores = [Path(cfg.store)]
    else:
        stores = suite_stores(cfg.suite, cfg.artifacts)
        if not stores:
            raise FileNotFoundError(f"no feature stores for suite {cfg.suite!r} under {cfg.artifacts or '$ARTIFACTS'}/features; "
                                    f"run `make features SUITE={cfg.suite}` first")
    print("| store | dtype | demos done | timesteps | MiB on disk | bytes/timestep | cosine vs fp32 | rel. L2 vs fp32 | cosine vs fp16 | rel. L2 vs fp16 | frames equal |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for p in stores:
        r = verify(p, cfg)
        f = lambda k, fmt: (fmt % r[k]) if k in r else "-"  # noqa: E731
        print(f"| {p.name} | {r['dtype']} | {r['demos_done']}/{r['demos']} | {r['timesteps']} | {r['disk_bytes'] / 2**20:.1f} "
              f"| {r['bytes_per_timestep']:.0f} | {f('cosine_vs_fp32', '%.6f')} | {f('rel_l2_vs_fp32', '%.2e')} "
              f"| {f('cosine_vs_fp16', '%.6f')} | {f('rel_l2_vs_fp16', '%.2e')} | {f('frames_equal', '%.2f')} |")
