"""`make demo`: the whole pipeline, small, on an embedded default (about 10 minutes on 2 CPU cores).

scripted-expert demos for two LIBERO-Object tasks -> features with `vggt-tiny` (RANDOM WEIGHTS: a
smoke run, not a result) -> a short training -> evaluation on `original` and one unseen view ->
`$ARTIFACTS/demo/report.md`. Everything lives under `$ARTIFACTS/demo/`, apart from real runs; each
stage is resumable, so a rerun reuses what finished.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from .config import parse
from .paths import artifacts_root

BANNER = ("RANDOM WEIGHTS: the backbone is vggt-tiny, a random-weight configuration of the VGGT "
          "architecture. This is a smoke run of the pipeline, not a result.")


@dataclass
class DemoConfig:
    """Run demos -> features -> train -> eval small, end to end."""
    tasks: str = field(default="0,1", metadata={"help": "LIBERO-Object tasks"})
    n: int = field(default=10, metadata={"help": "scripted demos per task"})
    steps: int = field(default=1500, metadata={"help": "training steps"})
    batch: int = field(default=32, metadata={"help": "training batch"})
    views: str = field(default="original,unseen_left", metadata={"help": "evaluation views"})
    episodes: int = field(default=2, metadata={"help": "evaluation episodes per task and view"})
    workers: int = field(default=2, metadata={"help": "simulator worker processes"})
    artifacts: str | None = field(default=None, metadata={"help": "data root (the demo uses <root>/demo)"})


def run_demo(cfg: DemoConfig) -> Path:
    from .demos import DemosConfig, generate
    from .eval import EvalConfig, evaluate
    from .features import FeaturesConfig, run
    from .train import TrainConfig, train

    root = artifacts_root(cfg.artifacts) / "demo"
    print(f"demo: {BANNER}\ndemo: everything under {root}")
    times = {}
    t = time.perf_counter()
    generate(DemosConfig(suite="object", tasks=cfg.tasks, n=cfg.n, workers=cfg.workers, artifacts=str(root)))
    times["demos"] = time.perf_counter() - t
    t = time.perf_counter()
    store = run(FeaturesConfig(suite="object", tasks=cfg.tasks, backbone="vggt-tiny", artifacts=str(root))).path
    times["features"] = time.perf_counter() - t
    t = time.perf_counter()
    run_name = f"demo_tiny_{cfg.steps}"
    run_dir = root / "runs" / run_name
    done = (run_dir / "last.pt").exists()
    ckpt = train(TrainConfig(suite="object", store=str(store), steps=cfg.steps, batch=cfg.batch, val_every=250,
                             ckpt_every=500, log_every=50, run_name=run_name, resume=done, artifacts=str(root)))
    times["train"] = time.perf_counter() - t
    t = time.perf_counter()
    out = evaluate(EvalConfig(suite="object", ckpt=str(ckpt), tasks=cfg.tasks, views=cfg.views,
                              episodes=cfg.episodes, workers=cfg.workers, artifacts=str(root)))
    times["eval"] = time.perf_counter() - t

    metrics = [json.loads(x) for x in (ckpt.parent / "metrics.jsonl").read_text().splitlines() if x.strip()]
    first, last = metrics[0], metrics[-1]
    val = [m["val_loss"] for m in metrics if m.get("val_loss") is not None]
    report = root / "report.md"
    lines = ["# make demo: the pipeline end to end, small", "", f"**{BANNER}**", "",
             f"* demos: {cfg.n} scripted-expert demos for each of LIBERO-Object tasks {cfg.tasks} "
             f"({root / 'demos' / 'object'})",
             f"* features: `{store}`",
             f"* training: {cfg.steps} steps, batch {cfg.batch}; train loss {first['train_loss']:.4f} (step {first['step']}) -> "
             f"{last['train_loss']:.4f} (step {last['step']})" + (f", last validation loss {val[-1]:.4f}" if val else "")
             + f"; curve `{ckpt.parent / 'loss.png'}`",
             f"* evaluation: `{out}`", "",
             "Stage times: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in times.items()), "",
             (out / "results.md").read_text()]
    tmp = report.with_name("report.md.tmp")
    tmp.write_text("\n".join(lines))
    tmp.replace(report)
    return report


def main(argv: list[str] | None = None) -> None:
    cfg = parse(DemoConfig, argv, prog="make demo")
    print(run_demo(cfg))
