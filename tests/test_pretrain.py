"""Pretraining a small VGGT here (sims/libero/multiview.py, policy/backbones/pretraining.py, pretrain_run.py,
pipeline/pretrain.py, backbone_eval.py): the ground-truth conventions, the held-out cameras and scenes,
the normalisation, that the loss falls and beats the trivial predictor, exact resume, that the saved
aggregator loads as a backbone with the same tokens, and the one-line refusals."""
from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

SIZE = 126
REPO = Path(__file__).resolve().parent.parent
VISUAL = np.array([0, 1, 0, 0, 0, 0], dtype=np.uint8)   # robosuite: visual geoms in group 1, collision geoms in 0


@pytest.fixture(scope="module")
def mv_env():
    """LIBERO-Object task 2 (not a held-out task), 126 px, no RGB on steps."""
    from sims.libero.env import LiberoEnv
    env = LiberoEnv("object", 2, image_size=SIZE, rgb=False, hard_reset=False)
    env.reset(0)
    yield env
    env.close()


@pytest.fixture(scope="module")
def sets_dir(tmp_path_factory):
    """Two episodes of pretraining sets (3 sets of 4 views each) made by the real stage, in-process."""
    from pipeline.pretrain import PretrainDataConfig, make_data
    out = tmp_path_factory.mktemp("pretrain") / "sets"
    make_data(PretrainDataConfig(suites="object", tasks=3, episodes=2, states=3, stride=20, workers=1,
                                 data=str(out), progress=False))
    return out


def test_lifted_pixels_of_a_drawn_camera_land_on_the_surface_mujoco_reports(mv_env):
    """A set's depth + K + world_from_camera, for the agentview, the wrist and two drawn cameras: pixels lifted
    with their depth lie on the point mj_ray hits through the pixel centre (an independent distance):
    95% within 5 mm, median within 1 mm (measured: median 0.1-0.2 mm)."""
    from sims.libero import multiview as mv
    rng = np.random.default_rng(3)
    state = mv_env.sim_state().copy()
    s = mv.render_set(mv_env, state, ["original", mv.WRIST, *mv.draw_views(mv_env, rng, 2)], SIZE)
    mv_env.sim.set_state_from_flattened(state)
    mujoco.mj_forward(mv_env.sim.model._model, mv_env.sim.data._data)
    m, d = mv_env.sim.model._model, mv_env.sim.data._data
    for i in range(4):
        depth, K, T = s.depth[i].astype(np.float64), s.K[i], s.T[i].astype(np.float64)
        errors = []
        for v in range(8, SIZE - 8, 13):
            for u in range(8, SIZE - 8, 13):
                if (abs(depth[v, u - 1] + depth[v, u + 1] - 2 * depth[v, u]) > 0.003 or depth[v, u] > 7.9
                        or abs(depth[v - 1, u] + depth[v + 1, u] - 2 * depth[v, u]) > 0.003):   # off depth edges
                    continue
                ray = T[:3, :3] @ np.array([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], 1.0])
                point = T[:3, :3] @ (np.array([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], 1.0])
                                     * depth[v, u]) + T[:3, 3]
                ray /= np.linalg.norm(ray)
                dist = mujoco.mj_ray(m, d, T[:3, 3], ray, VISUAL, 1, -1, np.zeros(1, dtype=np.int32))
                if dist > 0:
                    errors.append(np.linalg.norm(T[:3, 3] + dist * ray - point))
        assert len(errors) > 20, (s.views[i], len(errors))
        # depth is stored as float16 (0.5 mm resolution at 1 m): 95% within 5 mm, median within 1 mm
        q95, med = np.quantile(errors, 0.95), np.median(errors)
        assert q95 < 0.005 and med < 0.001, (s.views[i], q95, med)
    assert len(set(map(str, s.views))) == 4


def test_no_drawn_camera_comes_within_10_degrees_of_an_evaluation_view(mv_env):
    """500 drawn cameras, their angles measured from the camera poses: none within 10 deg in azimuth and
    elevation of unseen_left/right/high or an Adapt3R view; and the check does refuse a camera next to one."""
    from sims.libero import multiview as mv
    from sims.views import View
    ref = mv.reference_angles(mv_env)
    assert set(ref) == {"unseen_left", "unseen_right", "unseen_high", "adapt3r_small", "adapt3r_medium", "adapt3r_large"}
    views = mv.draw_views(mv_env, np.random.default_rng(0), 500, ref, tries=5000)
    nearest = min(max(mv.angular_distance(mv.camera_angles(mv_env, v), r)) for v in views for r in ref.values())
    assert nearest >= mv.MIN_ANGLE_DEG, nearest
    assert mv.check_camera_held_out(mv_env, View("near", yaw=27.0, elev=3.0), ref) == "unseen_left"
    spread = np.array([mv.camera_angles(mv_env, v) for v in views])
    assert spread[:, 0].ptp() > 100 and spread[:, 1].ptp() > 30      # the family is wide
    mv_env.set_view("original")


def test_held_out_tasks_are_absent_from_the_data(sets_dir):
    """The learning check's tasks (object 0 and 1) make no job and no shard; every set's first two views are
    the agentview at original and the wrist camera, the others drawn (parametric) views."""
    from pipeline.learn_check import SUITE_DEFAULTS
    from pipeline.pretrain import HELD_OUT, PretrainDataConfig, jobs_of, parse_held_out
    from policy.backbones.pretrain_run import load_sets
    from sims.suites import list_tasks
    assert parse_held_out(HELD_OUT) == {"object": {int(t) for t in SUITE_DEFAULTS["object"]["tasks"].split(",")}}
    jobs = jobs_of(PretrainDataConfig())
    held = {list_tasks("object")[i].name for i in (0, 1)}
    assert jobs and not held & {j[2] for j in jobs}
    assert {j[0] for j in jobs} == {"spatial", "object", "goal", "long"}
    sets = load_sets(sets_dir, 4)
    assert len(sets) == 6 and not any(h in str(f) for f in sets_dir.rglob("*.npz") for h in held)
    assert (sets.views[:, 0] == "original").all() and (sets.views[:, 1] == "wrist").all()
    assert all("yaw=" in v for v in sets.views[:, 2:].reshape(-1))
    assert sets.seg.max() < len(sets.categories) and len(sets.categories) == 87


def test_normalisation_makes_frame_0_the_identity_and_the_mean_distance_one(sets_dir):
    from policy.backbones.pretrain_run import batch_tensors, load_sets
    from policy.backbones.pretraining import lift_points, mat_to_quat_xyzw, quat_xyzw_to_mat
    sets = load_sets(sets_dir, 4)
    _, t = batch_tensors(sets, np.arange(len(sets)), 87, 14)
    np.testing.assert_allclose(t.pose[:, 0, :7].numpy(), np.tile([0, 0, 0, 0, 0, 0, 1.0], (len(sets), 1)), atol=1e-5)
    # the mean distance of the valid points, in the first camera's frame, is 1 after scaling
    pts = lift_points(t.depth, torch.from_numpy(sets.K).float())
    R, tr = torch.linalg.inv(t.rel)[..., :3, :3], torch.linalg.inv(t.rel)[..., :3, 3] * t.scale[:, None, None]
    p0 = torch.einsum("bsij,bshwj->bshwi", R, pts) + tr[..., None, None, :]
    mean = (p0.norm(dim=-1) * t.valid).sum(dim=(1, 2, 3)) / t.valid.sum(dim=(1, 2, 3))
    np.testing.assert_allclose(mean.numpy(), 1.0, atol=1e-4)
    # quaternions round-trip, fields of view match the intrinsics (LIBERO: 45 deg agentview)
    q = t.pose[..., 3:7]
    np.testing.assert_allclose(mat_to_quat_xyzw(quat_xyzw_to_mat(q)).numpy(), q.numpy(), atol=5e-4)
    big = q.gather(-1, q.abs().argmax(-1, keepdim=True))
    assert (big > 0).all()                                       # the sign convention (a continuous target)
    np.testing.assert_allclose(quat_xyzw_to_mat(q).numpy(), t.rel[..., :3, :3].numpy(), atol=1e-4)
    assert abs(float(t.pose[0, 0, 7]) - np.deg2rad(45.0)) < 1e-4
    # patch fractions sum to one
    np.testing.assert_allclose(t.seg.sum(-1).numpy(), 1.0, atol=1e-5)


def test_the_point_map_target_is_each_pixel_in_the_first_cameras_frame(sets_dir):
    """Target.points, against an independent path in float64 through the world frame: pixel lifted with its
    depth, world_from_camera_i, then camera_0_from_world, times the scene scale; frame 0's is its own lift."""
    from policy.backbones.pretrain_run import batch_tensors, load_sets
    from policy.backbones.pretraining import lift_points
    sets = load_sets(sets_dir, 4)
    _, t = batch_tensors(sets, np.arange(len(sets)), 87, 14)
    pts = lift_points(torch.from_numpy(sets.depth.astype(np.float64)), torch.from_numpy(sets.K).double())  # [N, S, H, W, 3]
    T = torch.from_numpy(sets.T).double()
    world = torch.einsum("nsij,nshwj->nshwi", T[..., :3, :3], pts) + T[..., None, None, :3, 3]
    inv0 = torch.linalg.inv(T[:, 0])
    p0 = torch.einsum("nij,nshwj->nshwi", inv0[:, :3, :3], world) + inv0[:, None, None, None, :3, 3]
    expect = p0 * t.scale.double()[:, None, None, None, None]
    v = t.valid
    err = (t.points.double() - expect).norm(dim=-1)[v]
    assert float(err.max()) < 1e-3 and float(err.mean()) < 1e-4, (float(err.max()), float(err.mean()))
    own = pts[:, 0] * t.scale.double()[:, None, None, None]
    assert float((t.points[:, 0].double() - own).norm(dim=-1)[v[:, 0]].max()) < 1e-4
    assert float(t.points[:, 2:][v[:, 2:]].std(0).min()) > 0.1     # drawn views: points spread in every axis


def test_the_point_head_learns_saves_and_resumes_exactly(sets_dir, tmp_path):
    """POINT_WEIGHT > 0 builds VGGT's point-map head: over 24 steps its loss falls below half (measured 0.29 of
    the first steps'); 12 steps + a stop + 12 more give the same weights as 24 straight, point head included;
    heads.pt holds it and load_pretrained rebuilds it. Without the option there is no point head and no
    point loss (the runs before it load unchanged)."""
    import json
    from dataclasses import replace

    from policy.backbones.pretrain_run import PretrainSpec, Pretrainer, load_pretrained, load_sets
    sets = load_sets(sets_dir, 4)
    spec = lambda: PretrainSpec(config="vggt-tiny", steps=24, batch=2, lr=2e-3, warmup=5, val_sets=0, save_every=1000,
                                log_every=1, depth_head="patch", point_weight=1.0)
    a, b = tmp_path / "a", tmp_path / "b"
    Pretrainer(spec(), sets, a, progress=False).run()
    rows = [json.loads(ln) for ln in (a / "metrics.jsonl").read_text().splitlines()]
    first, last = np.mean([r["point"] for r in rows[:3]]), np.mean([r["point"] for r in rows[-8:]])
    assert last < 0.5 * first, (first, last)
    assert Pretrainer(spec(), sets, b, progress=False).run(stop_at=12) is None
    Pretrainer(spec(), sets, b, progress=False).run()
    ma, sa = load_pretrained(a)
    mb, _ = load_pretrained(b)
    assert sa.point_weight == 1.0 and ma.point_head is not None
    heads = torch.load(a / "heads.pt", weights_only=False)["heads"]
    assert any(k.startswith("point_head.") for k in heads)
    for (k, va), (_, vb) in zip(ma.state_dict().items(), mb.state_dict().items()):
        assert torch.equal(va, vb), k
    c = tmp_path / "c"
    Pretrainer(PretrainSpec(config="vggt-tiny", steps=2, batch=2, val_sets=0, depth_head="patch", log_every=1,
                            save_every=1000), sets, c, progress=False).run()
    mc, _ = load_pretrained(c)
    assert mc.point_head is None and "point" not in json.loads((c / "metrics.jsonl").read_text().splitlines()[0])
    with pytest.raises(ValueError, match="point_weight 1.0 of the run there differs from 0.0"):    # resume refused
        Pretrainer(replace(spec(), point_weight=0.0), sets, b, progress=False).run()
    with pytest.raises(ValueError, match="seg_object_weight 1.0 of the run there differs from 5.0"):
        Pretrainer(replace(spec(), seg_object_weight=5.0), sets, b, progress=False).run()


def test_layout_targets_are_each_class_s_mean_lifted_point_and_absent_classes_are_masked():
    """class_centroids against a loop over the pixels: each class's mean valid point over the views, present at
    >= LAYOUT_MIN_PIXELS pixels, never the scene; an invalid (too far) pixel does not count."""
    from policy.backbones.pretraining import LAYOUT_MIN_PIXELS, class_centroids
    g = torch.Generator().manual_seed(3)
    B, S, H, W, n = 2, 3, 6, 5, 5
    pts = torch.randn(B, S, H, W, 3, generator=g)
    seg = torch.randint(0, 4, (B, S, H, W), generator=g)          # class 4 never shows
    seg[1, :, :, :] = torch.where(seg[1] == 3, 0, seg[1])
    seg[1, 0, 0, :LAYOUT_MIN_PIXELS - 1] = 3                       # class 3 in set 1: one pixel too few
    valid = torch.rand(B, S, H, W, generator=g) > 0.2
    cen, present = class_centroids(pts, valid, seg, n)
    for b in range(B):
        for c in range(n):
            m = (seg[b] == c) & valid[b]
            assert bool(present[b, c]) == (c > 0 and int(m.sum()) >= LAYOUT_MIN_PIXELS), (b, c)
            if m.any():
                assert torch.allclose(cen[b, c], pts[b][m].mean(0), atol=1e-5), (b, c)
    assert not present[:, 0].any() and not present[:, 4].any() and not present[1, 3] and present[0, 3]


def test_the_layout_head_learns_saves_and_resumes_exactly(sets_dir, tmp_path):
    """LAYOUT_WEIGHT > 0 builds the pooled layout head: over 30 steps its centroid error falls below half (measured 0.12x
    of the first steps'); a stop and a rerun give the same weights as a straight run, layout head included;
    load_pretrained rebuilds it; a resume with another layout weight is refused."""
    import json
    from dataclasses import replace

    from policy.backbones.pretrain_run import PretrainSpec, Pretrainer, load_pretrained, load_sets
    sets = load_sets(sets_dir, 4)
    spec = lambda: PretrainSpec(config="vggt-tiny", steps=30, batch=2, lr=2e-3, warmup=5, val_sets=0, save_every=1000,
                                log_every=1, depth_head="patch", layout_weight=1.0)
    a, b = tmp_path / "a", tmp_path / "b"
    Pretrainer(spec(), sets, a, progress=False).run()
    rows = [json.loads(ln) for ln in (a / "metrics.jsonl").read_text().splitlines()]
    first, last = np.mean([r["layout_l1"] for r in rows[:3]]), np.mean([r["layout_l1"] for r in rows[-8:]])
    assert last < 0.5 * first, (first, last)
    assert all(r["layout_cm"] > 0 for r in rows)
    assert Pretrainer(spec(), sets, b, progress=False).run(stop_at=15) is None
    Pretrainer(spec(), sets, b, progress=False).run()
    ma, sa = load_pretrained(a)
    mb, _ = load_pretrained(b)
    assert sa.layout_weight == 1.0 and ma.layout_head is not None and ma.point_head is None
    for (k, va), (_, vb) in zip(ma.state_dict().items(), mb.state_dict().items()):
        assert torch.equal(va, vb), k
    with pytest.raises(ValueError, match="layout_weight 1.0 of the run there differs from 0.0"):
        Pretrainer(replace(spec(), layout_weight=0.0), sets, b, progress=False).run()
    with pytest.raises(ValueError, match="layout_width 256 of the run there differs from 64"):
        Pretrainer(replace(spec(), layout_width=64), sets, b, progress=False).run()
    c = tmp_path / "c"                                 # a wider head: its width rebuilt from heads.pt's spec
    Pretrainer(replace(spec(), steps=2, layout_width=96), sets, c, progress=False).run()
    mc, sc = load_pretrained(c)
    assert sc.layout_width == 96 and mc.layout_head.maps[0].out_features == 96


def test_token_point_targets_are_each_class_s_share_times_its_mean_point_per_patch():
    """class_points against a loop over the patches: for every class, the sum of its valid points over the patch's
    pixels / the patch's pixel count (= share x mean point); an absent class and an invalid pixel add nothing."""
    from policy.backbones.pretraining import class_points
    g = torch.Generator().manual_seed(5)
    B, S, P, h, w, n = 2, 2, 3, 2, 3, 6
    pts = torch.randn(B, S, h * P, w * P, 3, generator=g)
    seg = torch.randint(0, 4, (B, S, h * P, w * P), generator=g)     # classes 4, 5 never show
    valid = torch.rand(B, S, h * P, w * P, generator=g) > 0.25
    cp = class_points(pts, valid, seg, n, P)
    assert cp.shape == (B, S, h * w, n, 3)
    for b in range(B):
        for s_ in range(S):
            for i in range(h):
                for j in range(w):
                    sl = (b, s_, slice(i * P, (i + 1) * P), slice(j * P, (j + 1) * P))
                    for c in range(n):
                        m = (seg[sl] == c) & valid[sl]
                        want = pts[sl][m].sum(0) / (P * P) if m.any() else torch.zeros(3)
                        assert torch.allclose(cp[b, s_, i * w + j, c], want, atol=1e-5), (b, s_, i, j, c)
    assert float(cp[..., 4:, :].abs().max()) == 0.0
    assert float(cp.abs().sum()) > 0


def test_token_point_metrics_read_each_object_s_centroid_from_the_pooled_head():
    """token_point_metrics on made-up truth: the truth itself reads 0 cm; a head off by share x d on one object's
    channels reads |d| / scale (x 100) as that object's centroid error with the true shares and with a confident
    segmentation head; the all-zero guess's per-patch error is the truth's own norm; a class-mean guess is measured
    over the same object class-views."""
    from policy.backbones.pretraining import class_points, patch_fractions, token_point_metrics
    g = torch.Generator().manual_seed(3)
    N, S, P, h, w, n = 2, 2, 4, 3, 3, 5
    pts = torch.randn(N, S, h * P, w * P, 3, generator=g)
    seg = torch.zeros(N, S, h * P, w * P, dtype=torch.long)
    seg[..., :5, :6] = 3                                   # one object (class 3) in every view, 30 pixels
    seg[..., 8:, 8:] = 1                                   # the robot: never measured
    valid = torch.ones_like(seg, dtype=torch.bool)
    cp, frac = class_points(pts, valid, seg, n, P), patch_fractions(seg, n, P)
    scale = torch.tensor([2.0, 0.5])
    logits = torch.log(frac.clamp(min=1e-9))               # a segmentation head sure of the true shares
    m0 = token_point_metrics(cp, logits, cp, frac, scale, P * P)
    assert m0["token_point_cm"] == 0 and m0["token_layout_cm_objects_true_share"] < 1e-9 and m0["token_layout_cm_objects"] < 1e-6
    d = torch.tensor([0.03, -0.04, 0.0])                   # |d| = 0.05 scene units
    off = cp.clone()
    off[..., 3, :] += frac[..., 3, None] * d
    m = token_point_metrics(off, logits, cp, frac, scale, P * P)
    want = float(np.mean([0.05 / 2.0 * 100] * S + [0.05 / 0.5 * 100] * S))     # 2.5 cm and 10 cm, two views each
    assert abs(m["token_layout_cm_objects_true_share"] - want) < 1e-6 and abs(m["token_layout_cm_objects"] - want) < 1e-4
    assert m["token_point_cm"] > 0
    zero = token_point_metrics(None, None, cp, frac, scale, P * P)
    obj = frac[..., 2:].sum(-1) > 0
    norms = cp[..., 2:, :].double().norm(dim=-1).sum(-1) / scale.double()[:, None, None] * 100
    assert abs(zero["token_point_cm"] - float(norms[obj].mean())) < 1e-9 and "token_layout_cm_objects" not in zero
    guess = torch.zeros(N, S, n, 3)
    truth3 = cp[..., 3, :].double().sum(2) / frac[..., 3].double().sum(2)[..., None]   # class 3's centroid per view
    g_ = token_point_metrics(None, None, cp, frac, scale, P * P, guess=guess)
    assert abs(g_["token_layout_cm_objects"] - float((truth3.norm(dim=-1) / scale.double()[:, None] * 100).mean())) < 1e-9


def test_the_token_point_head_learns_saves_and_resumes_exactly(sets_dir, tmp_path):
    """TOKEN_POINT_WEIGHT > 0 builds the per-token class-weighted point head, zero at the start (its first loss is
    the all-zero guess's): over 30 steps its loss falls below 0.85x of that (measured 0.66x); a stop and a rerun
    give the same weights as a straight run;
    load_pretrained rebuilds it; a resume with another weight is refused."""
    import json
    from dataclasses import replace

    from policy.backbones.pretrain_run import PretrainSpec, Pretrainer, load_pretrained, load_sets
    sets = load_sets(sets_dir, 4)
    spec = lambda: PretrainSpec(config="vggt-tiny", steps=30, batch=2, lr=2e-3, warmup=5, val_sets=0, save_every=1000,
                                log_every=1, depth_head="patch", token_point_weight=1.0, seg_object_weight=5.0)
    a, b = tmp_path / "a", tmp_path / "b"
    Pretrainer(spec(), sets, a, progress=False).run()
    rows = [json.loads(ln) for ln in (a / "metrics.jsonl").read_text().splitlines()]
    first, last = np.mean([r["token_point"] for r in rows[:3]]), np.mean([r["token_point"] for r in rows[-8:]])
    assert last < 0.85 * first, (first, last)
    assert all(r["token_point_cm"] > 0 for r in rows)
    assert Pretrainer(spec(), sets, b, progress=False).run(stop_at=15) is None
    Pretrainer(spec(), sets, b, progress=False).run()
    ma, sa = load_pretrained(a)
    mb, _ = load_pretrained(b)
    assert sa.token_point_weight == 1.0 and ma.token_point_head is not None and ma.layout_head is None
    for (k, va), (_, vb) in zip(ma.state_dict().items(), mb.state_dict().items()):
        assert torch.equal(va, vb), k
    with pytest.raises(ValueError, match="token_point_weight 1.0 of the run there differs from 0.0"):
        Pretrainer(replace(spec(), token_point_weight=0.0), sets, b, progress=False).run()


def test_token_points_of_the_three_roles_are_the_classes_summed_and_their_head_learns(sets_dir, tmp_path):
    """TOKEN_POINT_GROUPS=roles: the truth is the scene's, the robot's and every object's together (class_points of
    the seg with classes >= 2 merged, exactly); the head has 3 groups, its loss falls below 0.85x of the all-zero
    guess's in 30 steps; load_pretrained rebuilds it; a resume with the classes is refused; the held-out read
    of the exact truth is 0 cm."""
    import json
    from dataclasses import replace

    from policy.backbones.pretrain_run import PretrainSpec, Pretrainer, load_pretrained, load_sets
    from policy.backbones.pretraining import class_points, patch_fractions, role_groups, token_point_metrics
    g = torch.Generator().manual_seed(2)
    pts = torch.randn(2, 2, 6, 6, 3, generator=g)
    seg = torch.randint(0, 7, (2, 2, 6, 6), generator=g)
    valid = torch.rand(2, 2, 6, 6, generator=g) > 0.2
    merged = class_points(pts, valid, seg.clamp(max=2), 3, 3)
    assert torch.allclose(role_groups(class_points(pts, valid, seg, 7, 3), -2), merged, atol=1e-6)
    frac = patch_fractions(seg, 7, 3)
    assert torch.allclose(role_groups(frac, -1), patch_fractions(seg.clamp(max=2), 3, 3))
    cp = class_points(pts, valid, seg, 7, 3)
    m = token_point_metrics(merged, torch.log(frac.clamp(min=1e-9)), cp, frac, torch.ones(2), 9, roles=True)
    assert m["token_point_cm"] < 1e-4 and m["token_layout_cm_objects_true_share"] < 1e-4     # float32 sums
    sets = load_sets(sets_dir, 4)
    spec = PretrainSpec(config="vggt-tiny", steps=30, batch=2, lr=2e-3, warmup=5, val_sets=0, save_every=1000,
                        log_every=1, depth_head="patch", token_point_weight=1.0, token_point_groups="roles")
    Pretrainer(spec, sets, tmp_path / "r", progress=False).run()
    rows = [json.loads(ln) for ln in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    first, last = np.mean([r["token_point"] for r in rows[:3]]), np.mean([r["token_point"] for r in rows[-8:]])
    assert last < 0.85 * first, (first, last)
    model, sp = load_pretrained(tmp_path / "r")
    assert sp.token_point_groups == "roles" and model.token_point_head.maps[0].out_features == 9
    with pytest.raises(ValueError, match="token_point_groups 'roles' of the run there differs from 'classes'"):
        Pretrainer(replace(spec, token_point_groups="classes", steps=31), sets, tmp_path / "r", progress=False).run()


def test_the_object_weighted_segmentation_loss_weighs_object_patches_and_is_plain_at_1():
    """SEG_OBJECT_WEIGHT=w: a weighted mean of the patches' cross-entropies, a patch weighing 1 + (w - 1) x its
    object pixels' fraction. At w = 1 the loss is the plain mean, bit for bit (the runs before the option);
    at w = 5, of one scene patch (loss a) and one object patch (loss b) the loss is (a + 5 b) / 6; a half-object
    patch weighs 3. (A resume with another weight is refused: the point-head test.)"""
    from policy.backbones.pretraining import seg_loss
    torch.manual_seed(0)
    logits = torch.randn(2, 3, 6, 87)
    frac = torch.zeros(2, 3, 6, 87)
    frac[..., 0] = 1.0                          # scene patches
    frac[:, :, 1, 0], frac[:, :, 1, 5] = 0.0, 1.0   # patch 1 an object's
    frac[:, :, 2, 0], frac[:, :, 2, 7] = 0.5, 0.5   # patch 2 half an object's
    ce = -(frac * torch.log_softmax(logits, -1)).sum(-1)
    assert torch.equal(seg_loss(logits, frac, 1.0), ce.mean())
    w = torch.ones(6)
    w[1], w[2] = 5.0, 3.0
    expect = (ce * w).sum() / (w.sum() * 6)
    assert torch.allclose(seg_loss(logits, frac, 5.0), expect, rtol=1e-6)
    one = frac[:1, :1, :2]                       # one scene patch, one object patch
    a, b = ce[0, 0, 0], ce[0, 0, 1]
    assert torch.allclose(seg_loss(logits[:1, :1, :2], one, 5.0), (a + 5 * b) / 6, rtol=1e-6)
    assert float(seg_loss(logits, frac, 5.0)) != float(seg_loss(logits, frac, 1.0))


def test_loss_falls_and_beats_the_trivial_predictor_on_a_tiny_set(sets_dir, tmp_path):
    """vggt-tiny, 200 steps at batch 2 on 6 sets: the training loss falls by half, and on the drawn cameras
    (frames 2-3) its depth error (L1, scene units) beats the sets' own mean depth map. (The mean map is
    hard to beat on the fixed agentview and wrist cameras of a tiny set; backbone-eval measures held-out
    scenes and cameras.) Measured: loss ratio 0.19, depth error 0.85x the mean map's (batch 4: 0.16, 0.80,
    in 1.7x the time; 100 steps at batch 4 do not beat the mean map: 1.09x)."""
    import json

    from policy.backbones.pretrain_run import PretrainSpec, Pretrainer, batch_tensors, load_pretrained, load_sets
    sets = load_sets(sets_dir, 4)
    a = tmp_path / "a"
    # the patch depth head: the DPT head (the default) makes this test 2.5x slower; the head comparison is
    # measured on the real data (docs/pretraining.md), the DPT head's training in the init-from test
    Pretrainer(PretrainSpec(config="vggt-tiny", steps=200, batch=2, lr=2e-3, warmup=5, val_sets=0, save_every=1000,
                            log_every=1, depth_head="patch"), sets, a, progress=False).run()
    rows = [json.loads(ln) for ln in (a / "metrics.jsonl").read_text().splitlines()]
    first, last = np.mean([r["train_loss"] for r in rows[:3]]), np.mean([r["train_loss"] for r in rows[-10:]])
    assert last < 0.5 * first, (first, last)
    model, _ = load_pretrained(a)
    images, t = batch_tensors(sets, np.arange(len(sets)), model.n_classes, 14)
    with torch.no_grad():
        out = model(images)
    mean_map = (t.depth * t.valid).sum(0) / t.valid.sum(0).clamp(min=1)
    v = t.valid[:, 2:]
    mine = float((out["depth"][:, 2:] - t.depth[:, 2:]).abs()[v].mean())
    trivial = float((mean_map[2:].expand_as(t.depth[:, 2:]) - t.depth[:, 2:]).abs()[v].mean())
    assert mine < trivial, (mine, trivial)


def test_resume_is_exact_and_the_saved_aggregator_loads_as_a_backbone(sets_dir, tmp_path):
    """6 steps + a stop + 6 more == 12 straight, weight for weight (batches are seeded by step). The saved
    aggregator loads through load_backbone (VGGT-1B's key names) and gives the pretraining model's tokens
    exactly; loading it as another config is refused with the layout's differences."""
    from policy.backbones import load_backbone
    from policy.backbones.pretrain_run import PretrainSpec, Pretrainer, batch_tensors, load_pretrained, load_sets
    sets = load_sets(sets_dir, 4)
    spec = lambda: PretrainSpec(config="vggt-tiny", steps=12, batch=2, lr=1e-3, warmup=2, val_sets=3, val_every=4,
                                save_every=1000, log_every=2)
    a, b = tmp_path / "a", tmp_path / "b"
    Pretrainer(spec(), sets, a, progress=False).run()
    assert Pretrainer(spec(), sets, b, progress=False).run(stop_at=6) is None
    assert (b / "state.pt").exists() and not (b / "aggregator.safetensors").exists()
    Pretrainer(spec(), sets, b, progress=False).run()
    ma, _ = load_pretrained(a)
    mb, _ = load_pretrained(b)
    for (k, va), (_, vb) in zip(ma.state_dict().items(), mb.state_dict().items()):
        assert torch.equal(va, vb), k
    assert (a / "metrics.jsonl").read_text() .count("\n") == (b / "metrics.jsonl").read_text().count("\n")
    images, _ = batch_tensors(sets, np.arange(2), ma.n_classes, 14)
    bb = load_backbone(a / "aggregator.safetensors", "even4", device="cpu", precision="fp32")
    assert bb.config.name == "vggt-tiny" and bb.weights_id.startswith("sha256:")
    with torch.no_grad():
        assert torch.equal(bb(images), ma.aggregator(images, bb.layers))
    with pytest.raises(ValueError, match="does not match the vggt-s aggregator layout"):
        load_backbone(a / "aggregator.safetensors", "even4", device="cpu", config="vggt-s")
    from policy.weights_id import checkpoint_input_size
    assert checkpoint_input_size(a / "aggregator.safetensors") == SIZE      # the sets' size, recorded with the weights


def test_init_from_starts_at_that_aggregator_and_old_runs_load_their_patch_head(sets_dir, tmp_path):
    """--init-from: a heads-only run on a saved aggregator keeps it bit for bit (the aggregator is frozen)
    and trains its own depth head; a run saved before the depth_head option (its spec lacks the key) loads
    with the patch head it was trained with; a missing or foreign file is refused in one line."""
    from safetensors.torch import load_file

    from policy.backbones.pretrain_run import PretrainSpec, Pretrainer, load_pretrained, load_sets
    from policy.backbones.pretraining import DepthHead, DPTHead
    sets = load_sets(sets_dir, 4)
    base = tmp_path / "base"
    Pretrainer(PretrainSpec(config="vggt-tiny", steps=3, batch=2, val_sets=0, depth_head="patch", save_every=1000),
               sets, base, progress=False).run()
    agg = base / "aggregator.safetensors"
    heads = tmp_path / "heads"
    Pretrainer(PretrainSpec(config="vggt-tiny", steps=3, batch=2, val_sets=0, freeze_aggregator=True, init_from=str(agg),
                            save_every=1000), sets, heads, progress=False).run()
    a, b = load_file(str(agg)), load_file(str(heads / "aggregator.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    model, spec = load_pretrained(heads)
    assert spec.depth_head == "dpt" and isinstance(model.depth_head, DPTHead)
    saved = torch.load(base / "heads.pt", weights_only=False)
    del saved["spec"]["depth_head"]                          # as a run of before the option wrote it
    torch.save(saved, base / "heads.pt")
    model, spec = load_pretrained(base)
    assert spec.depth_head == "patch" and isinstance(model.depth_head, DepthHead)
    with pytest.raises(FileNotFoundError, match="no such aggregator file"):
        Pretrainer(PretrainSpec(config="vggt-tiny", steps=1, val_sets=0, init_from=str(tmp_path / "none.safetensors")),
                   sets, tmp_path / "x", progress=False).run()
    with pytest.raises(ValueError, match="not a vggt-s aggregator"):
        Pretrainer(PretrainSpec(config="vggt-s", steps=1, val_sets=0, init_from=str(agg)), sets, tmp_path / "y",
                   progress=False).run()


def test_backbone_eval_writes_every_row_and_key(sets_dir, tmp_path):
    """The stage end to end on 2 held-out scenes per task: backbone_eval.json has the model, random-init,
    trivial and oracle rows with the issue's keys, finite; the PNG exists."""
    import json

    from pipeline.backbone_eval import BackboneEvalConfig, run
    from policy.backbones.pretrain_run import PretrainSpec, Pretrainer, load_sets
    run_dir = tmp_path / "backbones" / "tiny"
    Pretrainer(PretrainSpec(config="vggt-tiny", steps=4, batch=2, val_sets=0, log_every=2), load_sets(sets_dir, 4),
               run_dir, progress=False).run()
    out = run(BackboneEvalConfig(backbone=str(run_dir), n=3, workers=1, data=str(sets_dir), artifacts=str(tmp_path),
                                 progress=False))
    r = json.loads(out.read_text())
    keys = ("depth_absrel", "depth_delta1", "rot_err_deg", "trans_err", "seg_acc", "probe_err_cm")
    for row in ("model", "random_init", "trivial"):
        assert all(np.isfinite(r[row][k]) for k in keys), (row, r[row])
    assert np.isfinite(r["oracle"]["probe_err_cm"]) and "untrained" in r["random_init"]["note"]
    assert set(r["model"]["depth_absrel_by_view"]) == {"original", "unseen_left", "unseen_right", "unseen_high"}
    assert (run_dir / "backbone_eval.png").stat().st_size > 10_000 and r["meta"]["scenes"] == 6
    assert all("layout_cm" not in r[row] for row in ("model", "random_init", "trivial"))     # no layout head
    # a run with the layout head: its own held-out centroid error, beside the trivial row's per-class means
    lay_dir = tmp_path / "backbones" / "tiny-layout"
    Pretrainer(PretrainSpec(config="vggt-tiny", steps=4, batch=2, val_sets=0, log_every=2, layout_weight=1.0),
               load_sets(sets_dir, 4), lay_dir, progress=False).run()
    lay = json.loads(run(BackboneEvalConfig(backbone=str(lay_dir), n=3, workers=1, data=str(sets_dir),
                                            artifacts=str(tmp_path), progress=False)).read_text())
    for row in ("model", "trivial"):
        assert 0 < lay[row]["layout_cm_objects"] < 1000 and 0 < lay[row]["layout_cm"] < 1000, (row, lay[row])
    assert lay["model"]["layout_cm"] != lay["trivial"]["layout_cm"]
    # a run with the token point head: its own held-out per-patch and centroid errors, beside the trivial row's
    tp_dir = tmp_path / "backbones" / "tiny-tokpt"
    Pretrainer(PretrainSpec(config="vggt-tiny", steps=4, batch=2, val_sets=0, log_every=2, token_point_weight=1.0),
               load_sets(sets_dir, 4), tp_dir, progress=False).run()
    tp = json.loads(run(BackboneEvalConfig(backbone=str(tp_dir), n=3, workers=1, data=str(sets_dir),
                                           artifacts=str(tmp_path), progress=False)).read_text())
    tkeys = ("token_point_cm", "token_layout_cm_objects", "token_layout_cm_objects_true_share")
    for row in ("model", "trivial"):
        assert all(0 < tp[row][k] < 1000 for k in tkeys), (row, tp[row])
    assert tp["model"]["token_point_cm"] != tp["trivial"]["token_point_cm"]
    assert all("token_point_cm" not in lay[row] for row in ("model", "trivial"))
    # a scene file of another oracle version (the layout of its tokens differs) is made again, the rest kept
    from pipeline.backbone_eval import held_out_scenes, load_scenes
    cfg = BackboneEvalConfig(backbone=str(run_dir), n=3, workers=1, artifacts=str(tmp_path), progress=False)
    paths = held_out_scenes(cfg)
    with np.load(paths[0]) as z:
        old = {**{k: z[k] for k in z.files}, "oracle": z["oracle"][..., :-2], "oracle_version": np.int64(2)}
    np.savez(paths[0], **old)
    kept = paths[1].stat().st_mtime_ns
    scenes = load_scenes(held_out_scenes(cfg))
    assert scenes["oracle"].shape[0] == 6 and paths[1].stat().st_mtime_ns == kept
    with np.load(paths[0]) as z:
        assert z["oracle"].shape == scenes["oracle"].shape[1:]


def test_held_out_scenes_follow_the_pretraining_size(tmp_path):
    """A model pretrained at 154 px is measured on 154 px scenes, in a folder of their own (126 px scenes are
    never reused at another size); the size comes from the data folder's data.json."""
    import json

    from pipeline.backbone_eval import BackboneEvalConfig, data_size, eval_folder, held_out_scenes, load_scenes
    data = tmp_path / "sets"
    data.mkdir()
    assert data_size(data) == 126                          # no data.json: the default
    (data / "data.json").write_text(json.dumps({"size": 154}))
    assert data_size(data) == 154
    cfg = BackboneEvalConfig(backbone="unused", n=1, workers=1, artifacts=str(tmp_path), progress=False)
    paths = held_out_scenes(cfg, 154)
    assert all(p.parent.parent == eval_folder(str(tmp_path), 154) for p in paths) and len(paths) == 2
    assert eval_folder(str(tmp_path), 154).name == "eval_sets_154px" and eval_folder(str(tmp_path), 126).name == "eval_sets"
    scenes = load_scenes(paths)
    assert scenes["rgb"].shape == (2, 4, 154, 154, 3) and scenes["depth"].shape == (2, 4, 154, 154)
    assert scenes["oracle"].shape[-2] == 11 * 11          # one oracle token per 14 px patch of 154 px
    assert np.isclose(scenes["K"][0, 0, 0, 2], 77.0)       # the principal point at the image centre


def test_features_feed_a_pretrained_backbone_the_size_it_learnt_at(tmp_path):
    """A checkpoint's safetensors metadata `image_size` (written by make pretrain-backbone) is make features'
    default input size; --image-size still wins; a checkpoint without it, vggt-1b and random weights keep the
    simulator's 126 px; a broken header or size is a one-line error naming the file."""
    from safetensors.torch import save_file

    from pipeline.features import FeaturesConfig, resolved
    from policy.weights_id import checkpoint_input_size
    w = {"x": torch.zeros(2)}
    at182, plain, bad, junk = (tmp_path / f"{n}.safetensors" for n in ("at182", "plain", "bad", "junk"))
    save_file(w, str(at182), metadata={"image_size": "182", "config": "vggt-s"})
    save_file(w, str(plain), metadata={"config": "vggt-s"})
    save_file(w, str(bad), metadata={"image_size": "180"})
    junk.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00not json at all!")
    size = lambda backbone, **kw: resolved(FeaturesConfig(suite="object", backbone=str(backbone), **kw)).image_size
    assert checkpoint_input_size(at182) == 182 and size(at182) == 182
    assert size(at182, image_size=126) == 126
    for other in (plain, "vggt-1b", "random:vggt-s", tmp_path / "missing.safetensors"):
        assert checkpoint_input_size(other) is None and size(other) == 126
    with pytest.raises(ValueError, match=r"bad.safetensors: metadata image_size='180' is not a positive multiple of 14"):
        size(bad)
    with pytest.raises(ValueError, match=r"junk.safetensors: not a safetensors file"):
        size(junk)


@pytest.mark.parametrize("args, message", [
    (["pretrain-backbone", "--config", "vggt-xl"], "config 'vggt-xl': unknown; valid: vggt-1b, vggt-tiny, vggt-s, vggt-m"),
    (["pretrain-backbone", "--point-weight", "-1"], "point-weight -1.0: a loss weight must be >= 0"),
    (["pretrain-backbone", "--layout-weight", "-2"], "layout-weight -2.0: a loss weight must be >= 0"),
    (["pretrain-backbone", "--token-point-weight", "-1"], "token-point-weight -1.0: a loss weight must be >= 0"),
    (["pretrain-backbone", "--token-point-groups", "objects"], "token-point-groups 'objects': unknown; valid: classes, roles"),
    (["pretrain-backbone", "--layout-width", "0"], "layout-width 0: must be >= 1"),
    (["pretrain-backbone", "--seg-object-weight", "0.5"], "seg-object-weight 0.5: must be >= 1 (1: every patch alike)"),
    (["pretrain-data", "--suites", "robocasa"], "suite 'robocasa': pretraining sets come from LIBERO or CALVIN"),
    (["pretrain-data", "--suites", "object,calvin"], "calvin sets go in a folder of their own"),
    (["pretrain-data", "--held-out", "object"], "held-out 'object': expected suite:i,j"),
    (["pretrain-data", "--size", "128"], "size 128: must be a positive multiple of the patch size 14"),
    (["backbone-eval", "--backbone", "/nonexistent/run"], "backbone /nonexistent/run: no such run folder or file"),
    (["backbone-eval", "--backbone", "{tmp}", "--views", "unseen_left,sideways"], "unknown view 'sideways'"),
    (["backbone-eval", "--backbone", "{tmp}"], "no finished pretraining run"),
])
def test_bad_input_is_one_line(args, message, tmp_path):
    from pipeline.__main__ import main
    import contextlib
    import io
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = main(args + ["--artifacts", str(tmp_path)])
    assert rc == 2 and message in err.getvalue() and len(err.getvalue().strip().splitlines()) == 1, err.getvalue()


def test_missing_data_folder_is_one_line(tmp_path):
    from policy.backbones.pretrain_run import load_sets
    with pytest.raises(FileNotFoundError, match="no sets .*make pretrain-data"):
        load_sets(tmp_path / "nothing")


def test_a_stopped_call_counts_in_the_run_times(sets_dir, tmp_path, monkeypatch):
    """times.json totals every call, the ones a SIGTERM stopped too (the first 1,408 steps of a 3,000-step run were
    missing from its total before)."""
    import json
    import time

    from pipeline.pretrain import PretrainConfig, pretrain
    from policy.backbones import pretrain_run
    from policy.training import TrainingStopped

    def stopped(self, **kw):             # a run that saved its state and was stopped
        self.out.mkdir(parents=True, exist_ok=True)
        time.sleep(0.3)
        raise TrainingStopped("pretraining stopped", 15)

    monkeypatch.setattr(pretrain_run.Pretrainer, "run", stopped)
    cfg = PretrainConfig(suites="object", tasks=3, episodes=2, states=3, stride=20, workers=1, data=str(sets_dir),
                         config="vggt-tiny", steps=4, batch=2, name="t", artifacts=str(tmp_path), progress=False)
    totals = []
    for _ in range(2):
        with pytest.raises(TrainingStopped):
            pretrain(cfg)
        times = json.loads((tmp_path / "backbones" / "t" / "times.json").read_text())
        assert times["train_s_this_call"] >= 0.3
        totals.append(times["train_s_total"])
    assert totals[0] >= 0.3 and totals[1] >= totals[0] + 0.3
