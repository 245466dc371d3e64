"""Feature store: tokens round-trip, crash safety, concurrent shards, fingerprints, bad input, batches."""
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace

import h5py
import numpy as np
import pytest
import torch

from cache.dataset import TimestepBatches, to_torch
from cache.store import FeatureStore, StoreMismatchError, dequantize_int8, quantize_int8
from pipeline.features import FeaturesConfig, run
from pipeline.paths import REPO_ROOT
from policy.preprocess import prepare_views
from formats.demos import DemoFile, DemoWriter, demo_path

from conftest import LENGTHS


def cfg(demo_dir, out, **kw):
    return FeaturesConfig(suite="object", data=str(demo_dir), backbone="vggt-tiny", out=str(out), batch=5, **kw)


@pytest.fixture()
def demo_dir(cache_demo_dir):
    return cache_demo_dir


@pytest.fixture()
def fp16_store(tiny_store):
    return tiny_store


def features_cmd(demo_dir, out, *extra):
    return [sys.executable, "-m", "pipeline", "features", "--suite", "object", "--data", str(demo_dir),
            "--backbone", "vggt-tiny", "--out", str(out), "--batch", "2", *extra]


def arrays(path):
    s = FeatureStore(path)
    return {name: np.asarray(s.root[name][:]) for name in ("tokens", "actions", "proprio", "lengths", "done",
                                                           "task_index", "lang_emb")}


def test_tokens_read_back_equal_tokens_computed_directly(fp16_store, demo_dir):
    from policy.backbones import load_backbone
    s = FeatureStore(fp16_store)
    assert s.tokens.shape == (6, 12, 2, 4, 86, 128) and s.done_flags().all()
    assert list(s.lengths) == list(LENGTHS)
    model = load_backbone("vggt-tiny", "even4", device="cpu")
    with DemoFile(next(demo_dir.glob("*.hdf5"))) as f:
        d = f.demo("demo_2")
    with torch.inference_mode():
        direct = model(prepare_views(d.agentview, d.wrist)).numpy()       # [10, 2, 4, 86, 128]
    batches = TimestepBatches(s, batch_size=4, chunk=10)
    got = to_torch(batches.batch_at(np.array([2, 2, 2, 2]), np.array([0, 3, 8, 9])))["tokens"].numpy()
    assert np.array_equal(got, direct[[0, 3, 8, 9]].astype(np.float16).astype(np.float32))
    assert np.array_equal(s.read_demo_tokens(2), direct.astype(np.float16).astype(np.float32))
    fp = s.fingerprint
    assert fp["backbone"]["weights"] == "random:vggt-tiny:0" and fp["layers"] == list(model.layers)
    assert fp["views"] == ["agentview", "wrist"] and fp["image_size"] == 126 and len(fp["sources"]) == 1
    assert np.asarray(s.root["lang_emb"][:]).shape == (1, 384)
    assert np.allclose(np.asarray(s.root["proprio"][2, :10]), d.proprio)


def test_a_backbone_input_larger_than_the_demos_render_is_said(fp16_store, demo_dir, tmp_path, capsys):
    """The default 126 px fits the demos' 128 px frames: no note; 140 px upsamples them: one NOTE naming both."""
    run(cfg(demo_dir, tmp_path / "a.zarr", tasks="0"), progress=False)
    assert "upsampled" not in capsys.readouterr().out
    run(cfg(demo_dir, tmp_path / "b.zarr", tasks="0", image_size=140), progress=False)
    out = capsys.readouterr().out
    assert "NOTE: the backbone reads 140 px, the demos were rendered at 128 px" in out and out.count("upsampled") == 1


def test_chunk_targets_and_masks_at_episode_end(fp16_store, demo_dir):
    b = TimestepBatches(fp16_store, batch_size=3, chunk=10)
    with DemoFile(next(demo_dir.glob("*.hdf5"))) as f:
        acts = f.demo("demo_5").actions                                      # 7 steps
    batch = b.batch_at(np.array([5, 5, 0]), np.array([0, 4, 11]))
    assert batch["mask"].sum(1).tolist() == [7, 3, 1]
    assert np.allclose(batch["actions"][0, :7], acts) and (batch["actions"][0, 7:] == 0).all()
    assert np.allclose(batch["actions"][1, :3], acts[4:7]) and (batch["actions"][1, 3:] == 0).all()
    # sampling is deterministic in (seed, step), task-uniform, within each demo's length
    d1, t1 = b.sample(7)
    d2, t2 = b.sample(7)
    assert np.array_equal(d1, d2) and np.array_equal(t1, t2)
    demos, ts = TimestepBatches(fp16_store, batch_size=4096).sample(0)
    assert (ts < np.array(LENGTHS)[demos]).all() and set(demos) == set(range(6))


def test_sigkill_then_rerun_gives_the_uninterrupted_store(demo_dir, fp16_store, tmp_path):
    out = tmp_path / "killed.zarr"
    p = subprocess.Popen(features_cmd(demo_dir, out), cwd=REPO_ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 600   # generous: on a loaded 2-core machine start-up alone can take minutes
    while time.time() < deadline and p.poll() is None:
        # a finished chunk of `done` is named by its index; zarr writes it as <i>.<uuid>.partial, then renames
        if (out / "done" / "c").is_dir() and any(f.name.isdigit() for f in (out / "done" / "c").iterdir()):
            break
        time.sleep(0.01)
    assert p.poll() is None, "the features process ended before it could be killed mid-run"
    p.send_signal(signal.SIGKILL)
    p.wait()
    s = FeatureStore(out)
    done = s.done_flags()
    assert 1 <= done.sum() < len(LENGTHS)          # killed mid-run, after at least one demo
    with pytest.raises(ValueError, match="not complete"):
        TimestepBatches(s)                          # never serve a store with unfinished demos ...
    if (~done).any():
        with pytest.raises(ValueError, match="is not complete"):
            s.read_demo_tokens(int(np.flatnonzero(~done)[0]))
    r = subprocess.run(features_cmd(demo_dir, out), cwd=REPO_ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert f"{int(done.sum())} already done" in r.stdout
    a, b = arrays(out), arrays(fp16_store)
    for k in a:
        assert np.array_equal(a[k], b[k]), k


def test_two_shards_written_concurrently_verify(demo_dir, fp16_store, tmp_path):
    out = tmp_path / "sharded.zarr"
    procs = [subprocess.Popen(features_cmd(demo_dir, out, "--shard", f"{i}/2"), cwd=REPO_ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    a, b = arrays(out), arrays(fp16_store)
    assert a["done"].all()
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    r = subprocess.run([sys.executable, "-m", "pipeline", "features-verify", "--store", str(out), "--data", str(demo_dir),
                        "--sample", "4"], cwd=REPO_ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    row = r.stdout.strip().splitlines()[-1].split("|")
    assert row[3].strip() == "6/6" and int(row[4]) == sum(LENGTHS) and float(row[7]) > 0.9999


def test_fingerprint_mismatch_is_an_error(fp16_store, demo_dir):
    with pytest.raises(StoreMismatchError, match=r"layers: store has \[0, 1, 2, 3\], request has \[1, 2\]"):
        run(cfg(demo_dir, fp16_store, layers="1,2"), progress=False)
    with pytest.raises(StoreMismatchError, match="dtype: store has \"fp16\", request has \"int8\""):
        run(cfg(demo_dir, fp16_store, dtype="int8"), progress=False)


def test_int8_and_bf16_stores_dequantise_close_to_fp16(demo_dir, fp16_store, tmp_path):
    ref = FeatureStore(fp16_store).read_demo_tokens(0)
    for dtype, tol in (("bf16", 5e-3), ("int8", 2e-2)):
        s = FeatureStore(run(cfg(demo_dir, tmp_path / f"{dtype}.zarr", dtype=dtype), progress=False).path)
        got = s.read_demo_tokens(0)
        rel = np.linalg.norm(got - ref) / np.linalg.norm(ref)
        assert rel < tol, (dtype, rel)
        served = to_torch(TimestepBatches(s, batch_size=2).batch_at(np.array([0, 0]), np.array([0, 11])))["tokens"]
        assert np.allclose(served.numpy(), got[[0, 11]], atol=1e-6)
    x = np.random.default_rng(0).standard_normal((3, 86, 64)).astype(np.float32) * np.linspace(0.1, 50, 64)
    q, sc = quantize_int8(x)
    assert q.dtype == np.int8 and sc.shape == (3, 64)
    err = np.abs(dequantize_int8(q, sc) - x)
    # per channel: half a step of that channel's own scale (a per-tensor absmax would give channel 0, whose
    # values are 500x smaller than channel 63's, an error of up to half of channel 63's step)
    assert (err <= np.abs(x).max(axis=-2, keepdims=True) / 127 * 0.51).all()
    assert err[..., 0].max() < 3e-3 < err[..., -1].max()


def _copy_with(demo_dir, tmp_path, edit):
    folder = tmp_path / "bad"
    folder.mkdir()
    src = next(demo_dir.glob("*.hdf5"))
    dst = folder / src.name
    dst.write_bytes(src.read_bytes())
    with h5py.File(dst, "a") as f:
        edit(f)
    return folder


@pytest.mark.parametrize("edit,needle", [
    (lambda f: f["data/demo_3/actions"].__setitem__((4, 2), np.nan), "demo_3/actions contains NaN"),
    (lambda f: (f["data/demo_1"].__delitem__("actions"),
                f["data/demo_1"].create_dataset("actions", data=np.zeros((0, 7)))), "demo demo_1 is empty"),
    (lambda f: (f["data/demo_2/obs"].__delitem__("agentview_rgb"),
                f["data/demo_2/obs"].create_dataset("agentview_rgb", data=np.zeros((10, 64, 64, 3), np.uint8))),
     "demo_2/obs/agentview_rgb has frames (64, 64, 3), expected (128, 128, 3)"),
])
def test_bad_demo_input_errors_and_writes_nothing_for_that_demo(demo_dir, tmp_path, edit, needle):
    folder = _copy_with(demo_dir, tmp_path, edit)
    out = tmp_path / "bad.zarr"
    with pytest.raises(ValueError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        run(cfg(folder, out), progress=False)
    if (out / "zarr.json").exists():                 # errors found while encoding: earlier demos may be done
        done = FeatureStore(out).done_flags()
        assert not done[3] and done[:3].all()


def test_missing_data_and_missing_weights_give_clear_errors(tmp_path, demo_dir):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        run(cfg(tmp_path / "nowhere", tmp_path / "x.zarr"), progress=False)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf")}
    r = subprocess.run([sys.executable, "-m", "pipeline", "features", "--suite", "object", "--data", str(demo_dir),
                        "--out", str(tmp_path / "y.zarr")], cwd=REPO_ROOT, capture_output=True, text=True, env=env)
    assert r.returncode == 2 and "model.pt" in r.stderr and "VGGT-1B" in r.stderr
    assert not (tmp_path / "y.zarr").exists()


def test_rerun_on_a_finished_store_stops_early_without_torch(demo_dir, fp16_store):
    """A complete store recorded with the same request: nothing heavy is built (no torch import, no
    backbone, no language model, no simulator, no hashing) and nothing is rewritten."""
    before = {p.name: p.stat().st_mtime_ns for p in fp16_store.rglob("*") if p.is_file()}
    code = ("import sys; from pipeline.features import FeaturesConfig, run; "
            f"r = run(FeaturesConfig(suite='object', data={str(demo_dir)!r}, backbone='vggt-tiny', out={str(fp16_store)!r}, "
            "batch=5), progress=False); "
            "assert r.demos == 0 and r.timesteps == 0, r; "
            "heavy = [m for m in ('torch', 'mujoco', 'robosuite', 'sentence_transformers') if m in sys.modules]; "
            "assert not heavy, heavy; print('early exit ok')")
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    took = time.perf_counter() - t0
    assert out.returncode == 0, out.stderr[-2000:]
    assert "is complete" in out.stdout and "early exit ok" in out.stdout
    assert {p.name: p.stat().st_mtime_ns for p in fp16_store.rglob("*") if p.is_file()} == before
    print(f"rerun on a finished store: {took:.1f} s wall")
