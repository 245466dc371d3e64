"""`make learn-check [POLICY=state,geoaware] [STEPS=..] [SEED=0] [EPISODES=20] [WORKERS=2]`

Does the whole loop learn? Unit tests prove the parts; a misaligned observation/action index, a flip
or resize that differs between the cache and the live path, a normalisation saved but not applied,
or a wrong gripper sign all train happily and then succeed 0% of the time. This experiment runs
the real loop on the CPU and reports success in the simulator:

  scripted demos (N per task, two LIBERO-Object tasks) -> features with a small RANDOM-WEIGHT VGGT
  (`vggt-tiny`: the pretrained weights are not available here) -> train the GeoAware policy (MLP head)
  -> evaluate on `original` and one unseen view, EPISODES per task over the fixed init states;
  and the same with POLICY=state, a DIAGNOSTIC control whose vision tokens are replaced by the
  simulator's object poses (never a baseline): it separates "the pipeline is wrong" from "the
  features are weak".

Everything lives under `$ARTIFACTS/learn-check/`; every stage resumes. Output: `report.md` (table,
targets, command, seed, stage times), `curves.png` (both training curves), `summary.json`.
Targets (issue 9): state control >= 80% on `original`; vision policy >= 50% on `original`.
"""
from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

from .config import parse
from .paths import artifacts_root

BANNER = ("RANDOM WEIGHTS: the vision policy's backbone is vggt-tiny with random weights (no pretrained VGGT "
          "here); its numbers test the pipeline, not the method.")
TARGETS = {"state": 0.80, "geoaware": 0.50}   # success on the original view
POLICY_LABEL = {"geoaware": "GeoAware (vision, random-weight vggt-tiny)",
                "state": "state control (privileged object poses, DIAGNOSTIC)"}


@dataclass
class LearnCheckConfig:
    """Learning check: demos -> features -> train -> eval on two LIBERO-Object tasks, plus the state control."""
    tasks: str = field(default="0,1", metadata={"help": "LIBERO-Object tasks"})
    n: int = field(default=50, metadata={"help": "scripted demos per task"})
    noise: float = field(default=0.1, metadata={"help": "demo action noise (DART: executed, the expert's correction is the label)"})
    policies: str = field(default="state,geoaware", metadata={"help": "state (the diagnostic control, run first: it is quick) and/or geoaware"})
    steps: int = field(default=6000, metadata={"help": "training steps of the vision policy (~25 min on 2 CPU cores)"})
    state_steps: int = field(default=4000, metadata={"help": "training steps of the state control"})
    batch: int = field(default=64, metadata={"help": "training batch"})
    lr: float = field(default=1e-4, metadata={"help": "learning rate"})
    views: str = field(default="original,unseen_left", metadata={"help": "evaluation views"})
    episodes: int = field(default=20, metadata={"help": "evaluation episodes per task and view (init states 0..N-1)"})
    max_steps: Optional[int] = field(default=None, metadata={"help": "evaluation step limit (default: the suite's, 280)"})
    workers: int = field(default=2, metadata={"help": "simulator processes (demos and evaluation)"})
    seed: int = field(default=0, metadata={"help": "training seed"})
    backbone: str = field(default="vggt-tiny", metadata={"help": "backbone of the vision policy's features"})
    artifacts: Optional[str] = field(default=None, metadata={"help": "data root (the check uses <root>/learn-check)"})


def _rows(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def run_check(cfg: LearnCheckConfig, argv: list[str] | None = None, progress: bool = True) -> Path:
    from .demos import DemosConfig, generate
    from .eval import EvalConfig, evaluate
    from .features import FeaturesConfig, run
    from .train import TrainConfig, plot_losses, train

    policies = [p.strip() for p in cfg.policies.split(",") if p.strip()]
    bad = [p for p in policies if p not in TARGETS]
    if bad or not policies:
        raise ValueError(f"policies {cfg.policies!r}: valid entries are geoaware, state")
    root = artifacts_root(cfg.artifacts) / "learn-check"
    root.mkdir(parents=True, exist_ok=True)
    print(f"learn-check: {BANNER}\nlearn-check: everything under {root}")
    times: dict[str, float] = {}

    def stage(name: str, fn):
        t = time.perf_counter()
        out = fn()
        times[name] = time.perf_counter() - t
        print(f"learn-check: {name} took {times[name] / 60:.1f} min")
        return out

    stage("demos", lambda: generate(DemosConfig(suite="object", tasks=cfg.tasks, n=cfg.n, noise=cfg.noise, workers=cfg.workers,
                                                artifacts=str(root))))
    store = stage("features", lambda: run(FeaturesConfig(suite="object", tasks=cfg.tasks, backbone=cfg.backbone,
                                                         artifacts=str(root)), progress=progress).path)
    runs, evals = {}, {}
    for policy in policies:
        steps = cfg.steps if policy == "geoaware" else cfg.state_steps
        run_name = f"learncheck_{policy}_mlp_s{cfg.seed}_{steps}"
        run_dir = root / "runs" / run_name
        tc = TrainConfig(suite="object", store=str(store), policy=policy, head="mlp", steps=steps, batch=cfg.batch,
                         lr=cfg.lr, seed=cfg.seed, val_every=max(1, min(500, steps)), ckpt_every=max(1, min(1000, steps)),
                         log_every=max(1, min(100, steps)), run_name=run_name,
                         resume=(run_dir / "last.pt").exists(), artifacts=str(root))
        ckpt = stage(f"train {policy}", lambda: train(tc, progress=progress))
        runs[policy] = ckpt.parent
        ec = EvalConfig(suite="object", ckpt=str(ckpt), tasks=cfg.tasks, views=cfg.views, episodes=cfg.episodes,
                        max_steps=cfg.max_steps, workers=cfg.workers, name=f"learncheck_{cfg.episodes}ep")
        evals[policy] = stage(f"eval {policy}", lambda: evaluate(ec, progress=progress))
    plot_losses({p: d / "metrics.jsonl" for p, d in runs.items()}, root / "curves.png", "learn-check training curves")
    return write_report(cfg, root, store, runs, evals, times, argv)


def write_report(cfg: LearnCheckConfig, root: Path, store: Path, runs: dict, evals: dict, times: dict,
                 argv: list[str] | None) -> Path:
    from sims.suites import parse_tasks

    from .eval import summarize
    tasks = [t.name for t in parse_tasks("object", cfg.tasks)]
    summary = {"config": asdict(cfg), "store": str(store), "minutes": {k: round(v / 60, 2) for k, v in times.items()},
               "policies": {}}
    lines = ["# Learning check: the pipeline learns LIBERO-Object tasks from scripted demos", "",
             f"**{BANNER}** The state control is a DIAGNOSTIC on privileged simulator state, never a baseline.", "",
             f"Command: `python -m pipeline learn-check {' '.join(argv or [])}`".rstrip() + "  (`make learn-check`)",
             f"Seed {cfg.seed}; {cfg.n} scripted demos per task for LIBERO-Object tasks {cfg.tasks}; "
             f"evaluation: {cfg.episodes} episodes per task and view on init states 0..{cfg.episodes - 1}; "
             f"features `{store.name}`.", "",
             "The scripted demos start from LIBERO's 50 fixed init states, so the evaluation init states are "
             "among the training demos' (the rollouts themselves are closed loop and new).", ""]
    head = ["policy", "task", *cfg.views.split(",")]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for policy, out in evals.items():
        results = json.loads((out / "eval.json").read_text())
        eps = results["episodes"]
        views = results["meta"]["views"]
        table = summarize(eps, tasks, views)
        per_view = {}
        for v in views:
            got = [r["success"] for r in eps.values() if r["view"] == v]
            per_view[v] = sum(got) / len(got) if got else float("nan")
        for t in tasks:
            cells = [f"{100 * table[(t, v)][0]:.0f}% ({table[(t, v)][1]})" if (t, v) in table else "-" for v in views]
            lines.append(f"| {POLICY_LABEL[policy]} | {t} | " + " | ".join(cells) + " |")
        lines.append(f"| **{POLICY_LABEL[policy]}** | **mean** | " +
                     " | ".join(f"**{100 * per_view[v]:.1f}%**" for v in views) + " |")
        metrics = _rows(runs[policy] / "metrics.jsonl")
        val = [m["val_loss"] for m in metrics if m.get("val_loss") is not None]
        summary["policies"][policy] = {
            "success": per_view, "per_task": {f"{t}|{v}": table[(t, v)][0] for (t, v) in table},
            "target_original": TARGETS[policy], "met": per_view.get("original", 0.0) >= TARGETS[policy],
            "train_loss_first": metrics[0]["train_loss"], "train_loss_last": metrics[-1]["train_loss"],
            "val_loss_last": val[-1] if val else None, "steps": metrics[-1]["step"],
            "run": str(runs[policy]), "eval": str(out)}
    lines += [""]
    for policy, s in summary["policies"].items():
        o = s["success"].get("original", float("nan"))
        lines.append(f"* {POLICY_LABEL[policy]}: {100 * o:.1f}% on `original` (target >= {100 * s['target_original']:.0f}%: "
                     f"{'met' if s['met'] else 'NOT met'}); {s['steps']} steps, train loss {s['train_loss_first']:.4f} -> "
                     f"{s['train_loss_last']:.4f}" + (f", validation {s['val_loss_last']:.4f}" if s["val_loss_last"] else "")
                     + f"; run `{s['run']}`")
    lines += ["", "Unseen-view numbers are reported as they come: random weights carry no geometric prior, so no "
              "view invariance is expected from them.", "",
              "Stage times of this invocation (a finished stage is skipped and takes ~0): "
              + ", ".join(f"{k} {v / 60:.1f} min" for k, v in times.items())
              + f" (total {sum(times.values()) / 60:.1f} min, {os.cpu_count()} CPU cores, no GPU).", "",
              "Training curves: `curves.png`.", ""]
    for name, text in (("report.md", "\n".join(lines)), ("summary.json", json.dumps(summary, indent=1))):
        tmp = root / f".{name}.tmp"
        tmp.write_text(text)
        os.replace(tmp, root / name)
    return root / "report.md"


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[2:] if argv is None else argv
    cfg = parse(LearnCheckConfig, argv, prog="make learn-check")
    report = run_check(cfg, argv)
    print(report.read_text())
    print(report)
