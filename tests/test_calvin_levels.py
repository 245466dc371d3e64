"""Camera-shift levels on CALVIN's static camera (sims/calvin.py): the orbit, the distance and the in-place
pan / tilt of sims/views.py `level_view`. Skipped without calvin_env."""
import math
from pathlib import Path

import numpy as np
import pytest

from sims import calvin_install

ROOT = Path(__file__).resolve().parent.parent
pytest.importorskip("pybullet", reason="pybullet not installed (pip install -r requirements.txt)")
if calvin_install.locate() is None:   # puts $CALVIN_ENV or the installed copy on sys.path
    pytest.skip("calvin_env is not installed: run `python -m sims.calvin_install`", allow_module_level=True)
pytest.importorskip("calvin_env", reason="calvin_env is not installed: run `python -m sims.calvin_install`")

from sims.calvin import CalvinEnv, calvin_views  # noqa: E402
from sims.views import View, get_view, quat_to_mat  # noqa: E402

SIZE = 96   # small images keep the TinyRenderer fast


@pytest.fixture(scope="module")
def env():
    e = CalvinEnv("open_drawer", image_size=SIZE)
    yield e
    e.close()


@pytest.fixture()
def cenv(env):
    env.set_view("original")
    yield env
    env.set_view("original")


def _rot(axis, deg):
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])}[axis]


def test_levels_resolve_for_calvin():
    assert [v.name for v in calvin_views("levels")] == [f"level{L}{v}" for L in range(1, 6) for v in "ab"]
    assert [v.name for v in calvin_views("original,level5")] == ["original", "level5a", "level5b"]


def test_level5b_orbits_and_turns_the_static_camera_in_place(cenv):
    """level5b: orbit 75 deg right, 15 deg higher, then pan -10 and tilt +10 deg about the camera itself."""
    level = get_view("level5b", "calvin")
    assert (level.yaw, level.elev, level.pan, level.tilt) == (-75.0, 15.0, -10.0, 10.0)
    state = cenv.reset(0)["state"]
    before = cenv.render_state(state)
    cam0 = cenv.camera()
    cenv.set_view(View("orbit_only", yaw=level.yaw, elev=level.elev, dist=level.dist))
    orbit = cenv.render_state(state)
    cam_orbit = cenv.camera()
    cenv.set_view("level5b")
    after = cenv.render_state(state)
    cam = cenv.camera()
    # the camera moved and the picture changed; the wrist camera did not
    assert np.linalg.norm(cam.pos - cam0.pos) > 0.5
    assert np.abs(before["agentview"].astype(int) - after["agentview"]).mean() > 10
    assert np.array_equal(before["wrist"], after["wrist"])
    # the pan / tilt is applied: same position as the bare orbit, orientation turned by pan then tilt in
    # the camera's own frame, so the picture differs from the bare orbit's and the pivot leaves the centre
    assert np.allclose(cam.pos, cam_orbit.pos, atol=1e-9)
    turn = quat_to_mat(cam_orbit.quat).T @ quat_to_mat(cam.quat)
    assert np.allclose(turn, _rot("y", level.pan) @ _rot("x", level.tilt), atol=1e-6)
    assert np.abs(orbit["agentview"].astype(int) - after["agentview"]).mean() > 5
    pivot = cenv.camera_default.pivot[None]
    assert np.allclose(cam_orbit.project(pivot), [[SIZE / 2, SIZE / 2]], atol=1e-6)
    assert np.linalg.norm(cam.project(pivot) - SIZE / 2) > 5
    assert cenv.reset(0)["agentview"].tolist() == after["agentview"].tolist()   # the view survives reset


def test_level5a_moves_the_camera_out_to_twice_the_distance(cenv):
    level = get_view("level5a", "calvin")
    assert (level.yaw, level.dist, level.pan) == (75.0, 2.0, 10.0)
    state = cenv.reset(0)["state"]
    before = cenv.render_state(state)
    pivot = cenv.camera_default.pivot
    d0 = np.linalg.norm(cenv.camera().pos - pivot)
    cenv.set_view("level5a")
    after = cenv.render_state(state)
    assert np.linalg.norm(cenv.camera().pos - pivot) == pytest.approx(2.0 * d0, rel=1e-6)
    assert np.abs(before["agentview"].astype(int) - after["agentview"]).mean() > 10
