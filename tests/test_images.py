"""Stored frames (`make features IMAGES=1`): equal to the demos' frames resized and to the simulator's
re-rendered frames, image-only stores (BACKBONE=none), the images reader, request mismatches."""
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from cache.dataset import TimestepBatches, to_torch
from cache.reader import ChunkReader, TokenReader
from cache.store import FeatureStore, StoreMismatchError
from pipeline.features import IMAGE_PREPROCESS_ID, FeaturesConfig, run, store_name
from pipeline.paths import REPO_ROOT
from policy.preprocess import resize_frames
from formats.demos import DemoFile

from conftest import LENGTHS


def cfg(demo_dir, out, **kw):
    return FeaturesConfig(suite="object", data=str(demo_dir), out=str(out), batch=5, **{"backbone": "vggt-tiny", **kw})


def demo(demo_dir, key):
    with DemoFile(next(demo_dir.glob("*.hdf5"))) as f:
        return f.demo(key)


@pytest.fixture(scope="module")
def image_store(cache_demo_dir, tmp_path_factory):
    """Image-only store (backbone none, 128 px), built with the backbone loader made to fail."""
    out = tmp_path_factory.mktemp("images") / "images_128px.zarr"
    with pytest.MonkeyPatch.context() as mp:
        import policy.backbones

        def no_backbone(*a, **k):
            raise AssertionError("an image-only store must not build a backbone")
        mp.setattr(policy.backbones, "load_backbone", no_backbone)
        r = run(cfg(cache_demo_dir, out, backbone="none", images=True), progress=False)
    assert r.forward_s == 0 and r.timesteps == sum(LENGTHS)
    return FeatureStore(r.path)


@pytest.fixture(scope="module")
def tokens_and_images_store(cache_demo_dir, tmp_path_factory):
    """vggt-tiny tokens plus frames at 64 px (a real INTER_AREA downscale from 128)."""
    out = tmp_path_factory.mktemp("images") / "tiny_img64.zarr"
    return FeatureStore(run(cfg(cache_demo_dir, out, images=True, policy_image_size=64), progress=False).path)


def test_stored_frames_equal_resized_and_rerendered_demo_frames(image_store, tokens_and_images_store, tiny_store,
                                                                 cache_demo_dir, env):
    s = image_store
    assert s.images.shape == (6, 12, 2, 128, 128, 3) and s.images.dtype == np.uint8
    assert (s.has_tokens, s.has_images, s.image_size, s.V) == (False, True, 128, 2)
    assert "tokens" not in s.root and "scales" not in s.root and s.done_flags().all()
    fp = s.fingerprint
    assert fp["backbone"] is None and fp["dtype"] is None
    assert fp["images"] == {"size": 128, "views": ["agentview", "wrist"], "preprocess": IMAGE_PREPROCESS_ID}
    d = demo(cache_demo_dir, "demo_2")                                         # 10 steps
    stored = s.read_demo_images(2)
    assert np.array_equal(stored, np.stack([resize_frames(d.agentview, 128), resize_frames(d.wrist, 128)], 1))
    for t in (0, 5, 9):                                                         # the simulator agrees, exactly
        obs = env.render_state(d.states[t])
        assert np.array_equal(stored[t, 0], resize_frames(obs["agentview"][None], 128)[0]), t
        assert np.array_equal(stored[t, 1], resize_frames(obs["wrist"][None], 128)[0]), t
    s64 = tokens_and_images_store
    assert s64.image_size == 64 and s64.has_tokens and s64.fingerprint["images"]["size"] == 64
    got64 = s64.read_demo_images(2)
    assert np.array_equal(got64, np.stack([resize_frames(d.agentview, 64), resize_frames(d.wrist, 64)], 1))
    # INTER_AREA at exactly 2x is the mean of each 2 x 2 block, rounded: an independent reference (on random
    # frames cubic is off by up to 61 levels, nearest by 173; bilinear agrees at exactly 2x)
    box = np.stack([v.reshape(-1, 64, 2, 64, 2, 3).astype(np.float64).mean((2, 4)) for v in (d.agentview, d.wrist)], 1)
    assert np.abs(got64 - box).max() <= 0.5
    # storing frames changes nothing about the tokens
    assert np.array_equal(np.asarray(s64.tokens[:]), np.asarray(FeatureStore(tiny_store).tokens[:]))
    assert s64.bytes_per_timestep == FeatureStore(tiny_store).bytes_per_timestep + 2 * 64 * 64 * 3


def test_image_only_store_serves_uint8_image_batches(image_store, tiny_store):
    b = TimestepBatches(image_store, batch_size=8, tokens=False, images=True)
    batch = b.batch(0)
    assert batch["images"].shape == (8, 2, 128, 128, 3) and batch["images"].dtype == np.uint8
    assert "tokens" not in batch and batch["actions"].shape == (8, 10, 7)
    tb = to_torch(batch)
    assert tb["images"].dtype == torch.uint8 and np.array_equal(tb["images"].numpy(), batch["images"])
    assert tb["actions"].dtype == torch.float32
    with pytest.raises(ValueError, match="tokens=True, but this image-only store"):
        TimestepBatches(image_store)
    with pytest.raises(ValueError, match="images=True, but this store has no images"):
        TimestepBatches(tiny_store, images=True)
    with pytest.raises(ValueError, match="image-only store"):
        TokenReader(image_store)
    assert "images" not in TimestepBatches(tiny_store, batch_size=2).batch(0)   # existing stores: unchanged


def test_images_reader_returns_zarrs_bytes(image_store, tokens_and_images_store):
    rng = np.random.default_rng(3)
    for s, name in ((image_store, "images"), (tokens_and_images_store, "images"), (tokens_and_images_store, "tokens")):
        demos = rng.integers(6, size=16)
        ts = (rng.random(16) * s.lengths[demos]).astype(np.int64)
        ts[0] = s.lengths[demos[0]] - 1                                         # a demo's last timestep
        r = ChunkReader(s, name, threads=4)
        got = r.read(demos, ts)
        assert got.dtype == s.root[name].dtype and got.shape == (16, *s.root[name].shape[2:])
        assert np.array_equal(got, np.stack([np.asarray(s.root[name][int(d), int(t)]) for d, t in zip(demos, ts)]))
        with pytest.raises(IndexError):
            r.read([5], [LENGTHS[5]])                                           # past the demo's end
        r.close()
    with pytest.raises(ValueError, match=r"no array 'tokens'; per-timestep arrays in this store: images"):
        ChunkReader(image_store, "tokens")


def test_request_with_or_without_images_never_reuses_the_other_store(tiny_store, tokens_and_images_store,
                                                                     image_store, cache_demo_dir):
    with pytest.raises(StoreMismatchError, match=r"images: store has null, request has \{"):
        run(cfg(cache_demo_dir, tiny_store, images=True), progress=False)
    with pytest.raises(StoreMismatchError, match=r"images: store has \{\"preprocess\".*, request has null"):
        run(cfg(cache_demo_dir, tokens_and_images_store.path), progress=False)
    with pytest.raises(StoreMismatchError, match=r"images\.size: store has 128, request has 64"):
        run(cfg(cache_demo_dir, image_store.path, backbone="none", images=True, policy_image_size=64), progress=False)
    assert store_name(None, None, None, None, 128) == "images_128px.zarr"
    assert store_name({"config": "vggt-tiny", "weights": "random:vggt-tiny:0"}, (0, 1), 126, "fp16", 128).endswith(
        "_126px_fp16_img128px.zarr")


def test_backbone_none_without_images_is_a_one_line_error(cache_demo_dir, tmp_path):
    with pytest.raises(ValueError, match=r"backbone 'none' stores nothing without --images 1") as e:
        run(cfg(cache_demo_dir, tmp_path / "x.zarr", backbone="none"), progress=False)
    assert "\n" not in str(e.value) and not (tmp_path / "x.zarr").exists()


def test_rerun_on_a_finished_image_store_is_quick_and_imports_no_torch(image_store, cache_demo_dir):
    code = ("import sys, time; t = time.perf_counter(); from pipeline.features import main; "
            f"main(['--suite', 'object', '--data', {str(cache_demo_dir)!r}, '--backbone', 'none', '--images', '1', "
            f"'--out', {str(image_store.path)!r}]); "
            "print('torch' in sys.modules, 'cv2' in sys.modules, round(time.perf_counter() - t, 2))")
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "nothing to do" in r.stdout
    torch_in, cv2_in, _ = r.stdout.strip().splitlines()[-1].split()
    assert (torch_in, cv2_in) == ("False", "False")
    assert time.perf_counter() - t0 < 30    # ~2-3 s here; generous for a loaded 2-core machine


def write_view_file(demo_file, view: str, frames: dict) -> None:
    """A view file laid out as make render writes it (data/<demo>/obs/agentview_rgb, the image convention)."""
    import h5py
    from common.conventions import HDF5_IMAGE_KEY, IMAGE_CONVENTION, upright
    from formats.demos import view_path
    p = view_path(demo_file, view)
    p.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(p, "w") as h:
        d = h.create_group("data")
        d.attrs["macros_image_convention"] = IMAGE_CONVENTION
        for k, imgs in frames.items():
            d.create_dataset(f"{k}/obs/{HDF5_IMAGE_KEY['agentview']}", data=upright(imgs))


def test_extra_views_add_every_demo_seen_from_each_rerendered_view(cache_demo_dir, tmp_path):
    """EXTRA_VIEWS=<view>: the store holds the 6 demos, then the 6 again with their agentview frames read from
    the view's file (here made-up frames, 255 - the demo's, so that they can be told apart), resized as the
    demos' own; wrist frames, actions and proprio are the demo's. The store has its own name (never the plain
    store's), the training split keeps each copy with its demo, and a missing view file or an oracle backbone
    is a one-line error."""
    import shutil

    from pipeline.features import check_config, resolved
    from policy.preprocess import policy_frames
    from policy.training import split_demos
    data = tmp_path / "demos"
    shutil.copytree(cache_demo_dir, data)
    f = next(data.glob("*_demo.hdf5"))
    view = "yaw=30,elev=10"
    with DemoFile(f) as df:
        own = {k: df.demo(k) for k in df.keys}
    write_view_file(f, view, {k: 255 - d.agentview for k, d in own.items()})
    kw = dict(suite="object", data=str(data), backbone="none", images=True, policy_image_size=64, artifacts=str(tmp_path))
    plain = FeatureStore(run(FeaturesConfig(**kw), progress=False).path)
    s = FeatureStore(run(FeaturesConfig(**kw, extra_views=view), progress=False).path)
    assert s.path != plain.path and "_xv1-" in s.path.name and s.path.name.startswith("images_64px")
    assert [d.view for d in s.demos] == [""] * 6 + [view] * 6 and s.done_flags().all()
    for i in range(6):
        a, b = s.demos[i], s.demos[6 + i]
        assert (a.file, a.key, a.length, a.task_index) == (b.file, b.key, b.length, b.task_index)
        T, d = a.length, own[a.key]
        assert np.array_equal(s.images[6 + i, :T], policy_frames(255 - d.agentview, d.wrist, 64))
        assert np.array_equal(s.images[i, :T], plain.images[i, :T])
        for name in ("actions", "proprio"):
            assert np.array_equal(s.root[name][6 + i], s.root[name][i])
    train, val = split_demos(s, 0.34, 0)
    assert len(val) == 4 and all((i in val) == (6 + i in val) for i in range(6))
    assert [list(x) for x in split_demos(plain, 0.34, 0)] == [[i for i in train if i < 6], [i for i in val if i < 6]]
    with pytest.raises(FileNotFoundError, match=r"no re-rendered view 'unseen_left' of .*make render VIEWS=unseen_left") as e:
        run(FeaturesConfig(**kw, extra_views="unseen_left"), progress=False)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="extra_views with backbone oracle"):
        check_config(resolved(FeaturesConfig(suite="object", backbone="oracle", extra_views=view)))
