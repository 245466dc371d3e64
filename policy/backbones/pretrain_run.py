"""The pretraining run: multi-view sets in memory, the training loop (exact resume), the saved backbone.

    sets = load_sets(folder)                       # every shard of sims/libero/multiview (npz)
    run = Pretrainer(cfg, sets, out_dir); run.run()

`out_dir` (`$ARTIFACTS/backbones/<name>/`) holds after a run: `aggregator.safetensors` (the aggregator
alone, VGGT-1B's key names: `make features BACKBONE=<that file>` loads it), `heads.pt` (camera, depth
and segmentation heads, the point head when `point_weight` > 0, the layout head when `layout_weight` > 0, the token point head when `token_point_weight` > 0), `config.json`, `metrics.jsonl`, `loss.png`, and while it runs `state.pt` (the
whole training state, rewritten every `save_every` steps and on a stop signal): a rerun resumes from it.
Step t's batch is drawn from a generator seeded by (seed, t), so a resumed run draws what an unbroken
one would.
"""
from __future__ import annotations

import contextlib
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from common.files import atomic_path, write_json

from ..weights_id import INPUT_SIZE_KEY
from .pretraining import PretrainModel, Target, normalise, total_loss
from .vggt import CONFIGS, VGGTConfig

STATE = "state.pt"
WEIGHTS = "aggregator.safetensors"
HEADS = "heads.pt"


@dataclass
class PretrainSpec:
    """What a pretraining run is (config.json); every field a command-line option of make pretrain-backbone."""
    config: str = "vggt-s"
    steps: int = 3000
    batch: int = 4
    views: int = 4
    lr: float = 3e-4
    weight_decay: float = 0.05
    warmup: int = 100
    clip: float = 1.0
    seg_weight: float = 1.0
    seg_object_weight: float = 1.0   # > 1: the segmentation loss weighs object patches more (pretraining.seg_loss)
    point_weight: float = 0.0   # VGGT's point-map objective (off in VGGT's release config); > 0 builds its head
    layout_weight: float = 0.0  # the pooled object-layout objective (pretraining.LayoutHead); > 0 builds its head
    layout_width: int = 256     # the layout head's channels per layer (the policy's projector's D_conv; runs before the option: 64)
    token_point_weight: float = 0.0   # the per-token class-weighted point objective (pretraining.TokenPointHead); > 0 builds its head
    token_point_groups: str = "classes"   # its groups: every class, or the 3 roles (scene, robot, the objects together)
    depth_head: str = "dpt"     # pretraining.DEPTH_HEADS; runs before the option have "patch" (load_pretrained)
    seed: int = 0
    precision: str = "fp32"
    freeze_aggregator: bool = False
    val_sets: int = 32
    val_every: int = 250
    save_every: int = 100
    log_every: int = 10
    init_seed: int = 0
    init_from: str = ""         # an aggregator file (.safetensors, VGGT-1B key names) to start from instead of the seeded random init
    data_digest: str = ""
    n_classes: int = 0
    categories: list = field(default_factory=list)


# ---- data -------------------------------------------------------------------------------------------
@dataclass
class Sets:
    rgb: np.ndarray       # [N, S, H, W, 3] uint8
    depth: np.ndarray     # [N, S, H, W] float16 metres
    seg: np.ndarray       # [N, S, H, W] uint8
    K: np.ndarray         # [N, S, 3, 3]
    T: np.ndarray         # [N, S, 4, 4] world_from_camera
    episode: np.ndarray   # [N] index of the shard (episode) each set comes from
    views: np.ndarray     # [N, S] view names
    digest: str
    categories: tuple

    def __len__(self) -> int:
        return len(self.rgb)

    def take(self, idx) -> "Sets":
        return Sets(self.rgb[idx], self.depth[idx], self.seg[idx], self.K[idx], self.T[idx], self.episode[idx],
                    self.views[idx], self.digest, self.categories)


def shard_files(folder: Path) -> list[Path]:
    return sorted(p for p in Path(folder).rglob("*.npz") if not p.name.startswith("."))


def load_sets(folder: str | Path, views: int | None = None) -> Sets:
    """Every shard under `folder` in memory (sorted by path), the first `views` views of each set."""
    import hashlib
    folder = Path(folder)
    files = shard_files(folder) if folder.is_dir() else []
    if not files:
        raise FileNotFoundError(f"pretraining data {folder}: no sets (*.npz); make them with `make pretrain-data`")
    meta = json.loads((folder / "data.json").read_text()) if (folder / "data.json").exists() else {}
    parts = {k: [] for k in ("rgb", "depth", "seg", "K", "T", "views")}
    episode = []
    h = hashlib.sha256()
    for i, f in enumerate(files):
        with np.load(f) as z:
            for k in parts:
                a = z[k]
                parts[k].append(a[:, :views] if views else a)
            episode.append(np.full(len(z["rgb"]), i))
        h.update(f.relative_to(folder).as_posix().encode())
        h.update(f.stat().st_size.to_bytes(8, "little"))
    S = {a.shape[1] for a in parts["rgb"]}
    if len(S) != 1 or (views and S != {views}):
        raise ValueError(f"pretraining data {folder}: sets of {sorted(S)} views; asked for {views}")
    return Sets(*(np.concatenate(parts[k]) for k in ("rgb", "depth", "seg", "K", "T")), np.concatenate(episode),
                np.concatenate(parts["views"]), h.hexdigest()[:16], tuple(meta.get("categories", ())))


def batch_tensors(sets: Sets, idx: np.ndarray, n_classes: int, patch: int,
                  device: torch.device | str = "cpu") -> tuple[torch.Tensor, Target]:
    dev = torch.device(device)
    images = torch.from_numpy(sets.rgb[idx]).to(dev).permute(0, 1, 4, 2, 3).float() / 255.0
    target = normalise(torch.from_numpy(sets.depth[idx].astype(np.float32)).to(dev), torch.from_numpy(sets.K[idx]).float().to(dev),
                       torch.from_numpy(sets.T[idx]).float().to(dev), torch.from_numpy(sets.seg[idx]).to(dev), n_classes, patch)
    return images, target


def split_val(sets: Sets, n_val: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Training and validation set indices, split by episode (a held-out episode's sets all go to validation)."""
    eps = np.unique(sets.episode)
    rng = np.random.default_rng([seed, 11])
    order = rng.permutation(eps)
    val = []
    for e in order:
        if sum(len(v) for v in val) >= n_val or len(val) >= len(eps) - 1:
            break
        val.append(np.flatnonzero(sets.episode == e))
    val_idx = np.concatenate(val) if val and n_val > 0 else np.zeros(0, int)
    train_idx = np.setdiff1d(np.arange(len(sets)), val_idx)
    return train_idx, val_idx


# ---- the run -------------------------------------------------------------------------------------------
def lr_at(step: int, spec: PretrainSpec) -> float:
    """Linear warm-up, then cosine to 10% of lr."""
    if step < spec.warmup:
        return spec.lr * (step + 1) / spec.warmup
    t = (step - spec.warmup) / max(1, spec.steps - spec.warmup)
    return spec.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, t))))


def autocast(precision: str, device: torch.device | str = "cpu"):
    if precision == "bf16":
        return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def head_options(spec: PretrainSpec) -> dict:
    """The PretrainModel options a spec's heads need (the same at a run's start and when it is loaded)."""
    return {"depth_head": spec.depth_head, "point_head": spec.point_weight > 0,
            "layout_width": spec.layout_width if spec.layout_weight > 0 else 0,
            "token_points": spec.token_point_weight > 0, "token_point_groups": spec.token_point_groups}


def build_model(spec: PretrainSpec) -> PretrainModel:
    """The model at its initialisation: the aggregator from the project's seeded random weights (as
    `random:<config>` builds it), the heads from torch's seeded init."""
    from .loading import random_state_dict
    cfg = CONFIGS[spec.config]
    torch.manual_seed(spec.init_seed)
    model = PretrainModel(cfg, spec.n_classes, freeze_aggregator=spec.freeze_aggregator, **head_options(spec))
    if spec.init_from:      # fine-tune, or (with freeze_aggregator) train new heads on a pretrained aggregator
        from safetensors.torch import load_file
        path = Path(spec.init_from)
        if not path.is_file():
            raise FileNotFoundError(f"init_from {path}: no such aggregator file (an aggregator.safetensors of a run)")
        try:
            model.load_aggregator(load_file(str(path)))
        except RuntimeError as e:
            raise ValueError(f"init_from {path}: not a {spec.config} aggregator ({str(e).splitlines()[0]})") from None
    else:
        model.load_aggregator(random_state_dict(cfg, spec.init_seed))
    return model


class Pretrainer:
    def __init__(self, spec: PretrainSpec, sets: Sets, out: str | Path, progress: bool = True, device: str = "auto"):
        from policy.device import select_device
        self.device = select_device(device)
        if spec.config not in CONFIGS:
            raise ValueError(f"config {spec.config!r}: unknown; valid: {', '.join(CONFIGS)}")
        if spec.precision not in ("fp32", "bf16"):
            raise ValueError(f"precision {spec.precision!r}: valid: fp32, bf16")
        self.spec, self.sets, self.out, self.progress = spec, sets, Path(out), progress
        spec.data_digest = sets.digest
        spec.categories = list(sets.categories)
        spec.n_classes = len(sets.categories) or int(sets.seg.max()) + 1
        self.cfg: VGGTConfig = CONFIGS[spec.config]
        self.train_idx, self.val_idx = split_val(sets, spec.val_sets, spec.seed)
        self.metrics = self.out / "metrics.jsonl"

    def check_resumable(self, saved: dict) -> None:
        mine, theirs = asdict(self.spec), saved["spec"]
        old = {"depth_head": "patch", "init_from": "", "point_weight": 0.0, "seg_object_weight": 1.0, "layout_weight": 0.0, "layout_width": 64,
               "token_point_weight": 0.0, "token_point_groups": "classes"}  # what runs before these options had
        for key in ("config", "batch", "views", "lr", "seed", "seg_weight", "seg_object_weight", "point_weight", "layout_weight", "layout_width", "token_point_weight", "token_point_groups", "depth_head", "freeze_aggregator",
                    "data_digest", "init_seed", "init_from"):
            if mine[key] != theirs.get(key, old.get(key)):
                raise ValueError(f"{self.out / STATE}: {key} {theirs.get(key)!r} of the run there differs from "
                                 f"{mine[key]!r}; pass the same options, or another NAME=")

    def run(self, budget_s: float = 0.0, stop_at: int | None = None) -> Path | None:
        """Train to spec.steps (resuming from state.pt); returns the saved aggregator's path. With
        `budget_s` > 0 (seconds) or `stop_at` (a step), stop there instead, state saved, and return None:
        the next call continues (training in several stretches)."""
        from policy.training import StopSignal, TrainingStopped, keep_rows_until, plot_losses
        from tqdm import tqdm
        spec = self.spec
        self.out.mkdir(parents=True, exist_ok=True)
        model = build_model(spec).to(self.device)
        params = [p for p in model.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(params, lr=spec.lr, weight_decay=spec.weight_decay)
        start = 0
        if (self.out / STATE).exists():
            saved = torch.load(self.out / STATE, map_location=self.device, weights_only=False)
            self.check_resumable(saved)
            model.load_state_dict(saved["model"])
            opt.load_state_dict(saved["opt"])
            start = saved["step"]
        keep_rows_until(self.metrics, "step", start)
        write_json(self.out / "config.json", {"spec": asdict(spec), "vggt_config": asdict(self.cfg),
                                              "train_sets": len(self.train_idx), "val_sets": len(self.val_idx)})
        bar = tqdm(total=spec.steps, initial=start, desc=f"pretrain {self.out.name}", unit="step",
                   disable=not self.progress, dynamic_ncols=True)
        step, t_last, n_last = start, time.perf_counter(), start
        t_start = t_last
        with StopSignal() as stop:
            while step < spec.steps:
                if (stop_at is not None and step >= stop_at) or (budget_s > 0 and time.perf_counter() - t_start > budget_s):
                    self.save_state(model, opt, step)
                    bar.close()
                    return None
                rng = np.random.default_rng([spec.seed, step])
                idx = rng.choice(self.train_idx, size=spec.batch, replace=len(self.train_idx) < spec.batch)
                images, target = batch_tensors(self.sets, idx, spec.n_classes, self.cfg.patch_size, self.device)
                for g in opt.param_groups:
                    g["lr"] = lr_at(step, spec)
                model.train()
                with autocast(spec.precision, self.device):
                    out = model(images)
                loss, parts = total_loss(out, target, spec.seg_weight, spec.point_weight, spec.seg_object_weight,
                                         spec.layout_weight, spec.token_point_weight)
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"pretraining loss is {float(loss)} at step {step}; lower LR=")
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, spec.clip)
                opt.step()
                step += 1
                bar.update(1)
                row = None
                if step % spec.log_every == 0 or step == spec.steps:
                    now = time.perf_counter()
                    sps = (step - n_last) / max(now - t_last, 1e-9)
                    t_last, n_last = now, step
                    row = {"step": step, "train_loss": parts["loss"], **{k: v for k, v in parts.items() if k != "loss"},
                           "lr": lr_at(step - 1, spec), "steps_per_s": sps, "images_per_s": sps * spec.batch * spec.views}
                    bar.set_postfix(loss=f"{parts['loss']:.3f}", depth=f"{parts['depth']:.3f}", cam=f"{parts['camera']:.3f}")
                if len(self.val_idx) and (step % spec.val_every == 0 or step == spec.steps):
                    row = row or {"step": step}
                    row.update({f"val_{k}": v for k, v in self.validate(model).items()})
                    row["val_loss"] = row["val_loss_total"]
                if row is not None:
                    with open(self.metrics, "a") as f:
                        f.write(json.dumps(row) + "\n")
                if step % spec.save_every == 0 or step == spec.steps or stop.requested:
                    self.save_state(model, opt, step)
                if stop.requested:
                    bar.close()
                    raise TrainingStopped(f"pretraining stopped at step {step}; its state is saved in "
                                          f"{self.out / STATE}: rerun the same command to continue", stop.requested)
        bar.close()
        self.save_final(model, step)
        plot_losses(self.metrics, self.out / "loss.png", title=f"pretraining {self.out.name} ({spec.config})")
        return self.out / WEIGHTS

    @torch.no_grad()
    def validate(self, model: PretrainModel) -> dict:
        model.eval()
        sums, n = {}, 0
        for i in range(0, len(self.val_idx), self.spec.batch):
            idx = self.val_idx[i:i + self.spec.batch]
            images, target = batch_tensors(self.sets, idx, self.spec.n_classes, self.cfg.patch_size, self.device)
            with autocast(self.spec.precision, self.device):
                out = model(images)
            _, parts = total_loss(out, target, self.spec.seg_weight, self.spec.point_weight,
                                  self.spec.seg_object_weight, self.spec.layout_weight, self.spec.token_point_weight)
            parts["loss_total"] = parts.pop("loss")
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + v * len(idx)
            n += len(idx)
        return {k: v / n for k, v in sums.items()}

    def save_state(self, model, opt, step: int) -> None:
        with atomic_path(self.out / STATE) as tmp:
            torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "step": step, "spec": asdict(self.spec)}, tmp)

    def save_final(self, model: PretrainModel, step: int) -> None:
        from safetensors.torch import save_file
        meta = {"config": self.spec.config, "steps": str(step), "data_digest": self.sets.digest,
                INPUT_SIZE_KEY: str(self.sets.rgb.shape[2]),   # the input size the backbone learnt at: features' default
                "format": "VGGT aggregator (facebook/VGGT-1B key names), pretrained by geoaware make pretrain-backbone"}
        with atomic_path(self.out / WEIGHTS) as tmp:
            save_file(model.aggregator_state(), str(tmp), metadata=meta)
        heads = {k: v.cpu() for k, v in model.state_dict().items() if not k.startswith("aggregator.")}
        with atomic_path(self.out / HEADS) as tmp:
            torch.save({"heads": heads, "spec": asdict(self.spec), "step": step}, tmp)


def load_pretrained(folder: str | Path) -> tuple[PretrainModel, PretrainSpec]:
    """A finished run's model (aggregator + heads) and spec."""
    from safetensors.torch import load_file
    folder = Path(folder)
    if not (folder / WEIGHTS).exists() or not (folder / HEADS).exists():
        raise FileNotFoundError(f"{folder}: no finished pretraining run ({WEIGHTS} and {HEADS}); "
                                f"run `make pretrain-backbone` (it resumes) first")
    saved = torch.load(folder / HEADS, map_location="cpu", weights_only=False)
    spec = PretrainSpec(**{"depth_head": "patch", "layout_width": 64, **saved["spec"]})   # runs before these options
    model = PretrainModel(CONFIGS[spec.config], spec.n_classes, freeze_aggregator=True, **head_options(spec))
    model.load_aggregator(load_file(str(folder / WEIGHTS)))
    missing = model.load_state_dict(saved["heads"], strict=False)
    if missing.unexpected_keys or any(not k.startswith("aggregator.") for k in missing.missing_keys):
        raise ValueError(f"{folder / HEADS}: heads do not fit the {spec.config} model ({missing})")
    return model.eval(), spec
