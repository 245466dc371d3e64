"""Camera view math: look-at, orbits, parsing, projection (no simulator needed)."""
import math

import numpy as np
import pytest

from sims.views import (CameraInfo, View, get_view, look_at_quat, optical_axis_pivot, quat_to_mat,
                        resolve_views, sweep_views, unseen_names)

# Default agentview poses of the LIBERO scene families (pos, quat wxyz, work-surface height).
DEFAULTS = {
    "floor": ([0.8965773716836134, 5.216182733499864e-07, 0.65],
              [0.6182166934013367, 0.3432307541370392, 0.3432314395904541, 0.6182177066802979], -0.035),
    "tabletop": ([0.6586131746834771, 0.0, 1.6103500240372423],
                 [0.6380177736282349, 0.3048497438430786, 0.30484986305236816, 0.6380177736282349], 0.9),
}


@pytest.mark.parametrize("family", DEFAULTS)
def test_look_at_pivot_reproduces_default_orientation(family):
    pos, quat, z = DEFAULTS[family]
    pivot = optical_axis_pivot(np.array(pos), np.array(quat), z)
    assert pivot[2] == pytest.approx(z)
    assert abs(pivot[1]) < 1e-5 and -0.3 < pivot[0] < -0.1  # the axis hits the scene near x=-0.2, y=0
    q = look_at_quat(np.array(pos), pivot)
    assert np.allclose(q, np.array(quat) / np.linalg.norm(quat), atol=1e-6)


def test_original_pose_is_untouched_bit_for_bit():
    pos, quat, z = DEFAULTS["floor"]
    pivot = optical_axis_pivot(np.array(pos), np.array(quat), z)
    p, q = View("original").pose(np.array(pos), np.array(quat), pivot)
    assert np.array_equal(p, pos) and np.array_equal(q, quat)


def test_orbit_keeps_distance_and_turns_about_vertical():
    pos, quat, z = DEFAULTS["tabletop"]
    pos, quat = np.array(pos), np.array(quat)
    pivot = optical_axis_pivot(pos, quat, z)
    r0 = np.linalg.norm(pos - pivot)
    p, q = View("y", yaw=90.0).pose(pos, quat, pivot)
    assert np.linalg.norm(p - pivot) == pytest.approx(r0)
    assert p[2] == pytest.approx(pos[2])                     # yaw keeps the height
    v0, v1 = (pos - pivot)[:2], (p - pivot)[:2]
    assert math.degrees(math.atan2(v1[1], v1[0]) - math.atan2(v0[1], v0[0])) % 360 == pytest.approx(90.0)
    # the new camera looks at the pivot: its -z axis points there
    d = -quat_to_mat(q)[:, 2]
    assert np.allclose(d, (pivot - p) / np.linalg.norm(pivot - p), atol=1e-9)

    p2, _ = View("e", elev=10.0, dist=1.5).pose(pos, quat, pivot)
    el0 = math.degrees(math.asin((pos - pivot)[2] / r0))
    el2 = math.degrees(math.asin((p2 - pivot)[2] / np.linalg.norm(p2 - pivot)))
    assert el2 - el0 == pytest.approx(10.0)
    assert np.linalg.norm(p2 - pivot) == pytest.approx(1.5 * r0)


def test_adapt3r_offset_moves_by_the_published_vector():
    pos, quat, z = DEFAULTS["floor"]
    pos, quat = np.array(pos), np.array(quat)
    pivot = optical_axis_pivot(pos, quat, z)
    p, _ = get_view("adapt3r_medium", "floor").pose(pos, quat, pivot)
    assert np.allclose(p - pos, [-0.2, 0.7, -0.2])


def test_resolve_views_sets_lists_and_parametric_groups():
    assert [v.name for v in resolve_views("unseen", "floor")] == unseen_names("floor")
    assert len(unseen_names("floor")) >= 3
    vs = resolve_views("original,yaw=30,elev=10,yaw=-30,dist=1.2,unseen_left")
    assert [v.name for v in vs] == ["original", "yaw=30,elev=10", "yaw=-30,dist=1.2", "unseen_left"]
    assert (vs[1].yaw, vs[1].elev, vs[2].yaw, vs[2].dist) == (30.0, 10.0, -30.0, 1.2)
    assert [v.name for v in resolve_views("all")][0] == "original" and len(resolve_views("all")) == 4
    sweep = sweep_views()
    assert [v.yaw for v in sweep if v.name.startswith("yaw")] == [-45, -30, -15, 0, 15, 30, 45]


@pytest.mark.parametrize("spec,needle", [
    ("sideways", "unknown view 'sideways'; valid: original, unseen_left"),
    ("yaw=abc", "yaw='abc' is not a number"),
    ("roll=5", "unknown parameter 'roll'"),
    ("dist=0", "dist must be > 0"),
])
def test_bad_view_names_give_one_line_errors(spec, needle):
    with pytest.raises(ValueError) as e:
        resolve_views(spec)
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_intrinsics_and_extrinsics_project_the_pivot_to_the_image_centre():
    pos, quat, z = DEFAULTS["floor"]
    pos, quat = np.array(pos), np.array(quat)
    pivot = optical_axis_pivot(pos, quat, z)
    cam = CameraInfo("agentview", 128, 128, 45.0, pos, quat)
    assert cam.K[0, 0] == pytest.approx(64 / math.tan(math.radians(22.5)))
    assert np.allclose(cam.project(pivot[None]), [[64.0, 64.0]], atol=1e-6)
    up = pivot + np.array([0, 0, 0.1])       # higher in the world -> higher in the upright image
    right = pivot + np.array([0, 0.1, 0])    # the camera looks along -x, so +y is image right
    (u_up, v_up), (u_r, v_r) = cam.project(np.stack([up, right]))
    assert v_up < 64 and u_r > 64


def test_pan_and_tilt_turn_the_camera_in_place_by_their_angles():
    from sims.views import quat_to_mat
    pos, quat, z = DEFAULTS["tabletop"]
    pos, quat = np.array(pos), np.array(quat)
    pivot = optical_axis_pivot(pos, quat, z)
    R0 = quat_to_mat(View("o").pose(pos, quat, pivot)[1])
    for kw, angle in ((dict(pan=10.0), 10.0), (dict(tilt=-7.0), 7.0)):
        p, q = View("t", **kw).pose(pos, quat, pivot)
        R = quat_to_mat(q)
        assert np.array_equal(p, pos)                                            # in place
        cos = float(np.clip(R[:, 2] @ R0[:, 2], -1, 1))                         # optical axis turned by the angle
        assert math.degrees(math.acos(cos)) == pytest.approx(angle, abs=1e-3)
    left = quat_to_mat(View("l", pan=10.0).pose(pos, quat, pivot)[1])
    assert float(-left[:, 2] @ R0[:, 0]) < 0                                     # positive pan looks to the left
    up = quat_to_mat(View("u", tilt=5.0).pose(pos, quat, pivot)[1])
    assert float(-up[:, 2] @ R0[:, 1]) > 0                                       # positive tilt looks up


def test_camera_shift_levels_grow_with_the_level():
    from sims.views import level_views, view_level
    views = resolve_views("levels")
    assert [v.name for v in views] == [f"level{L}{v}" for L in range(1, 6) for v in "ab"]
    assert [v.name for v in resolve_views("level3")] == ["level3a", "level3b"]
    a = [v for v in views if v.name.endswith("a")]
    assert [v.yaw for v in a] == [15, 30, 45, 60, 75] and a[-1].dist == 2.0 and a[-1].pan == 10
    b = [v for v in views if v.name.endswith("b")]
    assert all(v.elev == 15 for v in b) and b[-1].yaw == -75 and b[-1].tilt == 10
    assert [view_level(v.name) for v in level_views()] == [1, 1, 2, 2, 3, 3, 4, 4, 5, 5]
    assert view_level("original") == 0 and view_level("unseen_left") is None
    with pytest.raises(ValueError, match="valid: level1..level5"):
        resolve_views("level6")
