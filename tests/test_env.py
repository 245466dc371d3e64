"""The LIBERO wrapper: stepping, success, proprio, views, and their survival across resets."""
import numpy as np
import pytest


def test_reset_returns_upright_images_proprio_and_state(env):
    obs = env.reset(0)
    assert obs["agentview"].shape == (128, 128, 3) and obs["agentview"].dtype == np.uint8
    assert obs["wrist"].shape == (128, 128, 3)
    assert obs["proprio"].shape == (8,) and obs["proprio"].dtype == np.float32
    import robosuite.utils.transform_utils as T
    raw = env.raw_obs
    expected = np.concatenate([raw["robot0_eef_pos"], T.quat2axisangle(raw["robot0_eef_quat"]), raw["robot0_gripper_qpos"]])
    assert np.allclose(obs["proprio"], expected, atol=1e-6)
    # upright: the floor (bottom rows) is nearer and brighter than the far wall (top rows) in this scene
    img = obs["agentview"].astype(float)
    assert img[-20:].mean() > img[:10].mean()


def test_step_moves_the_end_effector_and_counts_steps(env):
    obs = env.reset(0)
    x0 = obs["proprio"][0]
    for _ in range(10):
        obs, success, done = env.step(np.array([1.0, 0, 0, 0, 0, 0, -1.0]))
    assert env.steps == 10 and not success and not done
    assert obs["proprio"][0] - x0 > 0.05  # +x action: the hand moved forward by several cm
    with pytest.raises(ValueError, match=r"action must have shape \(7,\)"):
        env.step(np.zeros(6))


def test_success_is_reported_when_the_goal_holds(env):
    env.reset(0)
    assert not env._env.check_success()   # LIBERO's own goal check
    sim = env.sim
    basket = env.raw_obs["basket_1_pos"]
    q = sim.data.get_joint_qpos("alphabet_soup_1_joint0").copy()
    q[:3] = basket + np.array([0, 0, 0.06])  # drop the soup into the basket
    sim.data.set_joint_qpos("alphabet_soup_1_joint0", q)
    sim.forward()
    for _ in range(10):
        _, success, done = env.step(np.zeros(7))
    assert success and done


def test_original_view_is_the_scene_default_camera_exactly(env):
    from sims.libero.env import LiberoEnv
    with LiberoEnv("object", 0, render=False) as fresh:  # the model as LIBERO builds it, untouched
        cid = fresh.sim.model.camera_name2id("agentview")
        pos, quat, fovy = (np.array(fresh.sim.model.cam_pos[cid]), np.array(fresh.sim.model.cam_quat[cid]),
                           float(fresh.sim.model.cam_fovy[cid]))
    env.set_view("unseen_left")
    env.set_view("original")
    cid = env.sim.model.camera_name2id("agentview")
    assert np.array_equal(env.sim.model.cam_pos[cid], pos)
    assert np.array_equal(env.sim.model.cam_quat[cid], quat)
    assert env.sim.model.cam_fovy[cid] == fovy == 45.0


def test_unseen_view_changes_agentview_not_wrist(env):
    state = env.reset(0)["state"]
    before = env.render_state(state)
    env.set_view("unseen_left")
    after = env.render_state(state)
    assert np.abs(before["agentview"].astype(int) - after["agentview"]).mean() > 10
    assert np.array_equal(before["wrist"], after["wrist"])
    cam = env.camera()
    assert np.linalg.norm(cam.pos - env._camera_default.pos) > 0.3
    # the moved camera still looks at the pivot
    assert np.allclose(cam.project(env._camera_default.pivot[None]), [[64, 64]], atol=1e-6)


def test_view_survives_reset(env):
    env.set_view("unseen_high")
    expected = env.camera().pos.copy()
    obs = env.reset(2)  # hard reset: LIBERO rebuilds the MuJoCo model
    assert np.allclose(env.camera().pos, expected, atol=1e-9)
    env.set_view("original")
    obs_orig = env.render_state(obs["state"])
    assert np.abs(obs["agentview"].astype(int) - obs_orig["agentview"]).mean() > 10


def test_fovy_and_parametric_views(env):
    env.reset(0)
    env.set_view("fovy=60")
    assert env.camera().fovy == 60.0
    assert np.array_equal(env.camera().pos, env._camera_default.pos)
    with pytest.raises(ValueError, match="out of range"):
        env.reset(50)


def test_two_envs_in_one_process_each_render_their_own_scene(env):
    from sims.libero.env import LiberoEnv
    state = env.reset(0)["state"]
    before = env.render_camera(state)
    other = LiberoEnv("object", 1, image_size=128)
    other_img = other.reset(0)["agentview"]
    assert np.abs(other_img.astype(int) - before).mean() > 1  # another task: other objects
    assert np.array_equal(env.render_camera(state), before)
    other.reset(1)  # a hard reset frees and rebuilds the other env's GL context
    assert np.array_equal(env.render_camera(state), before)
    other.close()  # freeing another GL context must not disturb this one
    assert np.array_equal(env.render_camera(state), before)


def test_soft_reset_forgets_the_previous_episodes_grip(monkeypatch):
    """robosuite's gripper integrates its command and a soft reset keeps it; the pool workers' envs
    (hard_reset=False) would start every episode with the grip the previous one ended in."""
    from sims.libero.env import LiberoEnv
    close = np.array([0, 0, 0, 0, 0, 0, 1.0])

    def reset_after_a_closed_grip(env):
        for _ in range(15):
            env.step(close)
        grip = np.array(env._env.env.robots[0].gripper.current_action)
        return grip, env.reset(0)["state"]

    with LiberoEnv("object", 0, render=False, hard_reset=False) as env:
        fresh = env.reset(0)["state"]
        grip, again = reset_after_a_closed_grip(env)
        assert np.abs(grip).max() == 1.0                        # the command the episode ended with
        assert np.array_equal(again, fresh)                     # forgotten: the same start, bit for bit
        monkeypatch.setattr(LiberoEnv, "_forget_gripper_command", lambda self: None)
        _, kept = reset_after_a_closed_grip(env)                # robosuite's own soft reset
        assert np.abs(kept - fresh).max() > 1e-4


def test_a_neighbour_dropped_without_close_leaves_this_envs_frames_unchanged(env):
    """An env keeps its render context across hard resets; a second env in the process, garbage-collected
    without close() while the first one's GL context is current, must free its own GL objects, not the first
    one's (robosuite's destructor alone freed them in the current context: frames 130 grey levels off)."""
    import gc

    from sims.libero.env import LiberoEnv
    before = env.reset(0)["agentview"]
    other = LiberoEnv("object", 1, image_size=32)
    other.reset(0)
    env._render("agentview")                  # this env's context current, the neighbour's alive
    del other
    gc.collect()
    after = env.reset(0)["agentview"]
    assert np.array_equal(before, after)


def test_a_hard_reset_from_the_cached_compile_gives_robosuites_episode_bit_for_bit(env, monkeypatch):
    """A hard reset copies the model compiled from the scene's XML (sims/libero/env.py compiled_model) instead of
    compiling it again, and keeps its render context: the episode (images of both cameras, states) equals the one
    robosuite's own compile and a new render context give."""
    import sims.libero.env as libero_env
    rng = np.random.default_rng(4)
    actions = rng.uniform(-1, 1, (6, 7))

    def episode():
        obs = env.reset(2)
        out = [obs["agentview"], obs["wrist"], obs["state"]]
        for a in actions:
            obs, _, _ = env.step(a)
            out += [obs["agentview"], obs["wrist"], obs["state"]]
        return out

    env.set_view("unseen_left")           # the copy's camera is moved too
    episode()                             # the scene's XML compiled and kept (if no earlier reset did)
    kept = list(libero_env._COMPILED.values())
    context, sim = env.sim._render_context_offscreen, env.sim
    cached = episode()
    assert list(libero_env._COMPILED.values()) == kept and len(kept) >= 1   # compiled by no one: the kept model
    assert env.sim is not sim and env.sim._render_context_offscreen is context   # a new sim, the kept context
    assert context.model is env.sim.model and context.data is env.sim.data
    inner = env._env.env
    monkeypatch.delattr(inner, "_initialize_sim")               # robosuite's MujocoEnv._initialize_sim
    monkeypatch.setattr(libero_env, "compiled_model", lambda xml: pytest.fail("the cache was used"))
    compiled = episode()
    assert env.sim._render_context_offscreen is not context                # robosuite's own: a new context
    assert len(cached) == len(compiled) == 21
    for i, (a, b) in enumerate(zip(cached, compiled)):
        assert a.dtype == b.dtype and np.array_equal(a, b), i
    assert np.abs(cached[0].astype(int) - cached[-3]).mean() > 0.5      # the episode moved the arm: a real comparison
