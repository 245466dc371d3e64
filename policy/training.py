"""Behaviour cloning from a feature store: the training loop every stage, benchmark and test calls.

    train(TrainConfig(policy="geoaware", head="mlp", steps=150_000), store_path, run_dir) -> run_dir/last.pt

Writes into `run_dir`: `last.pt` (policy/checkpoint.py; every `ckpt_every` steps and at the end),
`metrics.jsonl` (step, train loss, val loss, lr, steps/s), `loss.png`, `config.json`, and for the
VQ-BeT head `vqvae.jsonl` (stage 1). `resume=True` continues from `last.pt` and reproduces the
uninterrupted run's losses exactly on the CPU: batches are a pure function of (seed, rank, step) and
the RNG states are checkpointed. A call on a run that is already complete returns at once
(policy/train_config.py: `finished_run`, read without building the data or the model).

Under torchrun (WORLD_SIZE > 1) it trains with DDP, each rank sampling its own stream of batches;
rank 0 writes checkpoints and metrics. At the end the ranks compare a checksum of their weights and
the checkpoint records them (`ddp`), so a broken gradient sync is visible.

A first SIGTERM (a scheduler's preemption, `kill`) or SIGINT (Ctrl-C) stops the loop gracefully: the step
in flight finishes, `last.pt` is written at that step and `TrainingStopped` is raised, so `resume=True`
loses nothing; a second signal stops at once (StopSignal). Under DDP the ranks agree on the step to stop.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import threading
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from cache.dataset import Prefetcher, TimestepBatches, to_torch
from cache.store import FeatureStore, code_version
from common.conventions import VIEW_ORDER
from common.files import pyplot, save_figure, write_json, write_text

from .checkpoint import load_checkpoint, save_checkpoint
from .device import select_device
from .factory import POLICIES, build_policy
from .trunk_policy import PolicyConfig
from .configs import BakuConfig
from .heads import HEAD_FIXED, HEADS, make_head_config
from .train_config import TrainConfig, finished_run


class TrainingStopped(KeyboardInterrupt):
    """Training stopped on a signal after writing its checkpoint; `signum` is the signal's number."""

    def __init__(self, message: str, signum: int):
        super().__init__(message, signum)
        self.signum = signum

    def __str__(self) -> str:
        return self.args[0]


class StopSignal:
    """While entered (in the main thread; elsewhere it does nothing): the first SIGTERM or SIGINT sets
    `requested` and puts the previous handler back, so a second signal acts at once; on exit every
    handler is restored. An ignored signal stays ignored (SIGINT in a shell's `cmd &` job)."""
    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.requested: int | None = None
        self.previous: dict[int, object] = {}

    def _handle(self, signum, frame) -> None:
        self.requested = signum
        signal.signal(signum, self.previous[signum])

    def __enter__(self) -> "StopSignal":
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                if signal.getsignal(sig) is not signal.SIG_IGN:   # e.g. SIGINT in a shell's background job
                    self.previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
        self.previous = {}


# ---- pieces ---------------------------------------------------------------------------------------
def split_demos(store: FeatureStore, val_frac: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Per task, hold out round(val_frac * n) demos (at least 1 when the task has 2+ and val_frac > 0). A demo
    seen from a re-rendered view (a store built with extra views) goes where the demo itself goes: the
    validation loss never scores a trajectory the policy trained on from another camera."""
    rng = np.random.default_rng([seed, 7])
    own = np.array([not d.view for d in store.demos], dtype=bool)
    train, val = [], []
    for k in np.unique(store.task_index):
        ids = rng.permutation(np.flatnonzero((store.task_index == k) & own))
        n_val = 0 if val_frac <= 0 or len(ids) < 2 else max(1, int(round(val_frac * len(ids))))
        val += ids[:n_val].tolist()
        train += ids[n_val:].tolist()
    if not own.all():
        held = set(val)
        where = {(store.demos[i].file, store.demos[i].key): i in held for i in np.flatnonzero(own)}
        for i in np.flatnonzero(~own):
            (val if where[(store.demos[i].file, store.demos[i].key)] else train).append(int(i))
    return np.sort(train), np.sort(val)


def lr_at(step: int, cfg: TrainConfig) -> float:
    if cfg.warmup and step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    if cfg.cosine:
        progress = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
        return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))
    return cfg.lr


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    """AdamW; weight decay on 2-D+ weights only, or on every parameter with `decay_all` (upstream BAKU's)."""
    decay = [p for p in model.parameters() if p.requires_grad and (cfg.decay_all or p.dim() >= 2)]
    no_decay = [p for p in model.parameters() if p.requires_grad and not cfg.decay_all and p.dim() < 2]
    return torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr)


def parse_head_options(head: str, spec: str) -> dict:
    """'a=1,b=0.5' (TrainConfig.head_options) -> {'a': 1, 'b': 0.5}, each key an option of the head's
    config (a field but HEAD_FIXED), cast to its type; `make_head_config` turns it into the config."""
    fields = {f.name: f for f in dataclasses.fields(HEADS[head][0])} if head in HEADS else {}
    out = {}
    for item in filter(None, (x.strip() for x in spec.split(","))):
        key, sep, value = item.partition("=")
        if not sep or key not in fields or key in HEAD_FIXED:
            valid = ", ".join(k for k in fields if k not in HEAD_FIXED) or "none"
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


def check_store_inputs(policy: str, store: FeatureStore) -> None:
    """The store must hold what the policy observes: tokens, frames (make features IMAGES=1), state."""
    needs = POLICIES[policy].obs_keys
    if "tokens" in needs and not getattr(store, "has_tokens", True):
        raise ValueError(f"feature store {store.path} holds no backbone tokens; POLICY={policy} needs them "
                         f"(make features BACKBONE=vggt-1b ...)")
    if "images" in needs and not getattr(store, "has_images", False):
        raise ValueError(f"feature store {store.path} holds no image frames; POLICY={policy} trains its own image "
                         f"encoder: rebuild it with `make features IMAGES=1`")


def policy_config(cfg: TrainConfig, store: FeatureStore) -> PolicyConfig:
    check_store_inputs(cfg.policy, store)
    pc = PolicyConfig(name=cfg.policy, head=cfg.head, chunk=cfg.chunk, num_views=store.V)
    if cfg.policy == "state":
        if not store.state_dim:
            raise ValueError(f"feature store {store.path} has no object_state (written before the state control "
                             f"existed); rebuild it with `make features` to train POLICY=state")
        pc.state_dim = store.state_dim
        # free objects' positions common to every task (same offsets): also given relative to the hand
        pc.state_pos_offsets = state_pos_offsets(store)
        pc.state_fine_scale = cfg.state_fine_scale
    pc.head_config = make_head_config(cfg.head, parse_head_options(cfg.head, cfg.head_options))
    if "images" in POLICIES[cfg.policy].obs_keys:
        pc.baku = BakuConfig(image_size=store.image_size, aug=cfg.aug)
    pc.trunk.dropout = cfg.dropout               # every policy has the trunk (BAKU on an image-only store too)
    pc.trunk.out_proj = bool(cfg.out_proj)
    pc.init = cfg.init
    if not getattr(store, "has_tokens", True):   # an image-only store: the projector is unused
        return pc
    pc.projector.in_dim, pc.projector.num_layers = store.C, store.L
    pc.projector.d_conv, pc.projector.conv_layers = cfg.d_conv, cfg.conv_layers
    pc.projector.shared = cfg.shared_projector
    pc.projector.norm = cfg.proj_norm
    return pc


def open_training_store(path: Path) -> FeatureStore:
    store = FeatureStore(path)
    done = store.done_flags()
    if not done.all():
        raise ValueError(f"feature store {path} is incomplete: {int((~done).sum())} of {len(done)} demos not done; "
                         f"finish `make features` first")
    return store


def normalization_stats(batches: TimestepBatches, ids: np.ndarray, policy: str) -> dict:
    """Statistics of the real (demo, t) steps of the training split: proprio, and object state for the
    state control. (Only the *_mean / *_std entries are applied; the rest is recorded.)"""
    valid = np.arange(batches.store.T_max)[None] < batches.store.lengths[ids][:, None]
    prop = batches.proprio[ids][valid]
    stats = {"proprio_mean": prop.mean(0).tolist(), "proprio_std": prop.std(0).tolist()}
    if policy == "state":
        st = batches.state[ids][valid]
        if not np.isfinite(st).all():
            bad = sorted({batches.store.demos[int(d)].file for d in ids[~np.isfinite(batches.state[ids]).all(axis=(1, 2))]})
            raise ValueError(f"feature store {batches.store.path}: the object state of {len(bad)} demo file(s) is not finite "
                             f"({', '.join(bad[:3])}): demos without simulator states (e.g. imported from LeRobot) "
                             f"cannot train POLICY=state")
        stats.update(state_mean=st.mean(0).tolist(), state_std=st.std(0).tolist())
    return stats


def dist_env() -> tuple[int, int]:
    """(rank, world) from torchrun's environment; joins the process group when world > 1."""
    world = int(os.environ.get("WORLD_SIZE", 1))
    rank = int(os.environ.get("RANK", 0))
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return rank, world


def weights_checksum(model: torch.nn.Module) -> float:
    """Sum of |w| over every parameter in float64: equal on every rank iff DDP kept them in sync."""
    return float(sum(p.detach().double().abs().sum() for p in model.parameters()))


def keep_rows_until(path: Path, key: str, step: int) -> None:
    """Drop the rows of a jsonl log written after `step` (those of a run we resume from a checkpoint)."""
    keep = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)[key] <= step] \
        if step and path.exists() else []
    write_text(path, "".join(ln + "\n" for ln in keep))


def plot_losses(metrics: dict[str, Path] | Path, out: Path, title: str | None = None) -> None:
    """Training (and validation) loss against step; `metrics` is one metrics.jsonl or {label: path}."""
    plt = pyplot()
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
    save_figure(fig, out, dpi=120)


# ---- VQ-BeT stage 1 -------------------------------------------------------------------------------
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

    if log_path is not None:
        keep_rows_until(log_path, "vq_step", start)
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


# ---- the loop -------------------------------------------------------------------------------------
class Trainer:
    """One training run: data, model, restore, optional VQ-BeT stage 1, the optimisation loop."""

    def __init__(self, cfg: TrainConfig, store_path: Path, run_dir: Path, progress: bool = True):
        cfg.validate()
        self.cfg, self.store_path, self.run_dir = cfg, Path(store_path), Path(run_dir)
        self.ckpt_path, self.metrics_path = self.run_dir / "last.pt", self.run_dir / "metrics.jsonl"
        self.rank, self.world = dist_env()
        self.progress = progress and self.rank == 0
        self.store = open_training_store(self.store_path)
        self.device = select_device(cfg.device, distributed=self.world > 1)
        self.train_ids, self.val_ids = split_demos(self.store, cfg.val_frac, cfg.seed)
        self.pcfg = policy_config(cfg, self.store)
        needs = POLICIES[cfg.policy].obs_keys   # what is read: the controls read no token shards
        reads = {"tokens": "tokens" in needs, **({"images": True} if "images" in needs else {})}
        self.batches = TimestepBatches(self.store, self.train_ids, cfg.batch, cfg.chunk, seed=cfg.seed * 1000 + self.rank,
                                       threads=cfg.threads, **reads)
        self.val_batches = TimestepBatches(self.store, self.val_ids, cfg.batch, cfg.chunk, seed=cfg.seed + 99991,
                                           threads=cfg.threads, **reads) if len(self.val_ids) else None
        torch.manual_seed(cfg.seed)
        self.model = build_policy(self.pcfg).to(self.device)
        self.stats = normalization_stats(self.batches, self.train_ids, cfg.policy)
        self.model.set_normalization(**self.stats)
        self.vq_info = None

    def payload(self) -> dict:
        """Everything a checkpoint carries besides weights and optimiser: what eval needs to rebuild it."""
        fp = self.store.fingerprint
        return {"train_config": asdict(self.cfg), "policy_config": self.pcfg.to_dict(),
                "inputs": list(type(self.model).obs_keys),
                "rng": {"torch": torch.get_rng_state(),
                        "cuda": torch.cuda.get_rng_state() if self.device.type == "cuda" else None},
                "normalization": self.stats, "store": str(self.store_path), "store_fingerprint": fp,
                "backbone": fp["backbone"], "layers": fp["layers"], "image_size": fp["image_size"],
                "views": list(VIEW_ORDER), "preprocess": fp["preprocess"], "tasks": self.store.tasks,
                "lang_emb": np.asarray(self.store.root["lang_emb"][:]), "code_version": code_version(),
                "suite": fp["suite"]}

    def restore(self) -> tuple[int, dict | None]:
        """(first step, checkpoint or None); refuses to overwrite a finished run unless resuming."""
        if not self.cfg.resume:
            if self.rank == 0 and self.ckpt_path.exists():
                raise ValueError(f"run {self.run_dir} already has a checkpoint; pass --resume 1 to continue "
                                 f"or --run-name <new name>")
            return 0, None
        if not self.ckpt_path.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {self.ckpt_path}")
        ck = load_checkpoint(self.ckpt_path)
        fp, was = self.store.fingerprint, ck["store_fingerprint"]
        if set(type(self.model).obs_keys) & {"tokens", "images"}:   # it reads the backbone's tokens or the frames
            same, what = was["backbone"] == fp["backbone"] and ck["layers"] == fp["layers"], "another backbone or layers"
        else:   # a control reads the demos' actions, proprio and state alone: any store of the same demo files serves
            same, what = was.get("sources") == fp.get("sources"), "other demo files"
        if not same:
            raise ValueError(f"--resume: {self.ckpt_path} was trained on another feature store ({what})")
        self.model.load_state_dict(ck["model"])
        torch.set_rng_state(ck["rng"]["torch"])
        if self.device.type == "cuda" and ck["rng"].get("cuda") is not None:
            torch.cuda.set_rng_state(ck["rng"]["cuda"])
        self.vq_info = ck.get("vqvae")
        return (ck["step"] if ck.get("stage", 2) == 2 else 0), ck   # a stage-1 checkpoint resumes in fit_vqvae

    def stage1(self, ck: dict | None) -> None:
        """VQ-BeT: fit and freeze the VQ-VAE first (a no-op for heads without a stage 1 or once done)."""
        if not getattr(self.model.head, "needs_stage1", False) or bool(self.model.head.vq_trained):
            return

        def save(state: dict) -> None:
            if self.rank == 0:
                save_checkpoint({**self.payload(), "stage": 1, "step": 0, "model": self.model.state_dict(),
                                 "optimizer": None, **state}, self.ckpt_path)
        log = self.run_dir / "vqvae.jsonl" if self.rank == 0 else None
        self.vq_info = fit_vqvae(self.model, self.cfg, self.batches, self.val_batches, ck, self.device, self.world,
                                 save, log, self.progress)

    def start_logs(self, start: int) -> None:
        if self.rank != 0:
            return
        write_json(self.run_dir / "config.json", asdict(self.cfg), indent=2)
        keep_rows_until(self.metrics_path, "step", start if self.cfg.resume else 0)

    def run(self) -> Path:
        start, ck = self.restore()
        if start >= self.cfg.steps:
            print(f"train: {self.ckpt_path} already has {start} >= {self.cfg.steps} steps")
            return self.ckpt_path
        if self.rank == 0:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        self.stage1(ck)
        opt = make_optimizer(self.model, self.cfg)   # after stage 1: a frozen VQ-VAE is not in it
        if ck is not None and ck.get("stage", 2) == 2:
            opt.load_state_dict(ck["optimizer"])
        model = self.model
        if self.world > 1:
            model = torch.nn.parallel.DistributedDataParallel(
                model, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        self.start_logs(start)
        self.loop(model, opt, start)
        if self.rank == 0:
            plot_losses(self.metrics_path, self.run_dir / "loss.png")
        if self.world > 1:
            torch.distributed.destroy_process_group()
        return self.ckpt_path

    def validate(self, model, autocast) -> float | None:
        if self.val_batches is None:
            return None
        model.eval()
        with torch.no_grad(), autocast:
            losses = [float(self.model(to_torch(self.val_batches.batch(j), self.device))[0])
                      for j in range(self.cfg.val_batches)]
        model.train()
        return float(np.mean(losses))

    def checkpoint(self, opt, step: int, ddp: dict | None = None) -> None:
        if self.rank == 0:
            save_checkpoint({**self.payload(), "stage": 2, "step": step, "model": self.model.state_dict(),
                             "optimizer": opt.state_dict(), "vqvae": self.vq_info, "ddp": ddp}, self.ckpt_path)

    def ddp_summary(self) -> dict | None:
        """Every rank's weight checksum, gathered (None when not distributed)."""
        if self.world == 1:
            return None
        mine = torch.tensor([weights_checksum(self.model)], dtype=torch.float64)
        got = [torch.zeros_like(mine) for _ in range(self.world)]
        torch.distributed.all_gather(got, mine)
        sums = [float(g) for g in got]
        if len(set(sums)) > 1:
            print(f"WARNING: DDP ranks' weights differ after training: checksums {sums}")
        return {"world": self.world, "weight_checksums": sums}

    def stop_requested(self, stop: StopSignal) -> int | None:
        """The signal that asks to stop after this step, on any rank (None: go on); under DDP every rank
        takes part in one tiny all-reduce per step, so they all stop at the same step."""
        if self.world == 1:
            return stop.requested
        flag = torch.tensor([stop.requested or 0], dtype=torch.int64, device=self.device)
        torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
        return int(flag) or None

    def loop(self, model, opt, start: int) -> None:
        cfg = self.cfg
        autocast = torch.autocast("cuda", dtype=torch.bfloat16) if self.device.type == "cuda" else \
            torch.autocast("cpu", enabled=False)
        tb = None
        if cfg.tensorboard and self.rank == 0:
            try:
                import tensorboard  # noqa: F401 - torch's SummaryWriter needs the package
            except ImportError:
                raise ValueError("--tensorboard 1 needs the tensorboard package, which make setup does not install: "
                                  "`.venv/bin/pip install tensorboard`, or drop --tensorboard (metrics.jsonl and "
                                  "loss.png are always written)") from None
            from torch.utils.tensorboard import SummaryWriter
            tb = SummaryWriter(str(self.run_dir / "tb"))
        model.train()
        bar = tqdm(total=cfg.steps, initial=start, unit="step", desc=f"train {self.run_dir.name}", disable=not self.progress)
        last_good = start
        t_log, n_log, loss_acc = time.perf_counter(), 0, 0.0
        prefetch = Prefetcher(self.batches.batch, start, cfg.steps)
        with open(self.metrics_path, "a") if self.rank == 0 else open(os.devnull, "w") as mlog, StopSignal() as stop:
            for step in range(start, cfg.steps):
                lr = lr_at(step, cfg)
                for g in opt.param_groups:
                    g["lr"] = lr
                batch = to_torch(prefetch.get(step), self.device)
                with autocast:
                    loss, _ = model(batch)
                if not torch.isfinite(loss):
                    bar.close()
                    prefetch.close()
                    raise FloatingPointError(f"non-finite loss {loss.item()} at step {step}; the last good checkpoint "
                                             f"({self.ckpt_path}, step {last_good}) is kept")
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
                signum = self.stop_requested(stop)
                stopping = signum is not None and not is_last     # a signal: log and checkpoint this step, then stop
                val = self.validate(model, autocast) if (s % cfg.val_every == 0 or is_last) else None
                if s % cfg.log_every == 0 or is_last or val is not None or stopping:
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
                if s % cfg.ckpt_every == 0 or is_last or stopping:
                    self.checkpoint(opt, s, self.ddp_summary() if is_last else None)
                    last_good = s
                if stopping:
                    bar.close()
                    prefetch.close()
                    name = signal.Signals(signum).name
                    raise TrainingStopped(f"training stopped by {name} after step {s} of {cfg.steps}; {self.ckpt_path} "
                                          f"holds step {s}: rerun with --resume 1 to continue", signum)
        bar.close()
        prefetch.close()


def train(cfg: TrainConfig, store_path: str | Path, run_dir: str | Path, progress: bool = True) -> Path:
    """Train (or resume) the run in `run_dir` from the feature store at `store_path`; returns last.pt.
    A run that is already complete (policy/train_config.py: finished_run) is left as it is, before
    the store's batches or the model are built."""
    done = finished_run(cfg, store_path, run_dir)
    if done is not None:
        return done
    return Trainer(cfg, Path(store_path), Path(run_dir), progress).run()
