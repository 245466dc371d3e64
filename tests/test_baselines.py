"""The baselines through the pipeline: frames in the store, BAKU and Evo-0 trained from it, evaluated live."""
import json

import numpy as np
import pytest
import torch

from cache.dataset import TimestepBatches
from conftest import train_run
from pipeline.features import FeaturesConfig, run
from policy.checkpoint import load_checkpoint
from policy.rollout import RolloutPolicy
from formats.demos import DemoFile


@pytest.fixture(scope="module")
def image_store(cache_demo_dir, tmp_path_factory):
    """vggt-tiny tokens plus 64 px frames of both views, for the six short demos."""
    out = tmp_path_factory.mktemp("imgstore") / "tokens_images.zarr"
    return run(FeaturesConfig(suite="object", data=str(cache_demo_dir), backbone="vggt-tiny", out=str(out), batch=5,
                              images=True, policy_image_size=64), progress=False).path


@pytest.fixture(scope="module")
def baku_ckpt(image_store, tmp_path_factory):
    return train_run(image_store, tmp_path_factory.mktemp("baku") / "baku", policy="baku", steps=3, batch=4,
                     val_every=100, ckpt_every=100, threads=2)


def test_baku_trains_from_stored_frames_and_sees_the_same_frames_live(baku_ckpt, image_store, cache_demo_dir, env):
    ck = load_checkpoint(baku_ckpt)
    assert ck["inputs"] == ["images"] and ck["policy_config"]["baku"]["image_size"] == 64
    policy = RolloutPolicy(ck, torch.device("cpu"))
    assert not hasattr(policy, "backbone")                        # BAKU needs no VGGT at evaluation
    with DemoFile(next(cache_demo_dir.glob("*.hdf5"))) as f:
        states = f.demo("demo_2").states
    served = TimestepBatches(image_store, batch_size=1, tokens=False, images=True)
    for t in (0, 5):
        obs = env.render_state(states[t])                          # the evaluation path: simulator -> obs
        live = policy.observe([obs], [ck["tasks"][0]["name"]])["images"]
        stored = served.batch_at(np.array([2]), np.array([t]))["images"]
        assert live.dtype == torch.uint8 and live.shape == (1, 2, 64, 64, 3)
        assert np.array_equal(live.numpy(), stored), t
    chunks = policy.act([env.render_state(states[0])], [ck["tasks"][0]["name"]])
    assert chunks.shape == (1, 10, 7) and np.abs(chunks).max() <= 1.0


def test_baku_evaluates_and_an_unfeedable_checkpoint_is_refused(baku_ckpt, tmp_path):
    from pipeline.eval import EvalConfig, evaluate
    out = evaluate(EvalConfig(suite="object", ckpt=str(baku_ckpt), views="original", episodes=1, max_steps=2,
                              workers=1, name="baku"), progress=False)
    data = json.loads((out / "eval.json").read_text())
    assert data["meta"]["policy"] == "baku" and data["meta"]["inputs"] == ["images"]
    assert len(data["episodes"]) == 1 and next(iter(data["episodes"].values()))["steps"] == 2
    ck = load_checkpoint(baku_ckpt)
    ck["inputs"] = ["images", "depth"]
    with pytest.raises(ValueError, match="observes depth, which a rollout cannot compute"):
        RolloutPolicy(ck, torch.device("cpu"))


def test_evo0_trains_on_tokens_and_frames(image_store, tmp_path):
    ck = load_checkpoint(train_run(image_store, tmp_path / "evo0", policy="evo0", steps=2, batch=4, val_every=100,
                                   ckpt_every=100, threads=2))
    assert ck["inputs"] == ["images", "tokens"]
    policy = RolloutPolicy(ck, torch.device("cpu"))
    assert hasattr(policy, "backbone") and policy.frame_size == 64  # needs both: live VGGT and frames


def test_a_policy_refuses_a_store_without_its_inputs(tiny_store, tmp_path):
    with pytest.raises(ValueError, match="holds no image frames; POLICY=baku trains its own image encoder"):
        train_run(tiny_store, tmp_path / "nope", policy="baku", steps=1)


def test_features_verify_recomputes_the_stored_frames(image_store, cache_demo_dir, tmp_path):
    from pipeline.features_verify import VerifyConfig, verify
    rep = verify(image_store, VerifyConfig(data=str(cache_demo_dir), sample=4))
    assert rep["frames_equal"] == 1.0 and rep["frames_max_abs_diff"] == 0        # byte-identical frames
    assert rep["cosine_vs_fp32"] > 0.999                                           # and the tokens still check out
    # the control: a store whose frames differ from the demos' is caught
    import shutil
    import zarr
    copy = tmp_path / "corrupt.zarr"
    shutil.copytree(image_store, copy)
    arr = zarr.open_array(str(copy / "images"), mode="r+")
    arr[:] = 255 - arr[:]                       # every byte changed (a zero fill would drop chunks)
    bad = verify(copy, VerifyConfig(data=str(cache_demo_dir), sample=4))
    assert bad["frames_equal"] == 0.0 and bad["frames_max_abs_diff"] > 0
