"""The training settings, and whether a run is already finished: both without torch, so that a
stage parses its options and answers "nothing to do" on a finished run before torch is imported
(the training loop itself is policy/training.py).

    finished_step(cfg, store_path, run_dir)   -> the step of the run's complete checkpoint, or None
    finished_run(cfg, store_path, run_dir)    -> its last.pt, after printing that there is nothing to do
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

from .checkpoint import peek_checkpoint
from .configs import FINE_SCALE_M, BakuConfig, ProjectorConfig, TrunkConfig

# Settings that do not change what a finished run holds: a rerun that differs only in these is the same run.
RERUN_FREE = ("resume", "device", "threads", "tensorboard")
# Policies whose defaults follow upstream BAKU (siddhanthaldar/BAKU): orthogonal init, an output Linear after
# the trunk, weight decay on every parameter, and (MLP head, no loss= given) its Gaussian NLL. Every other
# policy keeps the project's choices; each knob can be set either way for any policy.
UPSTREAM_BAKU = ("baku", "evo0")


@dataclass
class TrainConfig:
    """Training settings (the stage adds where the store and the run live)."""
    policy: str = field(default="geoaware", metadata={"help": "geoaware; baselines: baku (ResNet-18 image encoder trained from scratch), evo0 (BAKU with the frozen backbone's final-layer tokens fused in by cross-attention); controls: state (privileged object poses instead of vision tokens, DIAGNOSTIC), blind (no observation token)"})
    head: str = field(default="mlp", metadata={"help": "action head: mlp or vqbet (policy/heads.py)"})
    steps: int = field(default=150_000, metadata={"help": "optimiser steps"})
    batch: int = field(default=64, metadata={"help": "batch size (per rank)"})
    lr: float = field(default=1e-4, metadata={"help": "AdamW learning rate"})
    weight_decay: float = field(default=1e-4, metadata={"help": "AdamW weight decay (2-D+ weights only, unless decay_all)"})
    decay_all: Optional[bool] = field(default=None, metadata={"help": "weight decay on every parameter, biases and norms too (upstream BAKU's); default: on for baku/evo0, off otherwise"})
    init: str = field(default="auto", metadata={"help": "weight init of the trunk, head and language/proprio encoders: default (PyTorch's, ACTION token N(0, 0.02)) or orthogonal (upstream BAKU's; ACTION token N(0, 1)); auto: orthogonal for baku/evo0"})
    out_proj: Optional[bool] = field(default=None, metadata={"help": "a Linear(width, width) after the trunk's final LayerNorm (upstream BAKU's GPT head); default: on for baku/evo0, off otherwise"})
    warmup: int = field(default=0, metadata={"help": "linear warm-up steps"})
    cosine: bool = field(default=False, metadata={"help": "cosine decay to 0 after warm-up"})
    clip: float = field(default=0.0, metadata={"help": "gradient-norm clipping (0 = off)"})
    head_options: str = field(default="", metadata={"help": "head settings, key=value,... (e.g. VQ-BeT's primary_weight=5,offset_weight=100; the MLP head's loss=mse|nll|l1, default nll for baku/evo0, mse otherwise)"})
    vq_steps: int = field(default=5000, metadata={"help": "VQ-BeT stage 1: VQ-VAE steps on the training action chunks"})
    vq_lr: float = field(default=1e-3, metadata={"help": "VQ-BeT stage 1: Adam learning rate (reference: 1e-3)"})
    vq_batch: int = field(default=512, metadata={"help": "VQ-BeT stage 1: chunks per step"})
    chunk: int = field(default=10, metadata={"help": "action chunk length K"})
    state_fine_scale: float = field(default=FINE_SCALE_M, metadata={"help": "POLICY=state: also tanh(object offset to the hand / this, m); 0 = off"})
    # The model options below (d_conv, conv_layers, shared_projector, proj_norm, dropout, aug) are defined once,
    # in the model configs (policy/configs.py: ProjectorConfig.d_conv / .conv_layers / .shared / .norm,
    # TrunkConfig.dropout, BakuConfig.aug): these fields are their CLI names and take their defaults from there
    d_conv: int = field(default=ProjectorConfig.d_conv, metadata={"help": "projector conv channels"})
    conv_layers: int = field(default=ProjectorConfig.conv_layers, metadata={"help": "projector conv layers per backbone layer"})
    shared_projector: bool = field(default=ProjectorConfig.shared, metadata={"help": "one projector for both views"})
    proj_norm: str = field(default=ProjectorConfig.norm, metadata={"help": "token normalisation before the projector's conv: none (the paper's) or layernorm (per layer, over channels, as VGGT's heads)"})
    dropout: float = field(default=TrunkConfig.dropout, metadata={"help": "trunk dropout"})
    aug: str = field(default=BakuConfig.aug, metadata={"help": "image augmentation of policies that see frames (baku, evo0): none or shift (random shift, DrQ)"})
    val_frac: float = field(default=0.1, metadata={"help": "fraction of each task's demos held out for validation"})
    val_every: int = field(default=1000, metadata={"help": "validation every N steps"})
    val_batches: int = field(default=4, metadata={"help": "batches per validation"})
    ckpt_every: int = field(default=5000, metadata={"help": "checkpoint every N steps"})
    log_every: int = field(default=100, metadata={"help": "metrics line every N steps"})
    seed: int = field(default=0, metadata={"help": "seed (weights, dropout, batches)"})
    resume: bool = field(default=False, metadata={"help": "continue from the run's last checkpoint"})
    device: str = field(default="auto", metadata={"help": "auto, cpu or cuda"})
    tensorboard: bool = field(default=False, metadata={"help": "also log to TensorBoard (needs tensorboard installed)"})
    threads: int = field(default=16, metadata={"help": "reader threads"})

    def __post_init__(self):
        """Resolve the per-policy defaults (UPSTREAM_BAKU): what a run records is what it trained with."""
        upstream = self.policy in UPSTREAM_BAKU
        if self.init == "auto":
            self.init = "orthogonal" if upstream else "default"
        if self.out_proj is None:
            self.out_proj = upstream
        if self.decay_all is None:
            self.decay_all = upstream
        if upstream and self.head == "mlp" and "loss=" not in self.head_options.replace(" ", ""):
            self.head_options = ",".join(filter(None, [self.head_options.strip(), "loss=nll"]))

    def validate(self) -> None:
        from .factory import POLICIES
        from .heads import HEADS
        if self.policy not in POLICIES:
            raise ValueError(f"unknown policy {self.policy!r}; valid: {', '.join(POLICIES)}")
        if self.head not in HEADS:
            raise ValueError(f"unknown head {self.head!r}; valid: {', '.join(HEADS)}")
        self.check_values()

    def check_values(self) -> None:
        """The checks that need no registry (no torch)."""
        for name in ("steps", "batch", "chunk", "val_every", "ckpt_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.init not in ("default", "orthogonal"):
            raise ValueError(f"init must be default, orthogonal or auto, got {self.init!r}")


def finished_step(cfg: TrainConfig, store_path: str | Path, run_dir: str | Path) -> int | None:
    """The step of `run_dir/last.pt` when that run is already complete for this request, else None (the
    training loop then resumes, trains, or refuses to overwrite). Complete: a stage-2 checkpoint of at
    least `cfg.steps` steps, of the same policy and head, trained on a store with the same backbone and
    layers as `store_path`, and, without `resume`, with these very settings (except RERUN_FREE).
    Reads the checkpoint's pickle only (no torch)."""
    cfg.check_values()
    path = Path(run_dir) / "last.pt"
    if not path.is_file():
        return None
    try:
        from cache.store import FeatureStore
        ck = peek_checkpoint(path)
        fp = FeatureStore(store_path).fingerprint
        same_store = ck["store_fingerprint"]["backbone"] == fp["backbone"] and ck["layers"] == fp["layers"]
        # an option added after the checkpoint was written counts at its default (older runs stay complete)
        theirs = {k: v for k, v in {**asdict(TrainConfig()), **ck["train_config"]}.items() if k not in RERUN_FREE}
    except Exception:  # noqa: BLE001 - unreadable checkpoint or store: the training loop says what is wrong
        return None
    ours = {k: v for k, v in asdict(cfg).items() if k not in RERUN_FREE}
    compared = ("policy", "head") if cfg.resume else tuple(ours)
    same = all(k in theirs and theirs[k] == ours[k] for k in compared) and (cfg.resume or set(theirs) == set(ours))
    if ck.get("stage", 2) != 2 or ck["step"] < cfg.steps or not same_store or not same:
        return None
    return int(ck["step"])


def finished_run(cfg: TrainConfig, store_path: str | Path, run_dir: str | Path) -> Path | None:
    """`run_dir/last.pt` when the run is already complete (finished_step), after saying so; else None."""
    step = finished_step(cfg, store_path, run_dir)
    if step is None:
        return None
    path = Path(run_dir) / "last.pt"
    print(f"train: {path} is complete ({step} steps, {cfg.steps} asked); nothing to do")
    return path
