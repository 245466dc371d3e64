"""The oracle backbone (policy/backbones/oracle.py) and the geometry it reads (sims/geometry.py): the
ground-truth conventions, what its tokens say about the scene, stored == live, that a policy learns
from them, and its one-line refusals."""
from __future__ import annotations

import contextlib
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np
import pytest

from conftest import train_config, train_run

SIZE = 126


@pytest.fixture()
def env(env):
    """The session's LIBERO-Object environment (conftest.py) reset to init state 0: these tests read the scene's
    current state, which earlier tests in the same process leave wherever they ended (under `make test`'s two
    workers, a different set each run): after test_expert's noisy demo (the can in the basket) the ray test
    and the moved-can test failed."""
    env.reset(0)
    return env


def body_qpos(env, body: str) -> int:
    """Index in the flat state [time, qpos, qvel] of the x position of `body`'s free joint."""
    m = env.sim.model._model
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
    return 1 + int(m.jnt_qposadr[m.body_jntadr[b]])


def role_centroid(tokens: np.ndarray, view: int, role: str) -> np.ndarray:
    """The mean world point (dm) of a role's pixels in one view, from the pooled token channels
    (sum of frac x mean point over patches / sum of fractions): what a pooled projector can read."""
    from policy.backbones.oracle import CHANNELS
    t = tokens[view, 0]
    frac = t[:, CHANNELS.index(f"frac_{role}")]
    xyz = t[:, [CHANNELS.index(f"{role}_{a}") for a in "xyz"]]
    return xyz.sum(0) / frac.sum()


def test_lifted_pixels_land_on_the_surface_mujoco_reports(env):
    """Depth (GL buffer -> metres) + intrinsics + extrinsics, both cameras: each lifted pixel (a grid off
    depth edges) lies on the point mj_ray hits through that pixel's centre (an independent distance),
    within 1 cm, median within 1 mm (measured: 0.1 mm)."""
    geoms = env.render_geometry(env.sim_state(), SIZE)
    m, d = env.sim.model._model, env.sim.data._data
    for g in geoms:
        P = g.world_points()
        T, K = g.camera.world_from_camera, g.camera.K
        errors = []
        smooth = [(v, u) for v in range(8, SIZE - 8, 11) for u in range(8, SIZE - 8, 11)   # off depth edges
                  if abs(g.depth[v, u - 1] + g.depth[v, u + 1] - 2 * g.depth[v, u]) < 0.001
                  and abs(g.depth[v - 1, u] + g.depth[v + 1, u] - 2 * g.depth[v, u]) < 0.001]
        assert len(smooth) > 40, len(smooth)
        for v, u in smooth:
            ray = T[:3, :3] @ np.array([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], 1.0])
            ray /= np.linalg.norm(ray)
            dist = mujoco.mj_ray(m, d, T[:3, 3], ray, None, 1, -1, np.zeros(1, dtype=np.int32))
            assert dist > 0, (g.camera.name, v, u)
            errors.append(np.linalg.norm(T[:3, 3] + dist * ray - P[v, u]))
        assert max(errors) < 0.01 and np.median(errors) < 0.001, (g.camera.name, max(errors), np.median(errors))
        assert 0 < g.depth.min() and g.depth.max() <= 8.0


def test_roles_name_the_task_objects(env):
    """LIBERO-Object task 0: the target is the alphabet soup, the container the basket; the robot and
    five other objects are in view; the segmentation of a moved target moves with it."""
    from sims.geometry import ROLE_CODE
    agent, wrist = env.render_geometry(env.sim_state(), SIZE)
    counts = np.bincount(agent.roles.ravel(), minlength=5)
    assert all(counts[ROLE_CODE[r]] > 20 for r in ("robot", "target", "container", "other")), counts
    # the target's pixels project back onto the soup can's body position (within its 5 cm size)
    m, d = env.sim.model._model, env.sim.data._data
    can = d.xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "alphabet_soup_1_main")]
    points = agent.world_points()[agent.roles == ROLE_CODE["target"]]
    assert np.linalg.norm(points.mean(0)[:2] - can[:2]) < 0.05


def test_moving_an_object_moves_its_oracle_points_by_the_same_amount(env):
    """Shift the target 3 cm in x and -2 cm in y: the target centroid read from the pooled token channels
    moves by (0.3, -0.2, 0) dm within 3 mm; the basket's stays within 1 mm."""
    from policy.backbones.oracle import oracle_tokens
    state = env.sim_state().copy()
    before = oracle_tokens(env.render_geometry(state, SIZE))
    moved = state.copy()
    i = body_qpos(env, "alphabet_soup_1_main")
    moved[i:i + 2] += (0.03, -0.02)
    after = oracle_tokens(env.render_geometry(moved, SIZE))
    shift = role_centroid(after, 0, "target") - role_centroid(before, 0, "target")
    np.testing.assert_allclose(shift, [0.3, -0.2, 0.0], atol=0.03)
    basket = role_centroid(after, 0, "container") - role_centroid(before, 0, "container")
    assert np.abs(basket).max() < 0.01, basket
    # version 2: the average pool of the view channels IS the centroid (what a linear read-out of the
    # projector's pooled vector can use); it moves with the can and agrees with the ratio above
    from policy.backbones.oracle import CHANNELS
    view = [CHANNELS.index(f"view_target_{a}") for a in "xyz"]
    pooled = after[0, 0].mean(0)[view] - before[0, 0].mean(0)[view]
    np.testing.assert_allclose(pooled, [0.3, -0.2, 0.0], atol=0.03)
    np.testing.assert_allclose(after[0, 0].mean(0)[view], role_centroid(after, 0, "target"), atol=0.02)
    # version 3: the target's offset from the hand, in both views (the wrist camera sees the can too?
    # where it does not, the channels are 0); the hand is the proprio's end-effector position
    hand = [CHANNELS.index(f"hand_target_{a}") for a in "xyz"]
    fine = [CHANNELS.index(f"fine_target_{a}") for a in "xyz"]
    eef = env.render_geometry(moved, SIZE)[0].hand
    np.testing.assert_allclose(after[0, 0, 0, hand], after[0, 0, 0, view] - eef / 0.1, atol=1e-5)
    np.testing.assert_allclose(after[0, 0, 0, hand] - before[0, 0, 0, hand], [0.3, -0.2, 0.0], atol=0.03)
    np.testing.assert_allclose(after[0, 0, 0, fine], np.tanh(after[0, 0, 0, hand] / 0.1), atol=1e-6)
    env.render_geometry(state, SIZE)


def test_moving_the_hand_moves_the_oracles_hand_offsets_by_the_same_amount(env):
    """The offset channels are the centroid minus the grasp point: a hand 2 cm further in y (a new Geometry
    of the same render) lowers every view's target offset by 0.2 dm exactly and leaves the rest unchanged;
    the fine channel is tanh(offset / 1 cm): it resolves millimetres where the hand is near the target."""
    from dataclasses import replace as dc_replace

    from policy.backbones.oracle import CHANNELS, FINE_SCALE_M, oracle_tokens
    views = env.render_geometry(env.sim_state(), SIZE)
    np.testing.assert_allclose(views[0].hand, views[1].hand)
    np.testing.assert_allclose(views[0].hand, env.sim.data.site_xpos[env._env.env.robots[0].eef_site_id])
    before = oracle_tokens(views)
    after = oracle_tokens([dc_replace(g, hand=g.hand + np.array([0.0, 0.02, 0.0])) for g in views])
    hand = [CHANNELS.index(f"hand_target_{a}") for a in "xyz"]
    seen = before[:, 0, 0, CHANNELS.index("view_target_area")] > 0
    assert seen[0]
    np.testing.assert_allclose((after - before)[seen][:, 0][:, :, hand], np.broadcast_to([0.0, -0.2, 0.0], (seen.sum(), 81, 3)),
                               atol=1e-5)
    others = [i for i, c in enumerate(CHANNELS) if not c.startswith(("hand_", "fine_"))]
    assert np.array_equal(after[..., others], before[..., others])
    d = np.array([0.004, -0.002, 0.0])                    # 4 mm and -2 mm away: tanh(0.4), tanh(-0.2)
    g = views[0]
    centroid = before[0, 0, 0, [CHANNELS.index(f"view_target_{a}") for a in "xyz"]] * 0.1
    near = oracle_tokens([dc_replace(g, hand=centroid - d)])[0, 0, 0, [CHANNELS.index(f"fine_target_{a}") for a in "xyz"]]
    np.testing.assert_allclose(near, np.tanh(d / FINE_SCALE_M), atol=1e-4)


def test_moving_the_camera_leaves_world_points_of_a_surface_unchanged(env):
    """Every agentview pixel at `unseen_left`, projected into the `original` camera where that camera sees
    the same surface (the four neighbouring pixels' depths agree with the projected depth within 1 cm),
    has the world point the original image holds there (bilinear): median within 1 mm, 95% within 5 mm.
    The depth channel does change: that is what a camera move changes."""
    state = env.sim_state()
    a = env.render_geometry(state, SIZE)[0]
    env.set_view("unseen_left")
    b = env.render_geometry(state, SIZE)[0]
    Pa, Pb = a.world_points(), b.world_points().reshape(-1, 3)
    xy = a.camera.project(Pb) - 0.5                       # pixel-centre coordinates of the original image
    inside = (xy >= 0).all(1) & (xy < SIZE - 1).all(1)
    xy, Pb = xy[inside], Pb[inside]
    x0, y0 = np.floor(xy).astype(int).T
    wx, wy = (xy - np.floor(xy)).T
    cam = np.linalg.inv(a.camera.world_from_camera)
    z = (Pb @ cam[:3, :3].T + cam[:3, 3])[:, 2]
    corners = [(y0, x0, (1 - wy) * (1 - wx)), (y0, x0 + 1, (1 - wy) * wx), (y0 + 1, x0, wy * (1 - wx)),
               (y0 + 1, x0 + 1, wy * wx)]
    visible = np.all([np.abs(a.depth[r, c] - z) < 0.01 for r, c, _ in corners], axis=0)
    assert visible.sum() > 3000, visible.sum()
    sampled = sum(w[:, None] * Pa[r, c] for r, c, w in corners)
    err = np.linalg.norm(sampled - Pb, axis=1)[visible]
    assert np.median(err) < 0.001 and np.quantile(err, 0.95) < 0.005, (np.median(err), np.quantile(err, 0.95))
    assert np.abs(a.depth - b.depth).mean() > 0.05   # the camera did move


def test_tokens_layout_and_channels():
    """[V, 1, P, C] with P = 9 x 9 patches at 126 px, C = the 37 documented channels; u, v span the image;
    role fractions sum to 1 per patch; the view channels hold the role's centroid and area in every token
    (0 for a role the view does not show), the hand channels its offset from the grasp point."""
    from policy.backbones.oracle import CHANNELS, OracleBackbone, oracle_tokens
    from sims.geometry import Geometry
    from sims.views import CameraInfo
    cam = CameraInfo("c", SIZE, SIZE, 45.0, np.array([0.0, 0, 1]), np.array([1.0, 0, 0, 0]))  # looks down -z
    roles = np.zeros((SIZE, SIZE), np.uint8)
    roles[:14, :14] = 2                          # the top-left patch is all target
    g = Geometry(np.full((SIZE, SIZE), 0.5, np.float32), roles, cam, hand=np.array([0.0, 0.0, 0.45]))
    t = oracle_tokens([g, g])
    assert t.shape == (2, 1, 81, 37) and len(CHANNELS) == 37 == OracleBackbone().out_dim
    tok = t[0, 0]
    frac = tok[:, CHANNELS.index("frac_scene"):CHANNELS.index("frac_other") + 1]
    np.testing.assert_allclose(frac.sum(1), 1.0, atol=1e-6)
    assert tok[0, CHANNELS.index("frac_target")] == 1.0 and tok[1:, CHANNELS.index("frac_target")].max() == 0
    np.testing.assert_allclose(tok[[0, 8, 72], CHANNELS.index("u")], [-8 / 9, 8 / 9, -8 / 9], atol=1e-6)
    np.testing.assert_allclose(tok[:, CHANNELS.index("depth")], 0.5)
    np.testing.assert_allclose(tok[:, CHANNELS.index("world_z")], 5.0, atol=1e-5)   # 1 m - 0.5 m = 5 dm
    np.testing.assert_allclose(tok[0, [CHANNELS.index(f"target_{a}") for a in "xyz"]][2], 5.0, atol=1e-5)
    view_t = tok[:, [CHANNELS.index(f"view_target_{a}") for a in ("x", "y", "z", "area")]]
    np.testing.assert_allclose(view_t[:, 2], 5.0, atol=1e-5)                       # every token: z of the target
    np.testing.assert_allclose(view_t[:, 3], 1 / 81, atol=1e-7)                    # one patch of 81
    np.testing.assert_allclose(view_t[:, :2], view_t[0, :2][None].repeat(81, 0))   # broadcast
    container = [i for i, c in enumerate(CHANNELS) if "_container_" in c and c.startswith(("view_", "hand_", "fine_"))]
    assert len(container) == 10 and tok[:, container].max() == 0 == tok[:, container].min()
    off = tok[:, [CHANNELS.index(f"hand_target_{a}") for a in "xyz"]]
    np.testing.assert_allclose(off, view_t[:, :3] - np.array([0.0, 0.0, 4.5]), atol=1e-5)      # centroid - hand, dm
    np.testing.assert_allclose(tok[:, [CHANNELS.index(f"fine_target_{a}") for a in "xyz"]], np.tanh(off / 0.1), atol=1e-6)
    bad = Geometry(np.zeros((128, 128), np.float32), np.zeros((128, 128), np.uint8), replace(cam, width=128, height=128),
                   hand=np.zeros(3))
    with pytest.raises(ValueError, match="multiple of the patch size 14"):
        oracle_tokens([bad])
    with pytest.raises(ValueError, match="no hand position"):
        oracle_tokens([replace(g, hand=None)])


@pytest.fixture(scope="module")
def oracle_store(cache_demo_dir, tmp_path_factory):
    from pipeline.features import FeaturesConfig, run
    out = tmp_path_factory.mktemp("oracle") / "oracle.zarr"
    return run(FeaturesConfig(suite="object", data=str(cache_demo_dir), backbone="oracle", out=str(out)),
               progress=False).path


@pytest.fixture(scope="module")
def oracle_ckpt(oracle_store, tmp_path_factory):
    return train_run(oracle_store, tmp_path_factory.mktemp("runs") / "oracle", steps=2, batch=4, val_every=100,
                     ckpt_every=100)


def test_stored_tokens_equal_the_live_path_exactly(oracle_store, oracle_ckpt, cache_demo_dir):
    """make features BACKBONE=oracle (states re-rendered) and the rollout policy's live tokens (an
    environment built with eval's options, render_state's observation) agree to the bit."""
    import torch
    from cache.reader import TokenReader
    from cache.store import FeatureStore
    from policy.checkpoint import load_checkpoint
    from policy.rollout import RolloutPolicy
    from formats.demos import DemoFile
    from sims.libero.env import LiberoEnv
    store = FeatureStore(oracle_store)
    fp = store.fingerprint
    assert fp["backbone"]["weights"] == "oracle:v3" and (store.V, store.L, store.P, store.C) == (2, 1, 81, 37)
    assert oracle_store.name == "oracle.zarr" and fp["tokens_per_view"] == 81
    policy = RolloutPolicy(load_checkpoint(oracle_ckpt), torch.device("cpu"))
    assert policy.oracle and policy.env_options() == (("geometry", 126), ("rgb", False))
    ref = store.demos[2]
    with DemoFile(Path(cache_demo_dir) / ref.file) as df:
        states = df.demo(ref.key).states
    raw, _ = TokenReader(store, threads=1).read(np.array([2, 2]), np.array([0, ref.length - 1]))
    with LiberoEnv("object", 0, image_size=128, **dict(policy.env_options())) as env:
        env.reset(0)
        for j, t in enumerate((0, ref.length - 1)):
            obs = env.render_state(states[t])
            assert "agentview" not in obs and len(obs["geometry"]) == 2
            live = policy.observe([obs], [env.task.name])["tokens"][0].numpy()
            np.testing.assert_array_equal(live, raw[j].astype(np.float32))


def test_a_store_of_another_oracle_version_is_not_this_request(oracle_store, cache_demo_dir, monkeypatch):
    """The stage's "complete, nothing to do" check includes the oracle's version: after the channels change
    (v2 -> v3 did), the old store is rebuilt instead of served (it was, to a learning check, once)."""
    import policy.backbones.oracle as O
    from pipeline.features import FeaturesConfig, finished_store, resolved
    cfg = resolved(FeaturesConfig(suite="object", data=str(cache_demo_dir), backbone="oracle", out=str(oracle_store)))
    assert finished_store(cfg, "object", cache_demo_dir) is not None
    monkeypatch.setattr(O, "WEIGHTS_ID", "oracle:v999")
    assert finished_store(cfg, "object", cache_demo_dir) is None


def test_oracle_refusals(oracle_ckpt, tiny_ckpt, tiny_store, cache_demo_dir):
    """BACKBONE=oracle on another backbone's checkpoint or store, a real backbone on an oracle checkpoint,
    a layer the oracle does not have, demos without states, an observation without geometry: one line each."""
    import torch
    from policy.backbones import load_backbone
    from policy.checkpoint import load_checkpoint
    from policy.rollout import RolloutPolicy
    with pytest.raises(ValueError, match=r"BACKBONE=oracle: these features were made by vggt-tiny"):
        RolloutPolicy(load_checkpoint(tiny_ckpt), torch.device("cpu"), backbone_source="oracle")
    with pytest.raises(ValueError, match=r"made by the oracle backbone .*drop BACKBONE="):
        RolloutPolicy(load_checkpoint(oracle_ckpt), torch.device("cpu"), backbone_source="/x/model.pt")
    with pytest.raises(ValueError, match=r"the oracle backbone has one layer \(0\)"):
        load_backbone("oracle", "4,11,17,23")
    policy = RolloutPolicy(load_checkpoint(oracle_ckpt), torch.device("cpu"))
    with pytest.raises(ValueError, match="observation has no `geometry`"):
        policy.observe([{"proprio": np.zeros(8, np.float32), "agentview": np.zeros((128, 128, 3), np.uint8)}],
                       ["x"])
    with pytest.raises(ValueError, match="reads the simulator's geometry .* not images"):
        load_backbone("oracle")(torch.zeros(1, 2, 3, 126, 126))
    from pipeline.features_verify import VerifyConfig, verify
    with pytest.raises(ValueError, match="BACKBONE=oracle: these features were made by vggt-tiny"):
        verify(Path(tiny_store), VerifyConfig(store=str(tiny_store), data=str(cache_demo_dir), backbone="oracle", sample=2))


def test_features_refuse_demos_without_states(demo_file, tmp_path):
    import h5py
    from pipeline.features import FeaturesConfig, run
    with h5py.File(demo_file, "a") as f:
        key = sorted(f["data"].keys())[0]
        f[f"data/{key}/states"][0, 3] = np.nan
    with pytest.raises(ValueError, match=r"states is not finite .*oracle backbone re-renders"):
        run(FeaturesConfig(suite="object", data=str(demo_file.parent), backbone="oracle", out=str(tmp_path / "o.zarr")),
            progress=False)


def test_a_suite_whose_simulator_renders_no_geometry_is_refused(tmp_path):
    from pipeline.features import OracleRenderer

    class NoGeometry:
        def reset(self, *a):
            pass

        def close(self):
            pass
    r = OracleRenderer("object", SIZE, 128, factory=lambda *a, **k: NoGeometry())
    with pytest.raises(ValueError, match="renders no geometry"):
        r.tokens({"suite_index": 0}, np.zeros((1, 10)))


def test_features_verify_recomputes_an_oracle_store(oracle_store, cache_demo_dir):
    """make features-verify on an oracle store re-renders the sampled states: equal up to fp16 storage."""
    from pipeline.features_verify import VerifyConfig, verify
    rep = verify(Path(oracle_store), VerifyConfig(store=str(oracle_store), data=str(cache_demo_dir), sample=3))
    assert rep["demos_done"] == 6 and rep["cosine_vs_fp32"] > 0.999999 and rep["rel_l2_vs_fp32"] < 1e-3


@contextlib.contextmanager
def _restore(inner, hard: bool):
    try:
        yield
    finally:
        inner.hard_reset = hard


@pytest.fixture(scope="module")
def aiming_demos(object_env, tmp_path_factory):
    """24 short demos from `wide` placements (seeds 0-23) of LIBERO-Object task 0: the hand holds still at
    its start and every label aims it at the soup can, xyz = 3 x (can - hand): the right action is a
    function of where the can is, which only an observation can tell (the hand's start is the same in all)."""
    from formats.demos import DemoWriter, demo_path
    from sims.libero.placement import initial_state
    from sims.libero.record import Recorder
    env = object_env
    env.set_view("original")
    m = env.sim.model._model
    folder = tmp_path_factory.mktemp("aiming")
    hold = np.r_[np.zeros(6), -1.0]
    inner, hard = env._env.env, env._env.env.hard_reset
    inner.hard_reset = False              # soft resets (as the pool workers'): a hard one rebuilds the model, ~5 s
    with DemoWriter(demo_path(folder, env.task.name), env.task, image_size=128) as w, _restore(inner, hard):
        for seed in range(24):
            obs = env.reset(initial_state(env, "wide", seed), settle_steps=2)
            rec = Recorder(env)
            rec.start(obs)
            for _ in range(4):
                can = env.sim.data.xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "alphabet_soup_1_main")]
                rec.add(obs, np.r_[np.clip(3 * (can - obs["proprio"][:3]), -1, 1), 0, 0, 0, -1.0])
                obs, _, _ = env.step(hold)
            w.add(rec.demo())
    return folder


@pytest.fixture(scope="module")
def aiming_store(aiming_demos, tmp_path_factory):
    """The oracle feature store of the aiming demos."""
    from pipeline.features import FeaturesConfig, run
    return run(FeaturesConfig(suite="object", data=str(aiming_demos), backbone="oracle",
                              out=str(tmp_path_factory.mktemp("aiming_store") / "o.zarr")), progress=False).path


def test_the_projector_reads_where_the_can_is_from_oracle_tokens(aiming_store):
    """The paper's projector (per-layer conv + ReLU, average pooling, MLP) with a linear read-out, trained on
    18 of the 24 placements' oracle tokens to say where the soup can is, places it on the 6 held-out ones
    at less than half the error of the training mean (measured: 0.25 vs 0.71 units of 5 cm); on zeroed
    tokens (a token path that dropped them) it cannot beat the mean."""
    import torch
    import zarr
    from cache.reader import TokenReader
    from cache.store import FeatureStore
    from policy.projector import Projector, ProjectorConfig
    store = FeatureStore(aiming_store)
    n = len(store.lengths)
    raw, _ = TokenReader(store, threads=1).read(np.arange(n), np.zeros(n, int))
    can = np.asarray(zarr.open(str(store.path), mode="r")["object_state"][:, 0, :2])   # the target's x, y (first object)
    y = torch.from_numpy((can - can[:18].mean(0)) / 0.05).float()
    errors = {}
    for name, tokens in (("oracle", raw.astype(np.float32)), ("zeroed", np.zeros_like(raw, dtype=np.float32))):
        X = torch.from_numpy(tokens)
        torch.manual_seed(0)
        proj = Projector(ProjectorConfig(in_dim=store.C, num_layers=store.L), store.V)
        head = torch.nn.Linear(store.V * proj.cfg.d_repr, 2)
        opt = torch.optim.AdamW([*proj.parameters(), *head.parameters()], lr=1e-3)
        for _ in range(300):
            loss = (head(proj(X[:18]).flatten(1)) - y[:18]).abs().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            errors[name] = float((head(proj(X[18:]).flatten(1)) - y[18:]).abs().mean())
    mean_error = float(y[18:].abs().mean())
    assert errors["oracle"] < 0.5 * mean_error, (errors, mean_error)
    assert errors["zeroed"] > 0.8 * mean_error, (errors, mean_error)


def test_a_policy_on_oracle_tokens_reaches_a_lower_validation_loss_than_blind(aiming_store, tmp_path):
    """The whole policy (projector, trunk, head; make train's loop) on the aiming demos, 6 of 24 demos held out:
    on oracle tokens its validation loss ends below half the blind control's, trained the same 300 steps on
    the same store (measured: 0.0003 vs 0.0020 at seed 0; 0.0018 vs 0.0044 at seed 1; with the reader's tokens zeroed
    the same GeoAware run ends at 0.0020, the blind control's). Blind sees the
    proprio and the instruction, which are the same in every demo, so it can only learn the mean aim."""
    import json
    from policy.training import train
    val = {}
    for policy in ("geoaware", "blind"):
        out = tmp_path / policy
        train(train_config(policy=policy, steps=300, batch=16, log_every=300, val_every=300, ckpt_every=300,
                           val_batches=4, val_frac=0.25, threads=1), Path(aiming_store), out, progress=False)
        rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
        val[policy] = [r["val_loss"] for r in rows if r.get("val_loss") is not None][-1]
    assert val["geoaware"] < 0.5 * val["blind"], val
