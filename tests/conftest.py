"""Shared fixtures. Simulator fixtures are session-scoped: creating a LIBERO scene costs seconds."""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("HF_HUB_OFFLINE", "1")
from sims.threads import passive_openmp  # noqa: E402 - light (no torch); before torch is imported

passive_openmp()  # as pipeline/__main__.py: see there
torch_threads = os.environ.setdefault("OMP_NUM_THREADS", "2")


@pytest.fixture(scope="session")
def object_env():
    """LIBERO-Object task 0, both cameras at 128x128; tests restore the original view when done."""
    from sims.env import LiberoEnv
    env = LiberoEnv("object", 0, image_size=128)
    env.reset(0)
    yield env
    env.close()


@pytest.fixture()
def env(object_env):
    object_env.set_view("original")
    yield object_env
    object_env.set_view("original")


@pytest.fixture(scope="session")
def recorded_demo(object_env):
    """A short real rollout (random actions) recorded from init state 1 of LIBERO-Object task 0."""
    from sims.record import Recorder
    env = object_env
    env.set_view("original")
    obs = env.reset(1)
    rec = Recorder(env)
    rec.start(obs)
    rng = np.random.default_rng(0)
    for t in range(12):
        action = np.r_[rng.uniform(-0.5, 0.5, 6), 1.0 if t > 6 else -1.0]
        rec.add(obs, action)
        obs, _, _ = env.step(action)
    return rec.demo()


@pytest.fixture()
def demo_file(tmp_path, recorded_demo, object_env):
    from sims.demos import DemoWriter, demo_path
    path = demo_path(tmp_path / "demos", object_env.task.name)
    with DemoWriter(path, object_env.task, image_size=128) as w:
        w.add(recorded_demo)
        w.add(recorded_demo)
    return path


LENGTHS = (12, 11, 10, 9, 8, 7)


@pytest.fixture(scope="session")
def cache_demo_dir(tmp_path_factory, recorded_demo, object_env):
    """Six real demos of different lengths (prefixes of one recorded rollout), one task."""
    from dataclasses import replace
    from sims.demos import DemoWriter, demo_path
    folder = tmp_path_factory.mktemp("cache_demos")
    with DemoWriter(demo_path(folder, object_env.task.name), object_env.task, image_size=128) as w:
        for T in LENGTHS:
            w.add(replace(recorded_demo, **{k: getattr(recorded_demo, k)[:T] for k in (
                "actions", "states", "agentview", "wrist", "ee_states", "gripper_states", "joint_states", "robot_states")}))
    return folder


@pytest.fixture(scope="session")
def tiny_store(cache_demo_dir, tmp_path_factory):
    """fp16 feature store of `cache_demo_dir` with the vggt-tiny random-weight backbone."""
    from pipeline.features import FeaturesConfig, run
    out = tmp_path_factory.mktemp("store") / "fp16.zarr"
    return run(FeaturesConfig(suite="object", data=str(cache_demo_dir), backbone="vggt-tiny", out=str(out), batch=5),
               progress=False).path


# ---- small policies and training runs (policy/training.py) ---------------------------------------
def train_config(**kw):
    """TrainConfig for tests: few steps, small batches, logging every step."""
    from policy.training import TrainConfig
    base = dict(steps=12, batch=8, log_every=1, val_every=6, ckpt_every=6, val_batches=1, threads=4)
    base.update(kw)
    return TrainConfig(**base)


def train_run(store, run_dir, **kw):
    """Train a run into `run_dir` from `store` with train_config(**kw); returns last.pt."""
    from policy.training import train
    return train(train_config(**kw), store, run_dir, progress=False)


def metrics_rows(run_dir):
    return [json.loads(x) for x in (Path(run_dir) / "metrics.jsonl").read_text().splitlines()]


def small_policy(**kw):
    """A GeoAware policy sized for vggt-tiny tokens (4 layers x 128 channels), no dropout, seed 0, eval mode."""
    import torch
    from policy.factory import build_policy
    from policy.geoaware import PolicyConfig
    cfg = PolicyConfig(**kw)
    cfg.projector.in_dim, cfg.projector.num_layers = 128, 4
    cfg.trunk.dropout = 0.0
    torch.manual_seed(0)
    return build_policy(cfg).eval()


@pytest.fixture(scope="session")
def tiny_ckpt(tiny_store, tmp_path_factory):
    """A 4-step GeoAware (MLP head) run on the tiny store."""
    return train_run(tiny_store, tmp_path_factory.mktemp("runs") / "tiny", steps=4, batch=4, val_every=100,
                     ckpt_every=100)


def calvin_or_skip() -> None:
    """At a CALVIN test module's top: skip it only where calvin_env cannot be installed (no copy of it in
    shared/third_party, nothing at CALVIN_ENV). Where a copy exists, `make setup` installs it, so a broken
    install or a missing dependency is an error here, never a silent skip."""
    from sims import calvin_install
    if calvin_install.default_src() is None and not os.environ.get("CALVIN_ENV") and calvin_install.locate() is None:
        pytest.skip("calvin_env is not available (no shared/third_party copy, no CALVIN_ENV): "
                    "`python -m sims.calvin_install --src <calvin_env checkout>`", allow_module_level=True)
    calvin_install.require()    # raises with a one-line fix when anything is missing
    import calvin_env  # noqa: F401
