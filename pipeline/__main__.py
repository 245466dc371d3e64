"""`python -m pipeline <stage> [--option value ...]`; `python -m pipeline <stage> --help` lists options."""
from __future__ import annotations

import importlib
import os
import signal
import sys

from sims.threads import passive_openmp

passive_openmp()   # before torch is imported (sims/threads.py says why)

STAGES = {
    "render": ("pipeline.render", "re-render stored demos at other camera views (from their states)"),
    "views": ("pipeline.views_sheet", "contact sheet PNG of every named view, first task of each suite"),
    "demos": ("pipeline.demos", "scripted-expert demos in the official LIBERO HDF5 layout (CALVIN: --source imports its dataset)"),
    "features": ("pipeline.features", "frozen VGGT tokens of every demo frame into a zarr feature store"),
    "features-verify": ("pipeline.features_verify", "report on a feature store: completeness, size, int8 error"),
    "train": ("pipeline.train", "train projector + trunk + head from the feature store alone"),
    "eval": ("pipeline.eval", "rollouts in LIBERO or CALVIN with the live backbone on the training and unseen views"),
    "analyze": ("pipeline.analyze", "view invariance of visual embeddings: demo frames re-rendered at other views"),
    "experiment": ("pipeline.experiment", "a grid of runs (PLAN=paper|layers): features, training, evaluation, report; resumable, SHARD=i/n"),
    "ablation": ("pipeline.ablation", "the layer ablation (the experiment plan `layers`), disk checked first"),
    "report": ("pipeline.report", "the paper's tables and plots from many runs' eval.json and analysis.json"),
    "coverage": ("pipeline.coverage", "scripted-expert success rate per task over its init states or placements (PLACEMENT=)"),
    "demo": ("pipeline.smoke", "the smoke run: the whole pipeline small (demos, vggt-tiny features, short training, eval)"),
    "learn-check": ("pipeline.learn_check", "does the loop learn, does the policy see? two Object (or CALVIN) tasks, vision policy, state and blind controls"),
    "pretrain-data": ("pipeline.pretrain_data", "multi-view sets (RGB, depth, segmentation, cameras) of LIBERO scenes for pretraining a backbone"),
    "pretrain-backbone": ("pipeline.pretrain", "pretrain a small VGGT aggregator on those sets with VGGT's objectives (resumable)"),
    "backbone-eval": ("pipeline.backbone_eval", "a pretrained backbone's depth, camera, segmentation and probe errors on held-out scenes and views"),
    "import": ("pipeline.import_data", "a LeRobot v3.0 dataset (folder or hub repo id) -> demo files in LIBERO's HDF5 layout"),
    "export": ("pipeline.export", "demo files (any rendered view) -> a LeRobot v3.0 dataset (parquet + AV1/H.264 video)"),
    "download": ("pipeline.download", "the official LIBERO demo files of a suite from the Hub (resumable)"),
}


def usage() -> str:
    lines = ["usage: python -m pipeline <stage> [options]", "", "stages:"]
    lines += [f"  {k:<12} {v[1]}" for k, v in STAGES.items()]
    return "\n".join(lines)


def interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0 if argv else 2
    stage, rest = argv[0], argv[1:]
    if stage not in STAGES:
        print(f"error: unknown stage {stage!r}; valid: {', '.join(STAGES)}", file=sys.stderr)
        return 2
    module = importlib.import_module(STAGES[stage][0])
    from sims.threads import WorkerDied   # light: no torch, no simulator
    try:
        module.main(rest)
    except (ValueError, FileNotFoundError, KeyError, OverflowError, FloatingPointError, WorkerDied) as e:
        if os.environ.get("GEOAWARE_DEBUG"):
            raise
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        if getattr(e, "signum", None) is not None:       # policy.training.TrainingStopped: its checkpoint is written
            print(f"interrupted: {e}", file=sys.stderr)
            return 128 + e.signum
        kept = ("nothing of this import was kept (it is all or nothing)" if stage == "import"
                else "finished files are kept, partial ones were removed")
        print(f"interrupted: {kept}", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, interrupt)   # a SIGTERM (preemption, `kill`) unwinds as Ctrl-C does: partial
    sys.exit(main())                            # files are removed, a training writes its checkpoint first
