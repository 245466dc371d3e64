"""Official LIBERO HDF5 layout: write/read round trip, re-rendering from states, bad files."""
import json
import os

import h5py
import numpy as np
import pytest

from formats.demos import AtomicH5, DemoFile, DemoWriter, list_demo_files


def test_round_trip_keeps_every_field(demo_file, recorded_demo):
    with DemoFile(demo_file) as f:
        assert f.keys == ["demo_0", "demo_1"]
        assert f.language == "pick up the alphabet soup and place it in the basket"
        d = f.demo(1)
    for name in ("actions", "states", "agentview", "wrist", "ee_states", "gripper_states", "joint_states", "robot_states"):
        assert np.array_equal(getattr(d, name), getattr(recorded_demo, name)), name
    assert d.proprio.shape == (12, 8) and np.allclose(d.proprio[:, :6], recorded_demo.ee_states)
    assert d.model_file.startswith("<mujoco") and d.init_state.shape == recorded_demo.states[0].shape


def test_layout_key_by_key_and_libero_reader_accepts_it(demo_file, capsys):
    with h5py.File(demo_file) as f:
        a = f["data"].attrs
        assert (a["num_demos"], a["total"], a["macros_image_convention"]) == (2, 24, "opengl")
        assert json.loads(a["problem_info"])["language_instruction"].startswith("pick up the alphabet soup")
        assert "(problem LIBERO_Floor_Manipulation)" in a["bddl_file_content"]
        g = f["data/demo_0"]
        shapes = {k: g[k].shape for k in ("actions", "states", "robot_states", "rewards", "dones")}
        assert shapes == {"actions": (12, 7), "states": (12, 110), "robot_states": (12, 9), "rewards": (12,), "dones": (12,)}
        assert g["dones"][-1] == 1 and g["dones"][:-1].sum() == 0 and g.attrs["num_samples"] == 12
        o = g["obs"]
        assert {k: o[k].shape[1:] for k in o} == {
            "agentview_rgb": (128, 128, 3), "eye_in_hand_rgb": (128, 128, 3), "gripper_states": (2,),
            "joint_states": (7,), "ee_states": (6,), "ee_pos": (3,), "ee_ori": (3,)}
        # stored upside down (OpenGL), as LIBERO ships them
        with DemoFile(demo_file) as df:
            assert np.array_equal(o["agentview_rgb"][3], df.demo(0).agentview[3][::-1])
    from libero.libero.utils.dataset_utils import get_dataset_info
    get_dataset_info(str(demo_file), verbose=False)
    out = capsys.readouterr().out
    assert "total transitions: 24" in out and "total trajectories: 2" in out


def test_rerender_from_states_at_original_reproduces_stored_images(env, demo_file):
    with DemoFile(demo_file) as f:
        d = f.demo(0)
    for t in range(len(d)):
        assert np.array_equal(env.render_camera(d.states[t]), d.agentview[t]), t
        assert np.array_equal(env.render_camera(d.states[t], "robot0_eye_in_hand"), d.wrist[t]), t


def test_missing_truncated_keyless_files_name_file_and_key(tmp_path, demo_file):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        DemoFile(tmp_path / "nope_demo.hdf5")
    trunc = tmp_path / "trunc_demo.hdf5"
    trunc.write_bytes(demo_file.read_bytes()[: os.path.getsize(demo_file) // 3])
    with pytest.raises(ValueError, match=f"{trunc}: "):
        with DemoFile(trunc) as f:
            f.demo(0)
    keyless = tmp_path / "keyless_demo.hdf5"
    keyless.write_bytes(demo_file.read_bytes())
    with h5py.File(keyless, "a") as f:
        del f["data/demo_0/actions"]
        del f["data/demo_1/obs/ee_states"]
    with DemoFile(keyless) as f:
        with pytest.raises(ValueError, match=r"keyless_demo.hdf5: missing key 'data/demo_0/actions'"):
            f.demo(0)
        with pytest.raises(ValueError, match=r"missing key 'data/demo_1/obs/ee_states'"):
            f.demo(1)
        with pytest.raises(ValueError, match=r"missing key 'data/demo_7'"):
            f.demo(7)
    empty = tmp_path / "empty_demo.hdf5"
    with h5py.File(empty, "w") as f:
        f.create_group("other")
    with pytest.raises(ValueError, match="missing key 'data'"):
        DemoFile(empty)
    with pytest.raises(FileNotFoundError, match="holds no"):
        list_demo_files(_empty_dir(tmp_path))


def _empty_dir(tmp_path):
    p = tmp_path / "empty_dir"
    p.mkdir()
    return p


def test_writer_leaves_nothing_when_interrupted(tmp_path, recorded_demo, object_env):
    path = tmp_path / "x_demo.hdf5"
    with pytest.raises(RuntimeError):
        with DemoWriter(path, object_env.task) as w:
            w.add(recorded_demo)
            raise RuntimeError("killed mid-write")
    assert not path.exists() and list(tmp_path.iterdir()) == []
    bad = type(recorded_demo)(**{**recorded_demo.__dict__, "states": recorded_demo.states[:-1]})
    with pytest.raises(ValueError, match="'states' has 11 steps, actions have 12"):
        with DemoWriter(path, object_env.task) as w:
            w.add(bad)
    assert list(tmp_path.iterdir()) == []
    with AtomicH5(tmp_path / "ok.hdf5") as a:
        a.f["x"] = np.arange(3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ok.hdf5"]
