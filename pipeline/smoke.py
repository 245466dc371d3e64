"""`make demo`: the smoke run, the whole pipeline small on an embedded default (about 15 minutes on
2 CPU cores).

scripted-expert demos for two LIBERO-Object tasks -> features with `vggt-tiny` (RANDOM WEIGHTS: a
smoke run, not a result) -> a short training -> evaluation on `original` and one unseen view ->
`$ARTIFACTS/smoke/report.md`. Everything lives under `$ARTIFACTS/smoke/`; each stage is resumable,
so a rerun reuses what finished. The same chain as the learning check (pipeline/learn_check.py), smaller.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from common.files import write_text

from .config import parse
from .learn_check import Stages
from .paths import relative, run_dir, smoke_root

BANNER = ("RANDOM WEIGHTS: the backbone is vggt-tiny, a random-weight configuration of the VGGT "
          "architecture. This is a smoke run of the pipeline, not a result.")


@dataclass
class SmokeConfig:
    """Run demos -> features -> train -> eval small, end to end."""
    tasks: str = field(default="0,1", metadata={"help": "LIBERO-Object tasks"})
    n: int = field(default=10, metadata={"help": "scripted demos per task"})
    steps: int = field(default=1500, metadata={"help": "training steps"})
    batch: int = field(default=32, metadata={"help": "training batch"})
    views: str = field(default="original,unseen_left", metadata={"help": "evaluation views"})
    episodes: int = field(default=2, metadata={"help": "evaluation episodes per task and view"})
    max_steps: int | None = field(default=None, metadata={"help": "evaluation step limit (default: the suite's, 280)"})
    workers: int = field(default=2, metadata={"help": "simulator worker processes"})
    artifacts: str | None = field(default=None, metadata={"help": "data root (the smoke run uses <root>/smoke)"})


def run_smoke(cfg: SmokeConfig, progress: bool = True) -> Path:
    from policy.training import TrainConfig

    from .eval import EvalConfig
    root = smoke_root(cfg.artifacts)
    print(f"smoke: {BANNER}\nsmoke: everything under {root}")
    stages = Stages("smoke", root)
    stages.demos(cfg.tasks, cfg.n, 0.0, cfg.workers)
    store = stages.features(cfg.tasks, "vggt-tiny", progress)
    tc = TrainConfig(steps=cfg.steps, batch=cfg.batch, val_every=250, ckpt_every=500, log_every=50)
    ckpt = stages.train("train", tc, store, run_dir(f"smoke_tiny_{cfg.steps}", root), progress)
    out = stages.eval("eval", EvalConfig(suite="object", ckpt=str(ckpt), tasks=cfg.tasks, views=cfg.views,
                                         episodes=cfg.episodes, max_steps=cfg.max_steps, workers=cfg.workers,
                                         artifacts=str(root)), progress)
    return write_report(cfg, root, store, ckpt, out, stages.times)


def write_report(cfg: SmokeConfig, root: Path, store: Path, ckpt: Path, out: Path, times: dict) -> Path:
    metrics = [json.loads(x) for x in (ckpt.parent / "metrics.jsonl").read_text().splitlines() if x.strip()]
    first, last = metrics[0], metrics[-1]
    val = [m["val_loss"] for m in metrics if m.get("val_loss") is not None]
    rel = lambda p: relative(p, root)  # noqa: E731 - paths in the report are relative to its folder
    lines = ["# make demo: the pipeline end to end, small (smoke run)", "", f"**{BANNER}**", "",
             f"* demos: {cfg.n} scripted-expert demos for each of LIBERO-Object tasks {cfg.tasks} (`demos/object`)",
             f"* features: `{rel(store)}`",
             f"* training: {cfg.steps} steps, batch {cfg.batch}; train loss {first['train_loss']:.4f} (step {first['step']}) -> "
             f"{last['train_loss']:.4f} (step {last['step']})" + (f", last validation loss {val[-1]:.4f}" if val else "")
             + f"; curve `{rel(ckpt.parent / 'loss.png')}`",
             f"* evaluation: `{rel(out)}`", "",
             "Stage times: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in times.items()), "",
             (out / "results.md").read_text()]
    return write_text(root / "report.md", "\n".join(lines))


def main(argv: list[str] | None = None) -> None:
    print(run_smoke(parse(SmokeConfig, argv, prog="make demo")))
