"""`make train SUITE=long [POLICY=geoaware|state] [HEAD=mlp|vqbet] [STEPS=150000] [BATCH=64] [LR=1e-4] [SEED=0] [RESUME=1] [NPROC=N]`

Trains projector + trunk + head by behaviour cloning from the feature store alone (no backbone, no
images): the loop is policy/training.py; this stage finds the store and names the run,
`$ARTIFACTS/runs/<run>/` (default name `<suite>_<policy>_<head>_s<seed>`). Under
`torchrun --nproc_per_node=N -m pipeline train ...` it trains with DDP. A rerun on a complete run
(RESUME=1, or the same settings) says so and stops before torch is imported.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from policy.train_config import TrainConfig, finished_run

from .config import parse
from .paths import find_store, run_dir


@dataclass
class TrainStageConfig(TrainConfig):
    """Train a policy from a feature store."""
    suite: str = field(default="object", metadata={"help": "suite whose feature store to train on"})
    store: str | None = field(default=None, metadata={"help": "feature store path (default: the only store of the suite)"})
    run_name: str | None = field(default=None, metadata={"help": "run name (default <suite>_<policy>_<head>_s<seed>)"})
    artifacts: str | None = field(default=None, metadata={"help": "data root"})


def run(cfg: TrainStageConfig, progress: bool = True) -> Path:
    from cache.store import FeatureStore
    from sims.suites import get_suite
    suite = get_suite(cfg.suite).name
    store = Path(cfg.store) if cfg.store else find_store(suite, cfg.artifacts)
    recorded = FeatureStore(store).fingerprint.get("suite")
    if recorded != suite:
        raise ValueError(f"feature store {store} is for suite {recorded!r}, not {suite!r}")
    name = cfg.run_name or f"{suite}_{cfg.policy}_{cfg.head}_s{cfg.seed}"
    settings = TrainConfig(**{k: getattr(cfg, k) for k in TrainConfig.__dataclass_fields__})
    out = run_dir(name, cfg.artifacts)
    done = finished_run(settings, store, out)   # a finished run: said before torch is imported
    if done is not None:
        return done
    from policy.training import train
    return train(settings, store, out, progress=progress)


def main(argv: list[str] | None = None) -> None:
    path = run(parse(TrainStageConfig, argv, prog="make train"))
    if int(os.environ.get("RANK", 0)) == 0:
        print(path)
