"""Scripted expert and the demos stage: real demos of a LIBERO-Object task, the official layout key by
key, LIBERO's own reader, resumability, and the error for a task the expert cannot solve."""
import json

import h5py
import numpy as np
import pytest

from sims.libero.bddl_goals import Goal, Scene, order_goals, parse_goals

TASK = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"   # LIBERO-Object task 0


def test_goal_predicates_parsed_and_ordered(object_env):
    scene = Scene(object_env)
    assert scene.goals == [Goal("in", ("alphabet_soup_1", "basket_1_contain_region"))]
    goals = parse_goals({"goal_state": [["close", "microwave_1"], ["in", "mug_1", "microwave_1_heating_region"],
                                        ["turnon", "flat_stove_1"], ["open", "cabinet_1_top_region"]]})
    assert [g.predicate for g in order_goals(goals)] == ["open", "in", "close", "turnon"]


def test_object_geometry_from_collision_geoms(object_env):
    object_env.reset(0)
    scene = Scene(object_env)
    can, basket = scene.shape("alphabet_soup_1"), scene.shape("basket_1")
    assert abs(can.lo[2]) < 0.003 and 0.07 < can.hi[2] < 0.08          # resting on the floor, 7.6 cm tall
    assert np.allclose(can.center[:2], scene.pos("alphabet_soup_1")[:2], atol=0.005)
    assert 0.13 < basket.hi[2] < 0.15
    region = scene.region("basket_1_contain_region")
    assert region.parent == "basket_1" and np.allclose(region.center[:2], scene.pos("basket_1")[:2], atol=0.002)
    floor = scene.surface_z(scene.pos("alphabet_soup_1")[:2] + [0.1, 0.0], 1.0)
    assert floor is not None and abs(floor) < 0.002


def test_expert_solves_object_task_without_rendering(object_env):
    from sims.libero.env import LiberoEnv
    from sims.libero.expert import run_episode
    with LiberoEnv("object", 0, render=False, hard_reset=False) as env:
        ok, steps, demo, reason = run_episode(env, 1, record=False)
        assert ok and reason is None and demo is None
        assert 60 < steps < 200
        assert env._env.check_success()   # LIBERO's own goal check agrees


def test_noisy_demos_execute_the_noise_and_record_the_expert_label(env, monkeypatch):
    """DART: the executed action carries the noise, the recorded label is the expert's own action."""
    from sims.libero.expert import run_episode
    executed = []
    step = env.step
    monkeypatch.setattr(env, "step", lambda a: (executed.append(np.array(a)), step(a))[1])
    ok, steps, demo, reason = run_episode(env, 2, noise=0.1, rng=np.random.default_rng(3), record=True)
    assert ok, reason
    executed = np.stack(executed)
    assert executed.shape == demo.actions.shape
    diff = executed - demo.actions
    assert np.all(diff[:, 6] == 0)                                   # the gripper is not perturbed
    free = np.abs(demo.actions[:, :6]) < 0.7                         # away from the clip at +-1
    assert 0.07 < diff[:, :6][free].std() < 0.13                     # the noise (std 0.1) was executed...
    assert np.abs(demo.actions).max() <= 1.0                         # ...and the labels are the expert's


def _demos(tmp_path, n, workers=2, **kw):
    from pipeline.demos import main
    main(["--suite", "object", "--tasks", "0", "--n", str(n), "--workers", str(workers),
          "--data", str(tmp_path / "demos"), *sum(([f"--{k.replace('_', '-')}", str(v)] for k, v in kw.items()), [])])
    return tmp_path / "demos" / f"{TASK}_demo.hdf5"


@pytest.fixture(scope="module")
def two_demos(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("expert")
    return _demos(tmp, 2), tmp


def test_demos_stage_writes_official_layout(two_demos, capsys):
    path, _ = two_demos
    with h5py.File(path) as f:
        data = f["data"]
        assert data.attrs["num_demos"] == 2 and sorted(data.keys()) == ["demo_0", "demo_1"]
        assert json.loads(data.attrs["problem_info"])["language_instruction"] == \
            "pick up the alphabet soup and place it in the basket"
        assert data.attrs["macros_image_convention"] == "opengl"
        assert json.loads(data.attrs["env_args"])["env_kwargs"]["controller"] == "OSC_POSE"
        total = 0
        for i, key in enumerate(("demo_0", "demo_1")):
            g = data[key]
            T = g["actions"].shape[0]
            total += T
            assert 60 < T < 280 and g.attrs["num_samples"] == T
            assert g.attrs["expert_try"] == i and g.attrs["expert_init_state"] == i   # init states cycled
            assert sorted(g.keys()) == ["actions", "dones", "obs", "rewards", "robot_states", "states"]
            assert {k: g["obs"][k].shape for k in g["obs"]} == {
                "agentview_rgb": (T, 128, 128, 3), "eye_in_hand_rgb": (T, 128, 128, 3), "ee_ori": (T, 3),
                "ee_pos": (T, 3), "ee_states": (T, 6), "gripper_states": (T, 2), "joint_states": (T, 7)}
            assert g["obs/agentview_rgb"].dtype == np.uint8
            assert g["states"].shape == (T, 110) and g["robot_states"].shape == (T, 9)
            assert g["dones"][-1] == 1 and g["dones"][()].sum() == 1 and g["rewards"][-1] == 1
            a = g["actions"][()]
            assert a.shape == (T, 7) and a.min() >= -1.0 and a.max() <= 1.0
            assert set(np.unique(a[:, 6])) <= {-1.0, 1.0} and (a[:, 6] == 1.0).sum() > 5   # it grasped
            assert np.allclose(g.attrs["init_state"], g["states"][0])
            assert g.attrs["model_file"].startswith("<mujoco")
        assert data.attrs["total"] == total
    from libero.libero.utils.dataset_utils import get_dataset_info
    get_dataset_info(str(path), verbose=False)
    out = capsys.readouterr().out
    assert f"total transitions: {total}" in out and "total trajectories: 2" in out


def test_replaying_recorded_actions_reaches_the_goal_at_the_last_step(two_demos):
    from formats.demos import DemoFile
    from sims.libero.env import LiberoEnv
    path, _ = two_demos
    with DemoFile(path) as f:
        d = f.demo(1, images=False)
    with LiberoEnv("object", 0, render=False, hard_reset=False) as env:
        obs = env.reset(1)
        assert np.allclose(obs["state"], d.states[0], atol=1e-6)
        hits = []
        for t, a in enumerate(d.actions):
            obs, success, _ = env.step(a)
            hits.append(success)
    assert hits[-1] and not any(hits[:-1])    # demos end at the first successful step
    assert np.abs(obs["state"] - d.states[-1]).max() < 0.05


def test_demos_stage_is_resumable(two_demos):
    path, tmp = two_demos
    with h5py.File(path) as f:
        before = {k: {n: f[f"data/{k}/{n}"][()] for n in ("actions", "states", "obs/agentview_rgb")}
                  for k in ("demo_0", "demo_1")}
    mtime = path.stat().st_mtime_ns
    # one worker, in this process (tests/conftest.py): resuming does not depend on the worker count, and the
    # two-worker pool wrote the demos being resumed (two_demos)
    _demos(tmp, 2, workers=1)                        # complete: skipped, untouched
    assert path.stat().st_mtime_ns == mtime
    _demos(tmp, 3, workers=1)
    with h5py.File(path) as f:
        assert f["data"].attrs["num_demos"] == 3 and sorted(f["data"].keys()) == ["demo_0", "demo_1", "demo_2"]
        for k, arrays in before.items():
            for n, arr in arrays.items():
                assert np.array_equal(f[f"data/{k}/{n}"][()], arr), (k, n)
        assert f["data/demo_2"].attrs["expert_try"] == 2
    ledger = [json.loads(line) for line in (path.parent / ".parts" / TASK / "ledger.jsonl").read_text().splitlines()]
    assert sorted(r["try"] for r in ledger)[:3] == [0, 1, 2] and all(r["success"] for r in ledger[:3])
    assert not list((path.parent / ".parts" / TASK).glob("try_0000[0-2].hdf5"))   # used parts removed


def _failed(job: dict, reason: str) -> dict:
    """What `pipeline.demos.attempt` returns for a try the expert did not solve."""
    return {"try": job["try"], "init_state": job["init_state"], "success": False, "steps": 9, "reason": reason,
            "seconds": 0.0, "episode_seconds": 0.0, "placement": job["placement"]}


def _hopeless_run(tmp_path, n: int, max_tries=None):
    """The demos stage's bookkeeping (TaskRun, finish_try) fed failed tries, one at a time as one worker
    would: returns (the task run, the tries it asked for)."""
    from pipeline.demos import DemosConfig, TaskRun, finish_try, resolved
    from formats.demos import demo_path
    from sims.suites import get_task
    cfg = resolved(DemosConfig(suite="object", tasks="0", n=n, max_tries=max_tries, workers=1))
    run = TaskRun(get_task("object", 0), demo_path(tmp_path / "demos", TASK), cfg)
    tries = []
    while run.needs_more():
        job = run.next_job()
        tries.append(job["try"])
        finish_try(run, _failed(job, "timeout after 280 steps in phase (in alphabet_soup_1 basket_1_contain_region)"), n)
    return run, tries


def test_unsolvable_task_names_task_and_failed_tries(tmp_path):
    run, tries = _hopeless_run(tmp_path, 2, max_tries=4)
    assert tries == [0, 1, 2, 3] and not run.complete
    msg = run.error
    assert "\n" not in msg and TASK in msg and "failed all 4 tries" in msg and "last failure: timeout" in msg
    assert not (tmp_path / "demos" / f"{TASK}_demo.hdf5").exists()
    ledger = tmp_path / "demos" / ".parts" / TASK / "ledger.jsonl"
    assert [json.loads(x)["try"] for x in ledger.read_text().splitlines()] == [0, 1, 2, 3]


def test_unsolvable_task_gives_up_after_ten_tries_and_cli_exits_2(tmp_path, capsys):
    import pipeline.__main__ as cli
    import pipeline.demos as demos
    assert demos.GIVE_UP_AFTER == 10
    run, tries = _hopeless_run(tmp_path, 5)                      # max tries 3 * 5 = 15: gives up after 10
    assert tries == list(range(10)) and "failed all 10 tries" in run.error
    # the stage on the same folder: the ledger's ten failures are kept, no try is rerun, exit 2
    rc = cli.main(["demos", "--suite", "object", "--tasks", "0", "--n", "5", "--workers", "1",
                   "--data", str(tmp_path / "demos")])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert rc == 2 and err.startswith(f"error: task '{TASK}'") and "after 10 tries" in err, err
    ledger = tmp_path / "demos" / ".parts" / TASK / "ledger.jsonl"
    assert len(ledger.read_text().splitlines()) == 10


def test_a_task_that_gives_up_after_some_successes_keeps_them_and_a_rerun_resumes(tmp_path, recorded_demo):
    """Task 0 succeeds on tries 0 and 2 only and runs out of tries (n=3, 5 tries): a one-line error, its
    ledger and successful parts kept, no task file; task 1, in the same folder, gets its file. A rerun
    with more tries keeps tries 0-4, asks only for try 5, and writes the file from tries 0, 2 and 5."""
    import copy

    from pipeline.demos import DemosConfig, TaskRun, finish_try, resolved
    from formats.demos import DemoFile, DemoWriter, demo_path
    from sims.suites import get_task
    out = tmp_path / "demos"

    def success(run, job):   # what attempt() leaves behind for a solved try: a part file, a ledger row
        demo = copy.copy(recorded_demo)
        demo.extra_attrs = {"expert_try": job["try"], "expert_seed": 0, "expert_noise": 0.0,
                            "expert_placement": "fixed", "expert_init_state": job["init_state"]}
        with DemoWriter(job["part"], run.task, image_size=128) as w:
            w.add(demo)
        return {**_failed(job, ""), "success": True, "reason": None, "steps": len(demo)}

    def drive(run, n, solved):
        asked = []
        while run.needs_more():
            job = run.next_job()
            asked.append(job["try"])
            finish_try(run, success(run, job) if job["try"] in solved else _failed(job, "timeout after 280 steps"), n)
        return asked

    task0, task1 = get_task("object", 0), get_task("object", 1)
    run0 = TaskRun(task0, demo_path(out, task0.name), resolved(DemosConfig(suite="object", n=3, max_tries=5)))
    run1 = TaskRun(task1, demo_path(out, task1.name), resolved(DemosConfig(suite="object", n=1)))
    assert drive(run0, 3, {0, 2}) == [0, 1, 2, 3, 4] and drive(run1, 1, {0}) == [0]
    assert run0.error == (f"task '{TASK}': the expert failed 3 of 5 tries (2 demos, 3 needed; --max-tries 5); "
                          f"last failure: timeout after 280 steps")
    parts = out / ".parts" / TASK
    assert sorted(p.name for p in parts.glob("try_*.hdf5")) == ["try_00000.hdf5", "try_00002.hdf5"]
    assert len((parts / "ledger.jsonl").read_text().splitlines()) == 5
    assert not demo_path(out, task0.name).exists() and run1.complete
    with DemoFile(demo_path(out, task1.name)) as f:
        assert len(f) == 1
    rerun = TaskRun(task0, demo_path(out, task0.name), resolved(DemosConfig(suite="object", n=3, max_tries=8)))
    assert (rerun.successes, rerun.failures) == (2, 3)
    assert drive(rerun, 3, {5}) == [5] and rerun.complete and rerun.error is None
    with DemoFile(demo_path(out, task0.name)) as f:
        assert [f.attrs(k)["expert_try"] for k in f.keys] == [0, 2, 5]
    assert not list(parts.glob("try_*.hdf5"))                    # the used parts are removed
    # a complete 128 px file is not "complete" for a run at another size: refused in one line, file kept
    with pytest.raises(ValueError, match=r"rendered at 128 px, this run asks for 182 px; write them to another folder"):
        TaskRun(task1, demo_path(out, task1.name), resolved(DemosConfig(suite="object", n=1, image_size=182)))
    assert TaskRun(task1, demo_path(out, task1.name), resolved(DemosConfig(suite="object", n=1))).complete


# ---- expert geometry without a simulator (stub env / scene) ------------------------------------
class _StubEnv:
    steps = 0
    raw_obs = {"robot0_eef_quat": np.array([1.0, 0.0, 0.0, 0.0]),   # xyzw: hand pointing down, yaw 0
               "robot0_eef_pos": np.array([0.0, 0.0, 1.1])}


def _stub_expert():
    from sims.libero.expert import Expert
    ex = Expert.__new__(Expert)
    ex.env, ex.log = _StubEnv(), []
    return ex


def test_drawer_push_rotation_leans_the_hand_toward_the_push():
    from sims.libero.expert.motion import PUSH_LEAN
    ex = _stub_expert()
    m = np.array([1.0, 0.0])
    R = ex._lean_rot(m, PUSH_LEAN)
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(R[:, 2], [np.sin(PUSH_LEAN), 0.0, -np.cos(PUSH_LEAN)])   # tips forward and down
    assert abs(R[2, 1]) < 1e-9 and abs(R[:2, 1] @ m) < 1e-9                       # fingers side by side
    assert R[:, 1] @ ex.eef_rot[:, 1] > 0                                          # least wrist turn


def test_across_grasp_turns_away_from_a_neighbour_that_blocks_the_hand():
    """A round can whose default yaw puts the open hand on a neighbour is taken at a clear yaw; with
    every yaw blocked the grasp is raised instead (never below the support)."""
    from sims.libero.bddl_goals import Shape
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = np.c_[0.03 * np.cos(ang), 0.03 * np.sin(ang)]
    pts = np.r_[np.c_[ring, np.full(16, 0.90)], np.c_[ring, np.full(16, 1.00)]]

    class Sc:
        def shape(self, name):
            return Shape(pts, pts.min(0), pts.max(0))

    ex = _stub_expert()
    ex.scene = Sc()
    ex._hand_collision = lambda p, yaw, obj: 0.03 if abs(yaw) < 0.1 else 0.0
    g = ex._grasp_for("can")
    assert g.kind == "across" and abs(g.yaw) >= 0.2
    z_free = g.pos[2]
    ex._hand_collision = lambda p, yaw, obj: 0.03 if p[2] < z_free + 0.02 else 0.0
    g2 = ex._grasp_for("can")
    assert g2.pos[2] > z_free and g2.pos[2] <= pts[:, 2].max() - 0.012 + 1e-9


def test_push_goes_inside_a_dish_and_behind_a_flat_box():
    """A dish (floor below its rim: a plate) is pushed from inside, so the hand needs no room beside
    it; an object without a rim is pushed from behind. A push that never gets there gives up."""
    from sims.libero.bddl_goals import Goal, Shape
    from sims.libero.expert import ExpertFailure
    pts = np.array([[x, y, z] for x in (-0.07, 0.07) for y in (-0.07, 0.07) for z in (0.90, 0.92)])
    chosen = []

    class Sc:
        floor = 0.908

        def holds(self, goal):
            return False

        def shape(self, name):
            return Shape(pts, pts.min(0), pts.max(0))

        def pos(self, name):
            return np.array([0.0, 0.0, 0.90])

        def surface_z(self, xy, z_from, exclude=(), depth=1.0, up=False):
            return self.floor

    ex = _stub_expert()
    ex.scene, ex.max_retries = Sc(), 0
    ex._push_inside = lambda goal, s, floor: iter(chosen.append(("inside", floor)) or ())
    ex._push_behind = lambda goal, s: iter(chosen.append(("behind",)) or ())
    ex.move = lambda *a, **k: iter(())
    goal = Goal("on", ("plate_1", "front_region"))
    with pytest.raises(ExpertFailure, match="not reached after 1 pushes"):
        list(ex._push(goal))
    ex.scene.floor = 0.92          # the ray meets the top: no rim to push from inside
    with pytest.raises(ExpertFailure):
        list(ex._push(goal))
    assert chosen == [("inside", 0.908), ("behind",)]


def test_object_under_the_opening_drawer_is_pushed_out_first():
    """A bowl that the pulled-out drawer would overhang is pushed out of the drawer's swept footprint
    (grown by the palm's reach) through its nearest side before the drawer is opened; one clear of
    it, or standing higher than the drawer's bottom, is left alone."""
    from sims.libero.bddl_goals import Joint, Shape
    drawer = np.array([[x, y, z] for x in (-0.07, 0.15) for y in (-0.33, -0.13) for z in (1.05, 1.12)])
    bowl_at = {"bowl_1": np.array([-0.08, 0.01, 0.90])}

    class Sc:
        def joints(self, name):
            return [Joint("top_level", "slide", 0.0, 7, np.zeros(3), np.array([0.0, -1.0, 0.0]), (-0.16, 0.01))]

        def articulation_range(self, goal):
            return (-0.16, -0.14)

        def holds(self, goal):
            return False

        def is_region(self, name):
            return name.endswith("_region")

        def region(self, name):
            return type("R", (), {"parent": "cabinet_1"})()

        def is_fixture(self, name):
            return False

        def body_shape(self, name, body):
            return Shape(drawer, drawer.min(0), drawer.max(0))

        def shape(self, name):
            c = bowl_at[name]
            pts = np.array([[c[0] + dx, c[1] + dy, c[2] + dz] for dx in (-0.053, 0.053) for dy in (-0.053, 0.053)
                            for dz in (0.0, 0.05)])
            return Shape(pts, pts.min(0), pts.max(0))

        def pos(self, name):
            return bowl_at[name]

    ex = _stub_expert()
    ex.scene = Sc()
    pushed = []
    ex._push_behind = lambda goal, s, tgt=None: iter(pushed.append((goal.subject, tgt)) or ())
    opener = Goal("open", ("cabinet_1_top_region",))
    ex.goals = [opener, Goal("in", ("bowl_1", "cabinet_1_top_region"))]
    list(ex._clear_under_drawer(opener))
    # open, the drawer spans x >= -0.07, y <= 0.03: the bowl goes out in -x, beyond the palm's reach
    (name, tgt), = pushed
    assert name == "bowl_1" and np.isclose(tgt[1], 0.01) and tgt[0] < -0.07 - (0.10 - 0.053)
    pushed.clear()
    bowl_at["bowl_1"] = np.array([-0.25, 0.01, 0.90])        # already clear
    list(ex._clear_under_drawer(opener))
    bowl_at["bowl_1"] = np.array([-0.08, 0.01, 1.03])        # its top above the drawer's bottom
    list(ex._clear_under_drawer(opener))
    assert pushed == []


@pytest.mark.parametrize("task, subject, region, free", [
    (1, "akita_black_bowl_1", "flat_stove_1_cook_region", True),     # LIBERO-Goal: bowl on the stove
    (9, "wine_bottle_1", "wine_rack_1_top_region", False),           # LIBERO-Goal: bottle on the rack
])
def test_placing_on_a_fixture_region_aims_at_its_top_and_centre(task, subject, region, free):
    """The stove's burner plate stands 2 cm over its cook region: found as the floor, the region is
    open and the pot goes to its centre (the floor under it made every spot read as covered, and the
    'least covered' corner let the moka pot topple, Long task 2 at 30/50). The wine rack's bars cover
    every spot of its cradle: the fallback is the region's centre, not a spot 1 cm off it."""
    from sims.libero.env import LiberoEnv
    from sims.libero.expert import Expert, reset_env
    env = LiberoEnv("goal", task, render=False)
    try:
        reset_env(env, 0, 1)
        ex = Expert(env)
        ex.reset()
        goal = Goal("on", (subject, region))
        reg = ex.scene.region(region)
        top = reg.center[2] + reg.half_extent_world()[2]
        floor = ex._region_floor(goal)
        xy = ex._target_xy(goal)
        assert ex.spot_free is free
        if free:
            assert top + 0.01 < floor < top + ex.ON_REGION_REACH     # the burner plate, not the base under it
            assert np.linalg.norm(xy - reg.center[:2]) < 0.02
        else:
            assert np.allclose(xy, reg.center[:2])
    finally:
        env.close()


def test_mug_goes_into_the_microwave_by_its_handle_and_the_door_is_pushed_shut(object_env):
    """LIBERO-Long task 9: the cavity (floor 0.944, roof 1.088) opens toward -y, the roof's edge 10 cm
    out from the region's centre; a basket open from above is not roofed. The whole task from init
    state 0: the mug inside and the door shut (it was 0/50 before the sideways insertion and the swing)."""
    from sims.libero.env import LiberoEnv
    from sims.libero.expert import Expert, reset_env, run_episode
    basket = Expert(object_env)
    basket.reset()
    assert basket._roofed_opening(basket.scene.goals[0]) is None
    env = LiberoEnv("long", 9, render=False)
    try:
        reset_env(env, 0, 1)
        ex = Expert(env)
        ex.reset()
        floor, roof, n, edge = ex._roofed_opening(Goal("in", ("white_yellow_mug_1", "microwave_1_heating_region")))
        assert abs(floor - 0.944) < 0.005 and abs(roof - 1.088) < 0.005
        assert np.allclose(n, [0.0, -1.0], atol=1e-6) and 0.08 < edge < 0.12
        ok, steps, _, reason = run_episode(env, 0, record=False)
        assert ok, reason
        assert env._env.check_success() and steps < 400
    finally:
        env.close()


def _expert_episode(suite: str, task: int, init: int):
    """The expert from init state `init` as coverage runs it (reset seed drawn from the init state's
    rng): (success, the expert with its log)."""
    from sims.libero.env import LiberoEnv
    from sims.libero.expert import Expert, reset_env
    env = LiberoEnv(suite, task, render=False)
    try:
        obs = reset_env(env, init, int(np.random.default_rng(init).integers(2**31 - 1)))
        ex = Expert(env)
        ex.reset()
        ok = False
        for _ in range(env.max_steps):
            obs, ok, _ = env.step(ex.act(obs))
            if ok or ex.failure:
                break
        return ok, ex
    finally:
        env.close()


def test_a_carry_out_of_reach_sets_the_object_back_and_regrasps_from_another_side():
    """LIBERO-Long task 4, init state 5: held by its -180 deg rim, the yellow-and-white mug stalls 43 mm
    short of plate 2 at the table's edge (released there it toppled off the plate's edge: the task
    failed). It is set back where it was picked, regrasped from another side, and placed."""
    ok, ex = _expert_episode("long", 4, 5)
    assert ok, ex.failure
    notes = [m for _, m in ex.log if "carry stalled" in m]
    sides = [m for _, m in ex.log if m.startswith("rim grasp white_yellow_mug_1")]
    assert len(notes) == 1 and "avoids side -180 deg" in notes[0]
    assert "side -180 deg" in sides[0] and "side -180 deg" not in sides[-1]


def test_an_object_already_in_the_basket_is_not_a_roof_over_it():
    """LIBERO-Long task 0 (two cans into one basket): once the alphabet soup is in, a ray up from the
    basket's centre hits it; only the region owner's geometry makes a roof, so the tomato sauce goes
    in from above (read as a 7.3 cm cavity, the second can was refused and the task failed)."""
    ok, ex = _expert_episode("long", 0, 0)
    assert ok, ex.failure
    assert not [m for _, m in ex.log if "roofed" in m]
