"""LeRobot v3.0 import / export (formats/lerobot.py, make import / export / download), on tiny datasets the
tests write themselves: two LIBERO-Object tasks, two or three short episodes each, 32-64 px."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from formats.demos import Demo, DemoFile, DemoWriter, demo_path
from sims import suites
from sims.suites import list_tasks

S = 48          # demo image size of the round trips
LENGTHS = (9, 7)


def synth_demo(T: int, size: int, seed: int) -> Demo:
    """Smooth, moving, compressible images (a gradient and a square), random float64 actions and state."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size]
    frames = []
    for t in range(T):
        im = np.stack([(xx * 255 // size + 9 * t) % 256, yy * 255 // size, np.full_like(xx, 40 + 30 * seed)], -1)
        im = im.astype(np.uint8)
        im[4 + t: 14 + t, 6:18] = (240, 40, 40)
        frames.append(im)
    agent = np.stack(frames)
    return Demo(actions=rng.uniform(-1, 1, (T, 7)), states=rng.normal(size=(T, 3)), agentview=agent,
                wrist=np.ascontiguousarray(agent[:, :, ::-1]), ee_states=rng.normal(size=(T, 6)),
                gripper_states=rng.uniform(0, 0.04, (T, 2)))


@pytest.fixture(scope="module")
def tasks():
    return list_tasks("object")[:2]


@pytest.fixture(scope="module")
def demos_dir(tmp_path_factory, tasks):
    """Two tasks x two demos (9 and 7 steps) in the project's layout."""
    d = tmp_path_factory.mktemp("demos") / "object"
    for i, t in enumerate(tasks):
        with DemoWriter(demo_path(d, t.name), t, image_size=S) as w:
            for j, T in enumerate(LENGTHS):
                w.add(synth_demo(T, S, 2 * i + j))
    return d


def export(demos_dir, tasks, out, encoding, **kw):
    from formats.lerobot import export_demos
    files = [(demo_path(demos_dir, t.name), t.language) for t in tasks]
    return export_demos(files, out, ["original"], encoding=encoding, progress=False, **kw)


def run_import(src, out, suite="object", tasks_spec=None, size=S, **kw):
    from policy.preprocess import resize_frames
    from formats.lerobot import ImportOptions, LeRobotDataset, import_dataset, plan_import
    opts = ImportOptions(image_size=size, **kw)
    plan = plan_import(LeRobotDataset(src), str(src), lambda s: Path(out), suite, tasks_spec, opts, catalogue=suites)
    return plan, import_dataset(plan, resize_frames, opts, progress=False)


@pytest.fixture(scope="module")
def exported(tmp_path_factory, demos_dir, tasks):
    """The demos exported once per encoding."""
    root = tmp_path_factory.mktemp("lerobot")
    out = {}
    for enc in ("av1", "h264", "png"):
        out[enc] = export(demos_dir, tasks, root / enc, enc).path
    return out


def one_line(e) -> str:
    msg = str(e.value)
    assert "\n" not in msg, msg
    return msg


# ---- round trips ---------------------------------------------------------------------------------
@pytest.mark.parametrize("encoding", ["av1", "h264", "png"])
def test_export_import_roundtrip(exported, demos_dir, tasks, tmp_path, encoding):
    """Actions and state bit-equal to the source's float64 values (exported as float64), images within
    codec error (PNG: exact), every key features and LIBERO's reader use present, files marked as imported."""
    src = exported[encoding]
    info = json.loads((src / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 4 and info["total_frames"] == 2 * sum(LENGTHS)
    assert info["features"]["action"]["dtype"] == info["features"]["observation.state"]["dtype"] == "float64"
    import pyarrow as pa
    import pyarrow.parquet as pq
    schema = pq.read_schema(src / "data/chunk-000/file-000.parquet")
    assert schema.field("action").type.value_type == pa.float64()
    eps = pq.read_table(src / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert all(e["data/file_index"] == 0 for e in eps)          # many episodes in one data file
    if encoding != "png":
        key = "videos/observation.images.image"
        assert info["features"]["observation.images.image"]["info"]["video.codec"] == encoding
        assert [e[f"{key}/file_index"] for e in eps] == [0, 0, 0, 0]   # and in one video file
        assert eps[1][f"{key}/from_timestamp"] == pytest.approx(LENGTHS[0] / 20)
    plan, res = run_import(src, tmp_path / "imported")
    assert res.episodes == 4 and res.frames == 2 * sum(LENGTHS) and len(res.files) == 2
    tol = 0 if encoding == "png" else 8.0
    for t in tasks:
        with DemoFile(demo_path(demos_dir, t.name)) as a, DemoFile(demo_path(tmp_path / "imported", t.name)) as b:
            assert a.keys == b.keys and b.language == t.language
            for k in a.keys:
                da, db = a.demo(k), b.demo(k)
                assert da.actions.dtype == db.actions.dtype == np.float64
                assert np.array_equal(db.actions, da.actions)                       # float64, bit for bit
                assert not np.array_equal(da.actions, da.actions.astype(np.float32))   # not float32 values
                assert np.array_equal(db.ee_states, da.ee_states) and np.array_equal(db.gripper_states, da.gripper_states)
                assert np.array_equal(db.proprio, da.proprio)
                for view in ("agentview", "wrist"):
                    va, vb = getattr(da, view).astype(np.int16), getattr(db, view)
                    err = np.abs(va - vb).mean()
                    assert err <= tol, (view, err)
                    # frame by frame, each decoded frame is nearest its own source frame: a lag of one frame
                    # (neighbours differ by ~5 levels here) would pass the mean tolerance, not this
                    d = np.abs(va[None] - vb[:, None]).mean(axis=(2, 3, 4))      # [decoded, source]
                    assert (d.argmin(axis=1) == np.arange(len(va))).all(), (view, d.round(1))
                assert db.states.shape == (len(da), t.init_states().shape[1]) and np.isnan(db.states).all()
                from common.conventions import quat_xyzw_to_axis_angle
                assert np.allclose(quat_xyzw_to_axis_angle(db.robot_states[:, 5:9]), db.ee_states[:, 3:])
                assert np.array_equal(db.robot_states[:, :2], db.gripper_states)
        with h5py.File(demo_path(tmp_path / "imported", t.name)) as f:
            assert f["data"].attrs["source"] == f"lerobot:{src}"
            for key in ("ee_pos", "ee_ori", "ee_states", "gripper_states", "joint_states", "agentview_rgb", "eye_in_hand_rgb"):
                assert key in f["data/demo_0/obs"]


def test_reexport_of_import_is_bit_equal(exported, tmp_path, tasks):
    """import -> export (PNG) -> import gives the same arrays bit for bit (float32 values survive)."""
    from formats.lerobot import export_demos
    _, r1 = run_import(exported["png"], tmp_path / "a")
    files = [(demo_path(tmp_path / "a", t.name), t.language) for t in tasks]
    export_demos(files, tmp_path / "again", ["original"], encoding="png", progress=False)
    run_import(tmp_path / "again", tmp_path / "b")
    for t in tasks:
        with DemoFile(demo_path(tmp_path / "a", t.name)) as a, DemoFile(demo_path(tmp_path / "b", t.name)) as b:
            for k in a.keys:
                da, db = a.demo(k), b.demo(k)
                for name in ("actions", "ee_states", "gripper_states", "agentview", "wrist", "robot_states"):
                    assert np.array_equal(getattr(da, name), getattr(db, name)), name


def test_several_files_and_subset(demos_dir, tasks, tmp_path):
    """Tiny file limits: every episode in its own data file, several video files (indices followed);
    TASKS= imports one task only; a rerun skips the complete file."""
    from formats.lerobot import LeRobotDataset
    src = export(demos_dir, tasks, tmp_path / "split", "av1", data_file_mb=1e-6, video_file_mb=1e-6).path
    ds = LeRobotDataset(src)
    assert len({e.data_file for e in ds.episodes}) == 4
    # a video file rolls over after the episode that takes it past the limit; the encoder's lookahead
    # holds the first frames back, so the first two episodes share a file
    assert len({e.videos["observation.images.image"][0] for e in ds.episodes}) >= 2
    plan, res = run_import(src, tmp_path / "imp", tasks_spec="1")
    assert [p.name for p in res.files] == [f"{tasks[1].name}_demo.hdf5"] and res.episodes == 2
    with DemoFile(res.files[0]) as df:
        assert [df.length(k) for k in df.keys] == list(LENGTHS)
    plan, _ = run_import(src, tmp_path / "imp", tasks_spec="1")
    assert plan.episodes == [] and plan.skipped_complete == res.files


def test_writer_keeps_float32_source(tmp_path, tasks):
    """float32 state and action stay float32 (info.json, the table, import gives the values back);
    float64 ones are written as float64."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from formats.lerobot import CAMERA_KEY, WRIST_KEY, LeRobotWriter
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (3, 16, 16, 3), dtype=np.uint8)
    for dtype in (np.float32, np.float64):
        name = np.dtype(dtype).name
        w = LeRobotWriter(tmp_path / name, 20, {CAMERA_KEY: (16, 16), WRIST_KEY: (16, 16)}, encoding="png")
        state, action = rng.normal(size=(3, 8)).astype(dtype), rng.uniform(-1, 1, (3, 7)).astype(dtype)
        assert w.add_episode(tasks[0].language, {CAMERA_KEY: img, WRIST_KEY: img}, state, action) == 0
        info = w.close()
        assert info["features"]["action"]["dtype"] == info["features"]["observation.state"]["dtype"] == name
        assert pq.read_schema(tmp_path / name / "data/chunk-000/file-000.parquet").field("action").type.value_type == pa.from_numpy_dtype(dtype)
        _, res = run_import(tmp_path / name, tmp_path / f"imp_{name}", size=16)
        with DemoFile(res.files[0]) as df:
            d = df.demo(0)
        assert np.array_equal(d.actions, action) and np.array_equal(d.ee_states, state[:, :6])


def test_export_accepts_writer_limits(tmp_path):
    from formats.lerobot import LeRobotWriter
    with pytest.raises(ValueError):
        LeRobotWriter(tmp_path / "x", 20, {"observation.images.image": (32, 32)}, encoding="vp9")


def _png(img: np.ndarray) -> bytes:
    import cv2
    return cv2.imencode(".png", img[..., ::-1])[1].tobytes()


def test_handmade_dataset_like_huggingfacevla(tmp_path, tasks):
    """A dataset written here with plain pyarrow the way HuggingFaceVLA/libero is laid out (PNG {bytes,
    path} in the table, 10 fps, images = LIBERO's raw renders rotated 180 degrees, tasks.parquet indexed
    by `task`, no `tasks` column in the episodes, two episodes in one file): the upright frames come back,
    resized with the shared INTER_AREA resize, and the 8-D state lands in ee_states / gripper_states."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from policy.preprocess import resize_frames
    root = tmp_path / "hfvla"
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    (root / "data/chunk-000").mkdir(parents=True)
    feats = {"observation.images.image": {"dtype": "image", "shape": [32, 32, 3]},
             "observation.images.image2": {"dtype": "image", "shape": [32, 32, 3]},
             "observation.state": {"dtype": "float32", "shape": [8]}, "action": {"dtype": "float32", "shape": [7]},
             "timestamp": {"dtype": "float32", "shape": [1]}, "frame_index": {"dtype": "int64", "shape": [1]},
             "episode_index": {"dtype": "int64", "shape": [1]}, "index": {"dtype": "int64", "shape": [1]},
             "task_index": {"dtype": "int64", "shape": [1]}}
    (root / "meta/info.json").write_text(json.dumps({"codebase_version": "v3.0", "fps": 10, "features": feats,
                                                     "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                                                     "video_path": None}))
    pq.write_table(pa.table({"task_index": [0, 1], "task": [tasks[1].language, tasks[0].language]}), root / "meta/tasks.parquet")
    rng = np.random.default_rng(3)
    lengths, ups, rows = (5, 4), [], []
    for e, T in enumerate(lengths):
        up = rng.integers(0, 256, (T, 32, 32, 3), dtype=np.uint8)      # upright frames
        ups.append(up)
        lerobot = up[:, :, ::-1]       # upright -> raw is a vertical flip; raw rotated 180 = a horizontal flip of upright
        state = rng.normal(size=(T, 8)).astype(np.float32)
        action = rng.uniform(-1, 1, (T, 7)).astype(np.float32)
        for i in range(T):
            rows.append({"observation.images.image": {"bytes": _png(lerobot[i]), "path": f"f{e}_{i}.png"},
                         "observation.images.image2": {"bytes": _png(lerobot[i]), "path": None},
                         "observation.state": state[i].tolist(), "action": action[i].tolist(), "timestamp": i / 10,
                         "frame_index": i, "episode_index": e, "index": len(rows), "task_index": e})
    pq.write_table(pa.Table.from_pylist(rows), root / "data/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"episode_index": [0, 1], "length": list(lengths), "data/chunk_index": [0, 0],
                             "data/file_index": [0, 0]}), root / "meta/episodes/chunk-000/file-000.parquet")
    plan, res = run_import(root, tmp_path / "out", size=16)
    assert {p.name for p in res.files} == {f"{t.name}_demo.hdf5" for t in tasks}
    with DemoFile(demo_path(tmp_path / "out", tasks[1].name)) as df:   # episode 0 is task_index 0 = tasks[1]
        d = df.demo(0)
    assert np.array_equal(d.agentview, resize_frames(ups[0], 16)) and np.array_equal(d.wrist, d.agentview)
    assert np.array_equal(d.ee_states, np.array([r["observation.state"][:6] for r in rows[:5]], np.float32))
    assert np.array_equal(d.actions, np.array([r["action"] for r in rows[:5]], np.float32))
    with h5py.File(demo_path(tmp_path / "out", tasks[1].name)) as f:    # raw orientation on disk
        assert np.array_equal(f["data/demo_0/obs/agentview_rgb"][()], resize_frames(ups[0], 16)[:, ::-1])


# ---- bad input: one-line errors, nothing written -------------------------------------------------------
def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _nothing_written(folder: Path) -> None:
    assert not folder.exists() or not any(folder.iterdir()), list(folder.iterdir())


def test_missing_info_json(exported, tmp_path):
    from formats.lerobot import LeRobotDataset
    src = _copy(exported["png"], tmp_path / "ds")
    (src / "meta/info.json").unlink()
    with pytest.raises(FileNotFoundError) as e:
        LeRobotDataset(src)
    assert "meta/info.json" in one_line(e)


def test_unknown_codebase_version(exported, tmp_path):
    src = _copy(exported["png"], tmp_path / "ds")
    info = json.loads((src / "meta/info.json").read_text())
    info["codebase_version"] = "v2.1"
    (src / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError) as e:
        run_import(src, tmp_path / "out")
    assert "'v2.1'" in one_line(e) and "v3.0" in str(e.value)
    _nothing_written(tmp_path / "out")


def test_video_shorter_than_episodes(exported, tmp_path):
    """The agentview video re-encoded 3 frames short: refused before anything is written."""
    import av
    src = _copy(exported["av1"], tmp_path / "ds")
    mp4 = src / "videos/observation.images.image/chunk-000/file-000.mp4"
    with av.open(str(mp4)) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    mp4.unlink()
    with av.open(str(mp4), "w") as c:
        s = c.add_stream("libx264", rate=20)
        s.width = s.height = S
        s.pix_fmt = "yuv420p"
        for i, f in enumerate(frames[:-3]):
            vf = av.VideoFrame.from_ndarray(f, format="rgb24")
            vf.pts = i
            for p in s.encode(vf):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    with pytest.raises(ValueError) as e:
        run_import(src, tmp_path / "out")
    msg = one_line(e)
    assert "file-000.mp4" in msg and "shorter" in msg
    _nothing_written(tmp_path / "out")


def test_video_ends_early_while_decoding(exported, tmp_path):
    """A container whose index claims more frames than it decodes: the decode error removes every
    partly written file."""
    from formats.lerobot import VideoCursor
    mp4 = exported["h264"] / "videos/observation.images.image/chunk-000/file-000.mp4"
    whole = VideoCursor(20).read(mp4, 0, 2 * sum(LENGTHS))                      # one sequential decode
    for ahead in (VideoCursor.SEEK_AHEAD, 4):                  # 4: the 11-frame gap below seeks instead
        cur = VideoCursor(20)
        cur.SEEK_AHEAD = ahead
        for first, count in ((0, 3), (14, 2), (1, 2), (5, 2)):  # forward, a gap of 11, backwards (a seek), a gap of 2
            got = cur.read(mp4, first, count)
            assert len(got) == count and all(np.array_equal(g, w) for g, w in zip(got, whole[first:first + count])), \
                (ahead, first)
        cur.close()
    cur = VideoCursor(20)
    with pytest.raises(ValueError) as e:
        cur.read(mp4, 2 * sum(LENGTHS) - 2, 5)
    assert "ends at frame" in one_line(e)
    cur.close()


def test_failed_import_leaves_nothing_new(exported, tmp_path, tasks, capsys):
    """A corrupt PNG in the last episode's last frame: the first task's file, complete by then, is not
    left behind either (all or nothing), the error is one line naming the file, episode, camera and
    frame, and `make import` exits non-zero; the output folder keeps only what it held before."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from pipeline.__main__ import main
    src = _copy(exported["png"], tmp_path / "ds")
    data = src / "data/chunk-000/file-000.parquet"
    t = pq.read_table(data)
    rows = t.to_pylist()
    last = max(range(len(rows)), key=lambda i: (rows[i]["episode_index"], rows[i]["frame_index"]))
    assert (rows[last]["episode_index"], rows[last]["frame_index"]) == (3, LENGTHS[1] - 1)
    rows[last]["observation.images.image"]["bytes"] = b"not a png"
    pq.write_table(pa.Table.from_pylist(rows, schema=t.schema), data)
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(ValueError) as e:
        run_import(src, out)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    msg = one_line(e)
    assert str(data) in msg and "episode 3" in msg and "observation.images.image" in msg
    assert f"frame {LENGTHS[1] - 1}" in msg and "cannot be decoded" in msg
    capsys.readouterr()
    assert main(["import", "--src", str(src), "--suite", "object", "--data", str(out)]) != 0
    err = capsys.readouterr().err.strip().splitlines()   # the progress bar's lines, then the error
    assert [x for x in err if "error" in x] == err[-1:] and err[-1].startswith("error: ") and "cannot be decoded" in err[-1]
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_missing_camera_key(exported, tmp_path):
    with pytest.raises(ValueError) as e:
        run_import(exported["av1"], tmp_path / "out", camera="observation.images.front")
    msg = one_line(e)
    assert "'observation.images.front'" in msg and "observation.images.image2" in msg
    _nothing_written(tmp_path / "out")


def test_unknown_task_lists_close_matches(exported, tmp_path):
    import pyarrow.parquet as pq
    src = _copy(exported["png"], tmp_path / "ds")
    p = src / "meta/episodes/chunk-000/file-000.parquet"
    t = pq.read_table(p).to_pylist()
    t[0]["tasks"] = ["pick up the alphabet soup and place it in the bucket"]
    import pyarrow as pa
    pq.write_table(pa.Table.from_pylist(t), p)
    with pytest.raises(ValueError) as e:
        run_import(src, tmp_path / "out")
    msg = one_line(e)
    assert "bucket" in msg and "close matches" in msg and "pick up the alphabet soup and place it in the basket" in msg


def test_existing_other_file_is_not_replaced(exported, demos_dir, tmp_path, tasks):
    out = tmp_path / "out"
    out.mkdir()
    shutil.copy(demo_path(demos_dir, tasks[0].name), out)
    with pytest.raises(ValueError) as e:
        run_import(exported["png"], out)
    assert "exists" in one_line(e)
    assert sorted(p.name for p in out.iterdir()) == [f"{tasks[0].name}_demo.hdf5"]


def test_export_refuses_existing_output_and_missing_view(exported, demos_dir, tasks, tmp_path):
    from formats.lerobot import export_demos
    files = [(demo_path(demos_dir, t.name), t.language) for t in tasks]
    with pytest.raises(ValueError) as e:
        export_demos(files, exported["png"], ["original"], encoding="png", progress=False)
    assert "exists" in one_line(e)
    with pytest.raises(FileNotFoundError) as e:
        export_demos(files, tmp_path / "v", ["original", "unseen_left"], encoding="png", progress=False)
    assert "make render" in one_line(e)
    assert not (tmp_path / "v").exists() and not list(tmp_path.glob(".v*"))


def test_export_with_rendered_view(demos_dir, tasks, tmp_path):
    """A view file (as make render writes it) becomes observation.images.image_<view>; importing that key
    as the agentview gives the view's frames back."""
    from common.conventions import upright
    from formats.demos import view_path
    from formats.lerobot import export_demos
    folder = _copy(demos_dir, tmp_path / "demos")
    for t in tasks:
        f = demo_path(folder, t.name)
        vp = view_path(f, "unseen_left")
        vp.parent.mkdir(parents=True, exist_ok=True)
        with DemoFile(f) as df, h5py.File(vp, "w") as w:
            w.create_group("data").attrs["macros_image_convention"] = "opengl"
            for k in df.keys:
                img = 255 - df.demo(k).agentview
                w.create_dataset(f"data/{k}/obs/agentview_rgb", data=upright(img))
    files = [(demo_path(folder, t.name), t.language) for t in tasks]
    res = export_demos(files, tmp_path / "lr", ["original", "unseen_left"], encoding="png", progress=False)
    assert res.info["geoaware"]["views"] == {"observation.images.image": "original",
                                            "observation.images.image_unseen_left": "unseen_left"}
    _, r = run_import(res.path, tmp_path / "imp", camera="observation.images.image_unseen_left")
    with DemoFile(demo_path(folder, tasks[0].name)) as a, DemoFile(demo_path(tmp_path / "imp", tasks[0].name)) as b:
        assert np.array_equal(b.demo(1).agentview, 255 - a.demo(1).agentview)


# ---- downstream: render refuses, features read ---------------------------------------------------------
def test_render_refuses_imported_demos(exported, tmp_path):
    from pipeline.render import render_file
    from sims.views import resolve_views
    _, res = run_import(exported["png"], tmp_path / "imp")
    with pytest.raises(ValueError) as e:
        render_file(res.files[0], "object", resolve_views("unseen_left"), progress=False)
    msg = one_line(e)
    assert str(res.files[0]) in msg and "no simulator states" in msg
    assert not (tmp_path / "imp" / "views").exists()


def test_features_stage_reads_imported_demos(exported, tmp_path):
    """make features (image-only store, no backbone) on imported 128 px demos: every frame, action and
    proprio arrives as from any demo file."""
    from pipeline.features import FeaturesConfig, run
    from cache.store import FeatureStore
    _, res = run_import(exported["png"], tmp_path / "imp", tasks_spec="0", size=128)
    out = run(FeaturesConfig(suite="object", data=str(tmp_path / "imp"), backbone="none", images=True,
                             policy_image_size=128, out=str(tmp_path / "store.zarr")), progress=False).path
    store = FeatureStore(out)
    assert store.done_flags().all() and store.lengths.tolist() == list(LENGTHS)
    with DemoFile(res.files[0]) as df:
        demos = {k: df.demo(k) for k in df.keys}
    for k, d in demos.items():
        i = next(j for j, ref in enumerate(store.demos) if ref.file == res.files[0].name and ref.key == k)
        assert np.array_equal(store.root["actions"][i, :len(d)], d.actions.astype(np.float32)), k
        assert np.array_equal(store.root["proprio"][i, :len(d)], d.proprio.astype(np.float32)), k
        assert np.array_equal(store.read_demo_images(i), np.stack([d.agentview, d.wrist], 1)), k   # 128 px: as stored


# ---- the CLI, the hub, the official files ----------------------------------------------------------------
def test_cli_errors_are_one_line(tmp_path, capsys):
    from pipeline.__main__ import main
    assert main(["import", "--src", str(tmp_path / "nothing-here")]) == 2
    assert main(["import", "--src", str(tmp_path), "--suite", "object"]) == 2
    assert main(["export", "--format", "rlds"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(x.startswith("error: ") for x in err)
    assert "meta/info.json" in err[1] and "'rlds'" in err[2]


def test_hub_source_offline(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    from pipeline.import_data import ImportConfig, run
    with pytest.raises(ValueError) as e:
        run(ImportConfig(src="nobody-here/no-such-dataset", suite="object", artifacts=str(tmp_path)), progress=False)
    msg = one_line(e)
    assert "nobody-here/no-such-dataset" in msg and "hf download" in msg and "SRC=DIR" in msg


def fake_hub(monkeypatch, src: Path, cache: Path) -> list[list[str]]:
    """huggingface_hub.snapshot_download stood in by a copy of the files of the local dataset `src`
    that match `allow_patterns` (fnmatch, as the Hub filters) into one snapshot folder, which keeps
    what earlier calls fetched, like the Hub's cache; returns the list of each call's patterns."""
    import fnmatch
    import huggingface_hub
    calls: list[list[str]] = []

    def snapshot_download(repo_id, repo_type=None, allow_patterns=None, **kw):
        assert repo_type == "dataset"
        calls.append(list(allow_patterns))
        for f in sorted(src.rglob("*")):
            rel = f.relative_to(src).as_posix()
            if f.is_file() and any(fnmatch.fnmatch(rel, p) for p in allow_patterns):
                (cache / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy(f, cache / rel)
        return str(cache)

    monkeypatch.setattr(huggingface_hub, "snapshot_download", snapshot_download)
    return calls


@pytest.mark.parametrize("layout", ["tasks_column", "no_tasks_column"])
def test_hub_import_fetches_what_it_needs(layout, demos_dir, exported, tasks, tmp_path, monkeypatch):
    """SRC=<hub id> through a stand-in for snapshot_download. lerobot/libero's layout (video, a `tasks`
    column): meta/ first, then only the data and video files of the chosen task's episodes.
    HuggingFaceVLA/libero's (PNG in the table, no `tasks` column): meta/, then the data files, whose
    task_index names each episode's task, and nothing more (they hold the images too)."""
    import pyarrow.parquet as pq
    from pipeline.import_data import ImportConfig, run
    from formats.lerobot import LeRobotDataset
    if layout == "tasks_column":
        src = export(demos_dir, tasks, tmp_path / "src", "h264", data_file_mb=1e-6, video_file_mb=1e-6).path
        ds = LeRobotDataset(src)
        mine = [e for e in ds.episodes if e.task == tasks[1].language]
        want = {e.data_file for e in mine} | {v[0] for e in mine for v in e.videos.values()}
        want = sorted(p.relative_to(src).as_posix() for p in want)
        assert len({e.data_file for e in ds.episodes}) == 4 and len(want) >= 4
        expected = [["meta/*"], ["meta/*", *want]]
        tasks_spec, names = "1", [tasks[1].name]
    else:
        src = _copy(exported["png"], tmp_path / "src")
        p = src / "meta/episodes/chunk-000/file-000.parquet"
        pq.write_table(pq.read_table(p).drop_columns(["tasks"]), p)
        expected = [["meta/*"], ["meta/*", "data/chunk-000/file-000.parquet"]]
        tasks_spec, names = "all", [t.name for t in tasks]
    calls = fake_hub(monkeypatch, src, tmp_path / "hub-cache")
    res = run(ImportConfig(src="someone/libero-like", suite="object", tasks=tasks_spec, data=str(tmp_path / "out"),
                           image_size=S), progress=False)
    assert calls == expected
    assert sorted(p.name for p in res.files) == sorted(f"{n}_demo.hdf5" for n in names)
    for f in res.files:
        with DemoFile(f) as df, DemoFile(demo_path(demos_dir, f.name[:-len("_demo.hdf5")])) as a:
            assert len(df) == len(LENGTHS) and np.array_equal(df.demo(1).actions, a.demo(1).actions)
        with h5py.File(f) as h:
            assert h["data"].attrs["source"] == "lerobot:someone/libero-like"


def test_download_offline_names_files(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    from pipeline.download import DownloadConfig, run
    with pytest.raises(ValueError) as e:
        run(DownloadConfig(suite="long", artifacts=str(tmp_path)))
    msg = one_line(e)
    assert "libero_10" in msg and "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it_demo.hdf5" in msg
    assert str(tmp_path / "downloads" / "libero" / "libero_10") in msg


def test_download_links_files_where_features_look(tmp_path, monkeypatch, tasks):
    """A stand-in for the Hub writes suite long's ten files (one tiny demo each, states as wide as the
    task's MuJoCo state); they are linked into $ARTIFACTS/demos/long, where `make features SUITE=long`
    (image-only store, no backbone; one task, to build one environment only) finds and reads them;
    a rerun with every file present never calls the Hub."""
    import huggingface_hub
    from cache.store import FeatureStore
    from pipeline.download import DownloadConfig, run
    from pipeline.features import FeaturesConfig, run as features
    from formats.lerobot import LIBERO_HF_REPO
    calls, long_tasks = [], list_tasks("long")

    def fake_snapshot(repo_id, repo_type, local_dir, allow_patterns, **kw):
        calls.append((repo_id, allow_patterns))
        folder = Path(local_dir) / "libero_10"
        for i, t in enumerate(long_tasks):
            d = synth_demo(3, 16, i)
            d.states = np.repeat(np.asarray(t.init_states())[:1], 3, axis=0)
            with DemoWriter(demo_path(folder, t.name), t, image_size=16) as w:
                w.add(d)
        return local_dir

    monkeypatch.setattr(huggingface_hub, "snapshot_download", fake_snapshot)
    linked = run(DownloadConfig(suite="long", artifacts=str(tmp_path)))
    assert calls == [(LIBERO_HF_REPO, ["libero_10/*"])] and len(linked) == 10
    assert all(p.parent == tmp_path / "demos" / "long" and p.is_file() for p in linked)
    assert run(DownloadConfig(suite="long", artifacts=str(tmp_path))) == linked and len(calls) == 1
    res = features(FeaturesConfig(suite="long", tasks="0", backbone="none", images=True, policy_image_size=16,
                                  artifacts=str(tmp_path)), progress=False)
    assert res.path.parent == tmp_path / "features" / "long"
    store = FeatureStore(res.path)
    assert store.done_flags().all() and [r.file for r in store.demos] == [f"{long_tasks[0].name}_demo.hdf5"]
    with DemoFile(tmp_path / "downloads" / "libero" / "libero_10" / store.demos[0].file) as df:
        d = df.demo(0)
    assert np.array_equal(store.root["actions"][0, :3], d.actions.astype(np.float32))
