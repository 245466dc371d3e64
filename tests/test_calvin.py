"""CALVIN env D (sims/calvin/env.py), its installer and its scripted expert; the camera-shift levels on its
static camera. Skipped where no calvin_env copy exists (conftest.calvin_or_skip)."""
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import calvin_or_skip
from sims.calvin import install as calvin_install

ROOT = Path(__file__).resolve().parent.parent
calvin_or_skip()   # puts $CALVIN_ENV or the installed copy on sys.path; an error where a copy exists

from sims.calvin.env import (CALVIN_UNSEEN, DRAWER, LED, LIGHTBULB, SLIDER, STATE_DIM, SWITCH, TASKS,  # noqa: E402
                         CalvinEnv, calvin_views, get_task)
from sims.views import View, get_view, quat_to_mat  # noqa: E402

SIZE = 96   # small images keep the TinyRenderer fast; the default (200) is checked once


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


@pytest.fixture(scope="module")
def headless():
    """No rendering: the expert and long episodes."""
    envs = {}

    def get(task):
        if task not in envs:
            for e in envs.values():
                e.close()
            envs.clear()
            envs[task] = CalvinEnv(task, render=False)
        return envs[task]
    yield get
    for e in envs.values():
        e.close()


def test_tasks_instructions_and_bad_names():
    assert len(TASKS) == 8 and get_task("open_drawer").language == "pull the handle to open the drawer"
    assert get_task(7).name == "move_slider_right"
    with pytest.raises(ValueError, match="valid: open_drawer, close_drawer.*move_slider_right"):
        CalvinEnv("open_the_door", render=False)
    with pytest.raises(ValueError, match="unseen_left.*unseen_low"):
        calvin_views("unseen_sideways")
    assert [v.name for v in calvin_views("unseen")] == list(CALVIN_UNSEEN)
    assert [v.name for v in calvin_views("all")] == ["original", *CALVIN_UNSEEN]


def test_reset_is_seeded_and_independent_of_history(cenv):
    o1 = cenv.reset(3)
    assert o1["agentview"].shape == (SIZE, SIZE, 3) and o1["agentview"].dtype == np.uint8
    assert o1["wrist"].shape == (SIZE, SIZE, 3)
    assert o1["proprio"].shape == (8,) and o1["proprio"].dtype == np.float32
    assert o1["state"].shape == (STATE_DIM,)
    rng = np.random.default_rng(0)
    actions = np.c_[rng.uniform(-1, 1, (8, 6)), np.ones(8)]
    first = [cenv.step(a)[0]["state"] for a in actions]
    cenv.reset(4)                                   # another episode in between, ending in a closed grip
    for a in actions[:5]:                           # (LIBERO's soft reset once kept the grip: tests/test_env.py)
        between = cenv.step(a * [1, 1, 1, 1, 1, 1, -1])[0]["state"]
    assert between[14] < 0 and between[14] != o1["state"][14]   # the grip command was closed before the reset
    o2 = cenv.reset(3)
    assert np.array_equal(o1["state"], o2["state"])
    assert np.array_equal(o1["agentview"], o2["agentview"]) and np.array_equal(o1["wrist"], o2["wrist"])
    second = [cenv.step(a)[0]["state"] for a in actions]
    assert np.array_equal(np.array(first), np.array(second))   # the episode replays exactly
    assert not np.array_equal(cenv.reset(5)["state"], o1["state"])
    # proprio: tcp pos, euler, gripper width, gripper action; action moves the TCP (1.0 = 2 cm)
    o = cenv.reset(3)
    assert np.allclose(o["proprio"], o["state"][[0, 1, 2, 3, 4, 5, 6, 14]], atol=1e-6)
    for _ in range(5):
        o, success, done = cenv.step(np.array([1.0, 0, 0, 0, 0, 0, 1]))
    assert 0.06 < o["proprio"][0] - o1["proprio"][0] < 0.11 and not success and not done
    with pytest.raises(ValueError, match=r"action must have shape \(7,\)"):
        cenv.step(np.zeros(6))


@pytest.mark.parametrize("seed", [0, 1])
def test_precondition_holds_after_reset(cenv, seed):
    def logical(state):
        s = state[15:39]
        return {"drawer": "open" if s[DRAWER] > 0.12 else "closed", "slider": "left" if s[SLIDER] > 0.14 else "right",
                "lightbulb": int(s[LIGHTBULB]), "led": int(s[LED]), "switch_on": s[SWITCH] > 0.044}
    want = {"open_drawer": ("drawer", "closed"), "close_drawer": ("drawer", "open"),
            "turn_on_lightbulb": ("lightbulb", 0), "turn_off_lightbulb": ("lightbulb", 1),
            "turn_on_led": ("led", 0), "turn_off_led": ("led", 1),
            "move_slider_left": ("slider", "right"), "move_slider_right": ("slider", "left")}
    placed, blocks = set(), []
    for task in TASKS:
        init = cenv.initial_state(seed, task)
        placed.add(tuple(init[21:39]))
        obs = cenv.reset(init)
        st = logical(obs["state"])
        key, value = want[task]
        assert st[key] == value, (task, st)
        assert st["switch_on"] == bool(st["lightbulb"])      # the bulb follows the switch
        info = cenv.start_info["scene_info"]
        assert info["lights"]["lightbulb"]["logical_state"] == st["lightbulb"]
        assert info["lights"]["led"]["logical_state"] == st["led"]
        blocks.append(obs["state"][21:39])
    assert len(placed) == 1                                    # the seed, not the task, places the blocks
    # after reset's physics step they agree to ~5e-6 (the table's other joints differ per task; the spread was
    # there before sims/calvin/env.py's reset dropped stale contacts, and 6-decimal rounding agreed by chance)
    assert np.abs(np.array(blocks) - blocks[0]).max() < 2e-5
    assert cenv.reset(seed)["state"][15 + DRAWER] < 0.03       # this env's own task: open_drawer


def test_wide_placement_spreads_the_tasks_own_fixture_and_keeps_the_rest(cenv, headless):
    """`wide`: the seeded scene of the same seed with the task's door anywhere in WIDE_RANGES; the
    precondition still holds, the expert still solves it, and an unknown placement is refused."""
    from sims.calvin.env import WIDE_RANGES, initial_state
    from sims.calvin.expert import run_episode
    seeds = range(40)
    for task, (index, lo, hi) in WIDE_RANGES.items():
        wide = np.array([cenv.initial_state(s, task, placement="wide") for s in seeds])
        seeded = np.array([cenv.initial_state(s, task) for s in seeds])
        values = wide[:, 15 + index]
        assert lo <= values.min() and values.max() <= hi, task
        assert values.max() - values.min() > 0.8 * (hi - lo), task           # spread over the range
        assert np.ptp(seeded[:, 15 + index]) <= 0.02 + 1e-9, task            # seeded: within 2 cm of one end
        other = np.ones(wide.shape[1], bool)
        other[15 + index] = False
        assert np.array_equal(wide[:, other], seeded[:, other]), task        # nothing else moves
    led = "turn_on_led"                                                       # no resting position to vary
    assert np.array_equal(cenv.initial_state(3, led, placement="wide"), cenv.initial_state(3, led))
    with pytest.raises(ValueError, match="unknown placement 'sampled' for CALVIN; valid: seeded, wide"):
        cenv.initial_state(0, placement="sampled")
    e = headless("open_drawer")           # the widest start: the drawer already 5+ cm open
    seed = next(s for s in seeds if e.initial_state(s, placement="wide")[15 + DRAWER] > 0.05)
    ok, _, _, reason = run_episode(e, seed=initial_state(e, "wide", seed))
    assert ok, reason


def test_stored_state_rerenders_pixel_identically(cenv):
    obs = cenv.reset(2)
    rng = np.random.default_rng(1)
    for t in range(12):
        obs, _, _ = cenv.step(np.r_[rng.uniform(-1, 1, 6), 1.0 if t < 6 else -1.0])
    cenv.reset(6)                                             # somewhere else entirely
    again = cenv.render_state(obs["state"])
    assert np.array_equal(again["agentview"], obs["agentview"])
    assert np.array_equal(again["wrist"], obs["wrist"])
    assert np.allclose(again["state"], obs["state"], atol=1e-9)
    calvin39 = cenv.render_state(obs["state"][:39])          # CALVIN's robot_obs + scene_obs only
    assert np.array_equal(calvin39["agentview"], obs["agentview"])


def test_original_view_is_calvins_static_camera(cenv):
    cenv.set_view("unseen_left")
    cenv.set_view("original")
    cfg = cenv.cfg.cameras.static
    cam = cenv.camera()
    assert np.allclose(cam.pos, cfg.look_from, atol=1e-6) and cam.fovy == cfg.fov == 10.0
    assert cenv._static_view_matrix == tuple(cenv._static_cam.viewMatrix)   # calvin_env's own matrix
    obs = cenv.reset(1)
    rgb, _ = cenv._static_cam.render()                       # calvin_env's StaticCamera.render()
    assert np.array_equal(rgb, obs["agentview"])
    # the pivot (optical axis on the table top) projects to the image centre
    assert np.allclose(cam.project(cenv.camera_default.pivot[None]), [[SIZE / 2, SIZE / 2]], atol=1e-6)
    look_at = np.asarray(cfg.look_at)
    assert np.allclose(cam.project(look_at[None]), [[SIZE / 2, SIZE / 2]], atol=1e-6)


def _table_fraction(e) -> float:
    p = e._p
    img = p.getCameraImage(SIZE, SIZE, viewMatrix=e._static_view_matrix, projectionMatrix=e._static_proj,
                           renderer=p.ER_TINY_RENDERER, physicsClientId=e.cid)
    seg = np.reshape(img[4], (SIZE, SIZE)) & ((1 << 24) - 1)
    return float(np.mean(seg == e.table_uid))


@pytest.mark.parametrize("view", list(CALVIN_UNSEEN) + ["yaw=20,elev=5,dist=1.2"])
def test_unseen_view_moves_the_camera_and_keeps_the_table(cenv, view):
    state = cenv.reset(0)["state"]
    before = cenv.render_state(state)
    pos0, table0 = cenv.camera().pos, _table_fraction(cenv)
    cenv.set_view(view)
    after = cenv.render_state(state)
    cam = cenv.camera()
    assert np.linalg.norm(cam.pos - pos0) > 0.5
    assert np.abs(before["agentview"].astype(int) - after["agentview"]).mean() > 10
    assert np.array_equal(before["wrist"], after["wrist"])    # only the static camera moves
    assert np.allclose(cam.project(cenv.camera_default.pivot[None]), [[SIZE / 2, SIZE / 2]], atol=1e-6)
    assert table0 > 0.3 and _table_fraction(cenv) > 0.25      # the table still fills the picture
    links = ("drawer_link", "slide_link", "button_link", "switch_link", "light_link")
    fixtures = [cenv.link_pose(link)[0] for link in links]
    uv = cam.project(np.array(fixtures))
    assert np.all((uv > 0) & (uv < SIZE)), uv                # every fixture in the image
    assert cenv.reset(0)["agentview"].tolist() == after["agentview"].tolist()   # the view survives reset


def test_default_image_size_and_pool_constructor():
    from sims.calvin.env import make_env
    with make_env("calvin", "turn_on_led", max_steps=50) as e:
        obs = e.reset(0)
        assert obs["agentview"].shape == (200, 200, 3) and obs["wrist"].shape == (200, 200, 3)
        assert e.max_steps == 50 and e.camera("wrist").fovy == 75.0
    with pytest.raises(ValueError, match="calvin"):
        make_env("object", 0)


@pytest.mark.parametrize("task", ["open_drawer", "turn_on_led"])
def test_expert_solves_and_zero_actions_do_not(headless, task):
    from sims.calvin.expert import run_episode
    e = headless(task)
    ok, steps, episode, reason = run_episode(e, seed=4, record=True)
    assert ok, reason
    assert steps < e.max_steps and e.check_success()
    assert episode.actions.shape == (steps, 7) and np.abs(episode.actions).max() <= 1.0
    e.reset(4)
    for _ in range(e.max_steps):
        _, success, done = e.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))
        assert not success
    assert done and not e.check_success()


def test_installer_copies_idempotently_and_require_explains(tmp_path, monkeypatch):
    src = calvin_install.default_src()
    if src is None:
        pytest.skip("shared/third_party/calvin_env not present")
    dest = tmp_path / "calvin_env"
    calvin_install.install(src, dest, write_pth=False)
    stamp = (dest / "INSTALL.json").read_text()
    assert (dest / "calvin" / "new_playtable_validation.yaml").is_file() and os.access(dest / "setup.py", os.W_OK)
    calvin_install.install(src, dest, write_pth=False)        # second run: nothing to do
    assert (dest / "INSTALL.json").read_text() == stamp
    monkeypatch.setenv("CALVIN_ENV", str(dest))
    paths = calvin_install.locate()
    assert paths.root == dest.resolve() and paths.tasks_yaml == dest.resolve() / "calvin" / "new_playtable_tasks.yaml"
    monkeypatch.setenv("CALVIN_ENV", str(tmp_path / "nowhere"))
    with pytest.raises(calvin_install.CalvinNotInstalled, match=r"python -m sims.calvin.install") as e:
        calvin_install.require()
    assert "\n" not in str(e.value)


def test_installer_cli_skips_a_missing_source(tmp_path):
    r = subprocess.run([sys.executable, "-m", "sims.calvin.install", "--src", str(tmp_path / "none"), "--if-available",
                        "--dest", str(tmp_path / "d")], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "not found" in r.stdout


# ---- camera-shift levels (sims/views.py level_view) on the static camera ------------------------------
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


# ---- multi-view pretraining sets of CALVIN scenes (sims/calvin/multiview.py, make pretrain-data SUITES=calvin)
def test_calvin_sets_lift_onto_the_surfaces_pybullet_reports_and_agree_across_views(cenv):
    """A set of the original, wrist and two drawn cameras at SIZE px. (a) Pixels of the table's top lifted with
    their depth, K and world_from_camera lie where PyBullet's rayTest through the pixel centre hits it (an
    independent distance; the table's body is the surface whose collision shape is its visual one): 95% within
    1.1 cm, median within 4 mm (measured: median 1.0-3.8 mm, 95% 3.5-10.3 mm; float16 depth keeps 2 mm steps
    at the static camera's 4 m), and no pixel-centre slip (median lateral offset under 0.1 px). (b) The original view's pixels lifted and projected into each other view land where that view's
    depth says (median within 1 cm where not occluded). (c) Each block's centre projects onto its own class."""
    from sims.calvin import multiview as mv
    from sims.multiview import draw_views
    p = cenv._p
    state = cenv.reset(cenv.initial_state(4, placement="wide"))["state"]
    s = mv.render_set(cenv, state, ["original", mv.WRIST, *draw_views(cenv, np.random.default_rng(3), 2)], SIZE)
    assert s.rgb.shape == (4, SIZE, SIZE, 3) and s.depth.dtype == np.float16 and cenv.view.name == "original"
    grid = np.stack(np.meshgrid(np.arange(SIZE), np.arange(SIZE)), -1).reshape(-1, 2)

    def lift(i):
        K, T, d = s.K[i].astype(np.float64), s.T[i].astype(np.float64), s.depth[i].astype(np.float64).reshape(-1)
        rays = np.c_[(grid + 0.5 - K[:2, 2]) / np.diag(K)[:2], np.ones(len(grid))]
        return T[:3, 3] + (rays * d[:, None]) @ T[:3, :3].T, d

    for i in range(4):
        pts, d = lift(i)
        T = s.T[i].astype(np.float64)
        img = d.reshape(SIZE, SIZE)
        flat = np.zeros((SIZE, SIZE), bool)                   # off depth edges: both second differences small
        flat[1:-1, 1:-1] = ((np.abs(img[1:-1, :-2] + img[1:-1, 2:] - 2 * img[1:-1, 1:-1]) < 0.006)
                            & (np.abs(img[:-2, 1:-1] + img[2:, 1:-1] - 2 * img[1:-1, 1:-1]) < 0.006))
        sample = np.flatnonzero((grid % 5 == 2).all(1) & (d < 7.9) & flat.reshape(-1))
        ends = T[:3, 3] + 10 * (pts[sample] - T[:3, 3]) / np.linalg.norm(pts[sample] - T[:3, 3], axis=1, keepdims=True)
        hits = p.rayTestBatch([T[:3, 3].tolist()] * len(sample), ends.tolist(), physicsClientId=cenv.cid)
        on_top = [k for k, h in enumerate(hits) if h[0] == cenv.table_uid and h[1] == -1]
        diff = np.array([np.array(hits[k][3]) - pts[sample[k]] for k in on_top]) @ T[:3, :3]   # camera frame
        err, z = np.linalg.norm(diff, axis=1), d[sample[on_top]]
        assert len(err) > 20 and np.quantile(err, 0.95) < 0.011 and np.median(err) < 0.004, (s.views[i], len(err), err)
        lateral_px = np.median(diff[:, :2] / z[:, None] * np.diag(s.K[i])[:2], axis=0)   # a pixel-centre slip: 0.5
        assert np.abs(lateral_px).max() < 0.1, (s.views[i], lateral_px)
    pts, d0 = lift(0)
    for j in range(1, 4):
        K, T = s.K[j].astype(np.float64), s.T[j].astype(np.float64)
        cam = (pts - T[:3, 3]) @ T[:3, :3]
        uv = cam[:, :2] / cam[:, 2:] * np.diag(K)[:2] + K[:2, 2] - 0.5
        px = np.round(uv).astype(int)
        ok = (cam[:, 2] > 0.05) & (px >= 0).all(1) & (px < SIZE).all(1) & (d0 < 7.9)
        seen = s.depth[j].astype(np.float64)[px[ok, 1], px[ok, 0]]
        visible = np.abs(seen - cam[ok, 2]) < 0.05                 # the rest is occluded in view j
        assert visible.sum() > 50, (s.views[j], visible.sum())
        assert np.median(np.abs(seen - cam[ok, 2])[visible]) < 0.01, s.views[j]
    K, T = s.K[0].astype(np.float64), s.T[0].astype(np.float64)
    hits = 0
    for o in cenv.scene.movable_objects:
        c = (np.array(p.getBasePositionAndOrientation(o.uid, physicsClientId=cenv.cid)[0]) - T[:3, 3]) @ T[:3, :3]
        u, v = np.round(c[:2] / c[2] * np.diag(K)[:2] + K[:2, 2] - 0.5).astype(int)
        if 0 <= u < SIZE and 0 <= v < SIZE and abs(s.depth[0, v, u] - c[2]) < 0.05:   # in view, not hidden
            assert mv.categories()[s.seg[0, v, u]] == o.name, o.name
            hits += 1
    assert hits >= 1
    assert {0, 1} <= set(np.unique(s.seg)) and len(np.unique(s.seg)) > 4


def test_calvin_sets_keep_their_cameras_and_tasks_held_out(cenv, tmp_path):
    """No drawn camera within 10 deg of CALVIN's evaluation views; make pretrain-data SUITES=calvin holds the
    learning check's CALVIN tasks out and writes its own folder; CALVIN beside LIBERO suites and an unknown
    held-out name are one-line errors."""
    from pipeline.learn_check import SUITE_DEFAULTS
    from pipeline.pretrain import HELD_OUT_CALVIN, PretrainDataConfig, data_dir, family, jobs_of, parse_held_out
    from sims.multiview import MIN_ANGLE_DEG, angular_distance, camera_angles, draw_views, reference_angles
    ref = reference_angles(cenv)
    assert set(ref) >= set(CALVIN_UNSEEN) and len(ref) >= 3
    views = draw_views(cenv, np.random.default_rng(0), 200, ref, tries=3000)
    nearest = min(max(angular_distance(camera_angles(cenv, v), r)) for v in views for r in ref.values())
    assert nearest >= MIN_ANGLE_DEG, nearest
    cenv.set_view("original")
    assert parse_held_out(HELD_OUT_CALVIN) == {"calvin": set(SUITE_DEFAULTS["calvin"]["tasks"].split(","))}
    cfg = PretrainDataConfig(suites="calvin", episodes=2)
    jobs = jobs_of(cfg)
    assert {j[2] for j in jobs} == set(TASKS) - {"open_drawer", "move_slider_left"} and len(jobs) == 2 * (len(TASKS) - 2)
    assert family(cfg) == "calvin" and data_dir(None, str(tmp_path), "calvin") == tmp_path / "pretrain" / "sets_calvin"
    with pytest.raises(ValueError, match="calvin sets go in a folder of their own"):
        jobs_of(PretrainDataConfig(suites="object,calvin"))
    with pytest.raises(ValueError, match="held-out task 'open_drawr' of suite 'calvin': unknown"):
        jobs_of(PretrainDataConfig(suites="calvin", held_out="calvin:open_drawr"))


def test_a_backbone_pretrained_on_calvin_sets_is_measured_on_held_out_calvin_scenes(tmp_path):
    """make pretrain-data SUITES=calvin (2 tasks, 1 episode) -> a few vggt-tiny steps -> make backbone-eval: the
    run's classes say CALVIN, so the held-out scenes are the CALVIN learning check's tasks (open_drawer,
    move_slider_left) at wide placements, in eval_sets_calvin/, every row finite; the probe's target is the
    task's fixture (the drawer's and the slider's link positions differ between the two tasks' scenes)."""
    import json

    from pipeline.backbone_eval import BackboneEvalConfig, run
    from pipeline.pretrain import PretrainDataConfig, make_data
    from policy.backbones.pretrain_run import PretrainSpec, Pretrainer, load_sets
    sets = make_data(PretrainDataConfig(suites="calvin", tasks=3, episodes=1, states=3, workers=1, progress=False,
                                        data=str(tmp_path / "sets")))
    run_dir = tmp_path / "backbones" / "tiny"
    Pretrainer(PretrainSpec(config="vggt-tiny", steps=4, batch=2, val_sets=0, log_every=2), load_sets(sets, 4),
               run_dir, progress=False).run()
    out = run(BackboneEvalConfig(backbone=str(run_dir), n=3, workers=1, data=str(sets), artifacts=str(tmp_path),
                                 progress=False))
    r = json.loads(out.read_text())
    for row in ("model", "random_init", "trivial"):
        assert all(np.isfinite(r[row][k]) for k in ("depth_absrel", "rot_err_deg", "seg_acc", "probe_err_cm")), row
    assert r["meta"]["family"] == "calvin" and r["meta"]["held_out"] == "calvin:open_drawer,move_slider_left"
    assert r["meta"]["scenes"] == 6 and set(r["model"]["depth_absrel_by_view"]) >= {"original", "unseen_left"}
    scenes = sorted((tmp_path / "pretrain" / "eval_sets_calvin" / "calvin").glob("*.npz"))
    assert [p.name.rsplit("_", 1)[0] for p in scenes] == ["move_slider_left"] * 3 + ["open_drawer"] * 3
    xy = np.stack([np.load(p)["xy"] for p in scenes])
    assert np.abs(xy[:3].mean(0) - xy[3:].mean(0)).max() > 0.05
