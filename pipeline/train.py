"""`make train SUITE=long [HEAD=mlp] [STEPS=150000] [BATCH=64] [LR=1e-4] [SEED=0] [RESUME=1] [NPROC=N]`

Trains projector + trunk + head by behaviour cloning from the feature store alone (no backbone, no
images). Writes `$ARTIFACTS/runs/<run>/`: `last.pt` (atomically, every `ckpt_every` steps and at the
end), `metrics.jsonl` (step, train loss, val loss, lr, steps/s), `loss.png`, `config.json`.
`--resume 1` continues from `last.pt` and reproduces the uninterrupted run's losses exactly on CPU:
batches are a pure function of (seed, rank, step) and the RNG states are checkpointed.

Under `torchrun --nproc_per_node=N python -m pipeline train ...` it trains with DDP, each rank
sampling its own stream of batches; rank 0 writes checkpoints and metrics.
"""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from cache.dataset import Prefetcher, TimestepBatches, to_torch
from cache.store import FeatureStore, code_version
from policy.factory import build_policy
from policy.geoaware import PolicyConfig
from policy.heads import HEADS
from sims.conventions import VIEW_ORDER
from sims.suites import get_suite

from .config import parse
from .paths import artifacts_root

CKPT_FORMAT = 1


@dataclass
class TrainConfig:
    """Train a GeoAware policy from a feature store."""
    suite: str = field(default="object", metadata={"help": "suite whose feature store to train on"})
    store: str | None = field(default=None, metadata={"help": "feature store path (default: the only/newest store of the suite)"})
    policy: str = field(default="geoaware", metadata={"help": "geoaware, or state (a DIAGNOSTIC control: privileged object poses instead of vision tokens)"})
    head: str = field(default="mlp", metadata={"help": "action head: " + ", ".join(HEADS)})
    steps: int = field(default=150_000, metadata={"help": "optimiser steps"})
    batch: int = field(default=64, metadata={"help": "batch size (per rank)"})
    lr: float = field(default=1e-4, metadata={"help": "AdamW learning rate"})
    weight_decay: float = field(default=1e-4, metadata={"help": "AdamW weight decay (2-D+ weights only)"})
    warmup: int = field(default=0, metadata={"help": "linear warm-up steps"})
    cosine: bool = field(default=False, metadata={"help": "cosine decay to 0 after warm-up"})
    clip: float = field(default=0.0, metadata={"help": "gradient-norm clipping (0 = off)"})
    head_options: str = field(default="", metadata={"help": "head settings, key=value,... (e.g. VQ-BeT's primary_weight=5,offset_weight=100)"})
    vq_steps: int = field(default=5000, metadata={"help": "VQ-BeT stage 1: VQ-VAE steps on the training action chunks"})
    vq_lr: float = field(default=1e-3, metadata={"help": "VQ-BeT stage 1: Adam learning rate (reference: 1e-3)"})
    vq_batch: int = field(default=512, metadata={"help": "VQ-BeT stage 1: chunks per step"})
    chunk: int = field(default=10, metadata={"help": "action chunk length K"})
    d_conv: int = field(default=256, metadata={"help": "projector conv channels"})
    conv_layers: int = field(default=1, metadata={"help": "projector conv layers per backbone layer"})
    shared_projector: bool = field(default=True, metadata={"help": "one projector for both views"})
    dropout: float = field(default=0.1, metadata={"help": "trunk dropout"})
    val_frac: float = field(default=0.1, metadata={"help": "fraction of each task's demos held out for validation"})
    val_every: int = field(default=1000, metadata={"help": "validation every N steps"})
    val_batches: int = field(default=4, metadata={"help": "batches per validation"})
    ckpt_every: int = field(default=5000, metadata={"help": "checkpoint every N steps"})
    log_every: int = field(default=100, metadata={"help": "metrics line every N steps"})
    seed: int = field(default=0, metadata={"help": "seed (weights, dropout, batches)"})
    resume: bool = field(default=False, metadata={"help": "continue from the run's last checkpoint"})
    run_name: str | None = field(default=None, metadata={"help": "run name (default <suite>_<policy>_<head>_s<seed>)"})
    device: str = field(default="auto", metadata={"help": "auto, cpu or cuda"})
    tensorboard: bool = field(default=False, metadata={"help": "also log to TensorBoard (needs tensorboard installed)"})
    threads: int = field(default=16, metadata={"help": "reader threads"})
    artifacts: str | None = field(default=None, metadata={"help": "data root"})


def find_store(suite: str, artifacts: str | None) -> Path:
    root = artifacts_root(artifacts) / "features" / suite
    stores = sorted(root.glob("*.zarr"), key=lambda p: p.stat().st_mtime) if root.is_dir() else []
    if not stores:
        raise FileNotFoundError(f"no feature store under {root}; run `make features SUITE={suite}` first")
    if len(stores) > 1:
        names = ", ".join(p.name for p in stores)
        raise ValueError(f"several feature stores under {root} ({names}); choose one with STORE=<path>")
    return stores[0]


def split_demos(store: FeatureStore, val_frac: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Per task, hold out round(val_frac * n) demos (at least 1 when the task has 2+ and val_frac > 0)."""
    rng = np.random.default_rng([seed, 7])
    train, val = [], []
    for k in np.unique(store.task_index):
        ids = rng.permutation(np.flatnonzero(store.task_index == k))
        n_val = 0 if val_frac <= 0 or len(ids) < 2 else max(1, int(round(val_frac * len(ids))))
        val += ids[:n_val].tolist()
        train += ids[n_val:].tolist()
    return np.sort(train), np.sort(val)


def lr_at(step: int, cfg: TrainConfig) -> float:
    if cfg.warmup and step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    if cfg.cosine:
        progress = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
        return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))
    return cfg.lr


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    decay = [p for p in model.parameters() if p.requires_grad and p.dim() >= 2]
    no_decay = [p for p in model.parameters() if p.requires_grad and p.dim() < 2]
    return torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr)


def parse_head_options(head: str, spec: str) -> dict:
    """'a=1,b=0.5' -> {'a': 1, 'b': 0.5}, each key a field of the head's config, cast to its type."""
    import dataclasses
    cfg_cls = HEADS[head][0]
    fields = {f.name: f for f in dataclasses.fields(cfg_cls)} if head in HEADS else {}
    fixed = ("d_in", "hidden", "chunk", "action_dim")   # set from the policy config
    out = {}
    for item in filter(None, (x.strip() for x in spec.split(","))):
        key, sep, value = item.partition("=")
        if not sep or key not in fields or key in fixed:
            valid = ", ".join(k for k in fields if k not in fixed) or "none"
            raise ValueError(f"head option {item!r} for head {head!r}: expected key=value with key one of: {valid}")
        typ = type(fields[key].default)
        out[key] = value.lower() in ("1", "true", "yes") if typ is bool else typ(value)
    return out


def state_pos_offsets(store: FeatureStore) -> list[int]:
    """Offsets of free-object positions shared by all the store's tasks. Stores written before the
    offsets were recorded: derived from the index (7 consecutive qpos entries = one free joint)."""
    common = None
    for t in store.tasks:
        offs = t.get("object_pos_offsets")
        if offs is None:
            idx = t["object_state_index"]
            offs = [i for i in range(0, len(idx) - 6, 7) if idx[i + 6] - idx[i] == 6]
        common = set(offs) if common is None else common & set(offs)
    return sorted(common or [])


def policy_config(cfg: TrainConfig, store: FeatureStore) -> PolicyConfig:
    pc = PolicyConfig(name=cfg.policy, head=cfg.head, chunk=cfg.chunk, num_views=store.V)
    if cfg.policy == "state":
        if not store.state_dim:
            raise ValueError(f"feature store {store.path} has no object_state (written before the state control "
                             f"existed); rebuild it with `make features` to train POLICY=state")
        pc.state_dim = store.state_dim
        # free objects' positions common to every task (same offsets): also given relative to the hand
        pc.state_pos_offsets = state_pos_offsets(store)
    pc.head_options = parse_head_options(cfg.head, cfg.head_options)
    pc.projector.in_dim, pc.projector.num_layers = store.C, store.L
    pc.projector.d_conv, pc.projector.conv_layers = cfg.d_conv, cfg.conv_layers
    pc.projector.shared = cfg.shared_projector
    pc.trunk.dropout = cfg.dropout
    return pc


def _atomic_save(obj, path: Path) -> None:
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001 - a torn or foreign file
        raise ValueError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CKPT_FORMAT:
        raise ValueError(f"{path}: not a checkpoint of format {CKPT_FORMAT}")
    return ckpt


def build_from_checkpoint(ckpt: dict) -> torch.nn.Module:
    model = build_policy(PolicyConfig.from_dict(ckpt["policy_config"]))
    model.load_state_dict(ckpt["model"])
    return model.eval()


def fit_vqvae(model, cfg: TrainConfig, batches: TimestepBatches, val_batches: TimestepBatches | None, ck: dict | None,
              device: torch.device, world: int, save, log_path: Path | None, progress: bool) -> dict:
    """VQ-BeT stage 1: fit the head's residual VQ-VAE on training action chunks (no tokens read),
    checkpointing every `ckpt_every` steps (resumable), then freeze it. Under DDP the gradients are
    averaged over ranks by hand (this runs before the DDP wrapper); the library syncs the EMA codebooks.
    Returns {'steps', 'train_recon_l1', 'val_recon_l1'}: the held-out reconstruction error is reported."""
    head = model.head
    params = list(head.vqvae_parameters())
    opt = torch.optim.Adam(params, lr=cfg.vq_lr, weight_decay=1e-4)   # the reference VQ-VAE optimiser
    start = 0
    if ck is not None and ck.get("stage") == 1:
        opt.load_state_dict(ck["vq_optimizer"])
        start = ck["vq_step"]
    sampler = TimestepBatches(batches.store, batches.ids, cfg.vq_batch, cfg.chunk, seed=batches.seed + 7_000_003,
                              tokens=False)

    def chunks(src: TimestepBatches, step: int):
        acts, mask = src.targets(*src.sample(step))
        return torch.from_numpy(acts).to(device), torch.from_numpy(mask).to(device)

    def held_out() -> float | None:
        if val_batches is None:
            return None
        head.vqvae.eval()
        with torch.no_grad():
            errs = [float(head.vqvae_loss(*chunks(val_batches, j))[1]["recon_l1"]) for j in range(8)]
        head.vqvae.train()
        return float(np.mean(errs))

    if log_path is not None:   # keep the rows up to the step we resume from
        keep = [ln for ln in log_path.read_text().splitlines() if ln.strip() and json.loads(ln)["vq_step"] <= start] \
            if start and log_path.exists() else []
        log_path.write_text("".join(ln + "\n" for ln in keep))
    head.vqvae.train()
    bar = tqdm(total=cfg.vq_steps, initial=start, unit="step", desc="VQ-BeT stage 1: VQ-VAE", disable=not progress)
    recon = float("nan")
    with open(log_path, "a") if log_path is not None else open(os.devnull, "w") as log:
        for step in range(start, cfg.vq_steps):
            loss, info = head.vqvae_loss(*chunks(sampler, step))
            if not torch.isfinite(loss):
                raise FloatingPointError(f"VQ-BeT stage 1: non-finite VQ-VAE loss at step {step}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if world > 1:
                for p in params:
                    if p.grad is not None:
                        torch.distributed.all_reduce(p.grad)
                        p.grad /= world
            opt.step()
            s = step + 1
            recon = float(info["recon_l1"])
            bar.update(1)
            if s % cfg.log_every == 0 or s == cfg.vq_steps:
                row = {"vq_step": s, "loss": loss.item(), "recon_l1": recon, "codes_used": float(info["codes_used"])}
                if s % cfg.val_every == 0 or s == cfg.vq_steps:
                    row["val_recon_l1"] = held_out()
                log.write(json.dumps(row) + "\n")
                log.flush()
                bar.set_postfix(recon=f"{recon:.4f}")
            if s % cfg.ckpt_every == 0 and s < cfg.vq_steps:
                save({"vq_step": s, "vq_optimizer": opt.state_dict()})
    bar.close()
    info = {"steps": cfg.vq_steps, "train_recon_l1": recon, "val_recon_l1": held_out()}
    head.freeze_vqvae()
    print(f"VQ-BeT stage 1 done: {cfg.vq_steps} steps, reconstruction L1 train {recon:.4f}, held-out "
          + ("-" if info["val_recon_l1"] is None else f"{info['val_recon_l1']:.4f}") + " (actions in [-1, 1])")
    save({"vq_step": cfg.vq_steps, "vq_optimizer": opt.state_dict(), "vqvae": info})
    return info


def _dist() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", 1))
    rank = int(os.environ.get("RANK", 0))
    if world > 1 and not torch.distributed.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        torch.distributed.init_process_group(backend)
    return rank, world


def plot_losses(metrics: dict[str, Path] | Path, out: Path, title: str | None = None) -> None:
    """Training (and validation) loss against step; `metrics` is one metrics.jsonl or {label: path}."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    runs = metrics if isinstance(metrics, dict) else {"": metrics}
    fig, ax = plt.subplots(figsize=(6.5, 3.8) if len(runs) > 1 else (6, 3.5))
    for label, path in runs.items():
        rows = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
        tr = [(r["step"], r["train_loss"]) for r in rows if r.get("train_loss") is not None]
        va = [(r["step"], r["val_loss"]) for r in rows if r.get("val_loss") is not None]
        prefix = f"{label} " if label else ""
        color = None
        if tr:
            color = ax.plot(*zip(*tr), lw=1, label=prefix + "train")[0].get_color()
        if va:
            ax.plot(*zip(*va), "o--", ms=3, color=color, label=prefix + "validation")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("training loss (the head's objective)")
    if title:
        ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = out.with_name(out.name + ".tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    os.replace(tmp, out)


def train(cfg: TrainConfig, progress: bool = True) -> Path:
    suite = get_suite(cfg.suite).name
    if cfg.head not in HEADS:
        raise ValueError(f"unknown head {cfg.head!r}; valid: {', '.join(HEADS)}")
    for name in ("steps", "batch", "chunk", "val_every", "ckpt_every", "log_every"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(cfg, name)}")
    if not cfg.lr > 0:
        raise ValueError(f"lr must be > 0, got {cfg.lr}")
    rank, world = _dist()
    store_path = Path(cfg.store) if cfg.store else find_store(suite, cfg.artifacts)
    store = FeatureStore(store_path)
    done = store.done_flags()
    if not done.all():
        raise ValueError(f"feature store {store_path} is incomplete: {int((~done).sum())} of {len(done)} demos not done; "
                         f"finish `make features` first")
    if store.fingerprint.get("suite") != suite:
        raise ValueError(f"feature store {store_path} is for suite {store.fingerprint.get('suite')!r}, not {suite!r}")

    device = torch.device("cuda" if cfg.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if cfg.device == "auto" else cfg.device))
    if device.type == "cuda" and world > 1:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        torch.cuda.set_device(device)
    run_name = cfg.run_name or f"{suite}_{cfg.policy}_{cfg.head}_s{cfg.seed}"
    run_dir = artifacts_root(cfg.artifacts) / "runs" / run_name
    ckpt_path = run_dir / "last.pt"
    metrics_path = run_dir / "metrics.jsonl"

    train_ids, val_ids = split_demos(store, cfg.val_frac, cfg.seed)
    stream = cfg.seed * 1000 + rank
    pcfg = policy_config(cfg, store)
    tokens = cfg.policy != "state"   # the state control reads no token shards
    batches = TimestepBatches(store, train_ids, cfg.batch, cfg.chunk, seed=stream, threads=cfg.threads, tokens=tokens)
    val_batches = TimestepBatches(store, val_ids, cfg.batch, cfg.chunk, seed=cfg.seed + 99991,
                                  threads=cfg.threads, tokens=tokens) if len(val_ids) else None

    torch.manual_seed(cfg.seed)
    model = build_policy(pcfg).to(device)
    valid = np.arange(store.T_max)[None] < store.lengths[train_ids][:, None]     # real (demo, t) of the split
    prop = batches.proprio[train_ids][valid]
    stats = {"proprio_mean": prop.mean(0).tolist(), "proprio_std": prop.std(0).tolist(),
             "action_min": batches.actions[train_ids].min(axis=(0, 1)).tolist(),
             "action_max": batches.actions[train_ids].max(axis=(0, 1)).tolist()}
    if cfg.policy == "state":
        st = batches.state[train_ids][valid]
        stats.update(state_mean=st.mean(0).tolist(), state_std=st.std(0).tolist())
    model.set_normalization(**{k: v for k, v in stats.items() if k.endswith(("_mean", "_std"))})

    def common() -> dict:
        """Everything a checkpoint carries besides weights and optimiser: what eval needs to rebuild it."""
        return {"format": CKPT_FORMAT, "train_config": asdict(cfg), "policy_config": pcfg.to_dict(),
                "rng": {"torch": torch.get_rng_state(),
                        "cuda": torch.cuda.get_rng_state() if device.type == "cuda" else None},
                "normalization": stats, "store": str(store_path), "store_fingerprint": store.fingerprint,
                "backbone": store.fingerprint["backbone"], "layers": store.fingerprint["layers"],
                "image_size": store.fingerprint["image_size"], "views": list(VIEW_ORDER),
                "preprocess": store.fingerprint["preprocess"], "tasks": store.tasks,
                "lang_emb": np.asarray(store.root["lang_emb"][:]), "code_version": code_version(), "suite": suite}

    start, ck = 0, None
    if cfg.resume:
        if not ckpt_path.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
        ck = load_checkpoint(ckpt_path)
        if ck["store_fingerprint"]["backbone"] != store.fingerprint["backbone"] or ck["layers"] != store.fingerprint["layers"]:
            raise ValueError(f"--resume: {ckpt_path} was trained on another feature store")
        model.load_state_dict(ck["model"])
        torch.set_rng_state(ck["rng"]["torch"])
        if device.type == "cuda" and ck["rng"].get("cuda") is not None:
            torch.cuda.set_rng_state(ck["rng"]["cuda"])
        if ck.get("stage", 2) == 2:   # a stage-1 checkpoint (VQ-BeT) resumes inside fit_vqvae
            start = ck["step"]
        if start >= cfg.steps:
            print(f"train: {ckpt_path} already has {start} >= {cfg.steps} steps")
            return ckpt_path
    elif rank == 0 and ckpt_path.exists():
        raise ValueError(f"run {run_dir} already has a checkpoint; pass --resume 1 to continue or --run-name <new name>")
    if rank == 0:
        run_dir.mkdir(parents=True, exist_ok=True)
    vq_info = ck.get("vqvae") if ck else None
    if getattr(model.head, "needs_stage1", False) and not bool(model.head.vq_trained):
        def save_stage1(state: dict) -> None:
            if rank == 0:
                _atomic_save({**common(), "stage": 1, "step": 0, "model": model.state_dict(), "optimizer": None,
                              **state}, ckpt_path)
        vq_info = fit_vqvae(model, cfg, batches, val_batches, ck, device, world, save_stage1,
                            run_dir / "vqvae.jsonl" if rank == 0 else None, progress and rank == 0)
    opt = make_optimizer(model, cfg)   # after stage 1: a frozen VQ-VAE is not in it
    if ck is not None and ck.get("stage", 2) == 2:
        opt.load_state_dict(ck["optimizer"])
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    core = model.module if world > 1 else model
    if rank == 0:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(json.dumps(asdict(cfg), indent=2))
        if not cfg.resume:
            metrics_path.write_text("")
        elif metrics_path.exists():  # drop rows logged after the checkpoint we resume from
            keep = [ln for ln in metrics_path.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= start]
            metrics_path.write_text("".join(ln + "\n" for ln in keep))
    tb = None
    if cfg.tensorboard and rank == 0:
        from torch.utils.tensorboard import SummaryWriter
        tb = SummaryWriter(str(run_dir / "tb"))
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else torch.autocast("cpu", enabled=False)

    def checkpoint(step: int) -> None:
        if rank == 0:
            _atomic_save({**common(), "stage": 2, "step": step, "model": core.state_dict(),
                          "optimizer": opt.state_dict(), "vqvae": vq_info}, ckpt_path)

    def validate() -> float | None:
        if val_batches is None:
            return None
        model.eval()
        losses = []
        with torch.no_grad(), autocast:
            for j in range(cfg.val_batches):
                losses.append(float(core(to_torch(val_batches.batch(j), device))[0]))
        model.train()
        return float(np.mean(losses))

    model.train()
    bar = tqdm(total=cfg.steps, initial=start, unit="step", desc=f"train {run_name}", disable=not progress or rank != 0)
    last_good = start
    t_log, n_log, loss_acc = time.perf_counter(), 0, 0.0
    prefetch = Prefetcher(batches.batch, start, cfg.steps)
    with open(metrics_path, "a") if rank == 0 else open(os.devnull, "w") as mlog:
        for step in range(start, cfg.steps):
            lr = lr_at(step, cfg)
            for g in opt.param_groups:
                g["lr"] = lr
            batch = to_torch(prefetch.get(step), device)
            with autocast:
                loss, _ = model(batch)
            if not torch.isfinite(loss):
                bar.close()
                prefetch.close()
                raise FloatingPointError(f"non-finite loss {loss.item()} at step {step}; the last good checkpoint "
                                         f"({ckpt_path}, step {last_good}) is kept")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip)
            opt.step()
            s = step + 1
            loss_acc += loss.item()
            n_log += 1
            bar.update(1)
            is_last = s == cfg.steps
            val = validate() if (s % cfg.val_every == 0 or is_last) else None
            if s % cfg.log_every == 0 or is_last or val is not None:
                now = time.perf_counter()
                row = {"step": s, "train_loss": loss_acc / n_log, "val_loss": val, "lr": lr,
                       "steps_per_s": n_log / max(now - t_log, 1e-9)}
                mlog.write(json.dumps(row) + "\n")
                mlog.flush()
                bar.set_postfix(loss=f"{row['train_loss']:.4g}", val="-" if val is None else f"{val:.4g}",
                                sps=f"{row['steps_per_s']:.1f}")
                if tb is not None:
                    for k, v in row.items():
                        if k != "step" and v is not None:
                            tb.add_scalar(k, v, s)
                t_log, n_log, loss_acc = now, 0, 0.0
            if s % cfg.ckpt_every == 0 or is_last:
                checkpoint(s)
                last_good = s
    bar.close()
    prefetch.close()
    if rank == 0:
        plot_losses(metrics_path, run_dir / "loss.png")
    if world > 1:
        torch.distributed.destroy_process_group()
    return ckpt_path


def main(argv: list[str] | None = None) -> None:
    cfg = parse(TrainConfig, argv, prog="make train")
    path = train(cfg)
    if int(os.environ.get("RANK", 0)) == 0:
        print(path)
