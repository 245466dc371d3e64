"""Multi-view sets of LIBERO scenes, the data `make pretrain-backbone` trains a small VGGT on.

A **set** is S views of one simulator state, rendered at `size` px: view 0 the agentview camera at
its default pose (`original`), view 1 the wrist camera, views 2.. the agentview camera moved to views
drawn from the parametric orbit family around the table (`draw_views`). Each view carries what VGGT's
objectives need, exact from the simulator:

    rgb    [S, H, W, 3] uint8   the image (upright)
    depth  [S, H, W]    float16 metres along the optical axis (OpenCV camera z), clipped at 8 m
    seg    [S, H, W]    uint8   class per pixel: 0 the static scene, 1 the robot, 2 + i the i-th LIBERO
                                object category (`categories()`; 85 categories, fixtures included)
    K      [S, 3, 3]    float32 intrinsics (pixel centres at +0.5)
    T      [S, 4, 4]    float32 world_from_camera (OpenCV axes: x right, y down, z forward)

**Held-out cameras.** No drawn camera lies within MIN_ANGLE_DEG in azimuth AND elevation (about the
view pivot, where the default optical axis meets the table) of a named evaluation view other than
`original` (the family's unseen views and the Adapt3R presets): `check_camera_held_out` measures the
angles from the camera poses themselves, so it holds for offset views too.

States come from a scene drawn with the wide placement (sims/libero/placement.py) and from the scripted
expert's episode from it (sims/libero/expert/), every `stride` steps, so the arm, grasped objects and open
drawers appear. Everything is a function of (task, seed): `episode_sets`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.conventions import MOVABLE_CAMERA
from sims.views import ADAPT3R, View, named_views

MIN_ANGLE_DEG = 10.0
WRIST = "wrist"
WRIST_CAMERA = "robot0_eye_in_hand"
# The family the extra cameras are drawn from: an orbit about the pivot, then a small in-place turn.
DRAW_YAW = (-75.0, 75.0)
DRAW_ELEV = (-15.0, 35.0)
DRAW_DIST = (0.8, 1.3)
DRAW_TURN = 5.0
PLACEMENT_TRIES = 10


def categories() -> tuple[str, ...]:
    """Class names of the segmentation labels: scene, robot, then LIBERO's object categories (sorted)."""
    from libero.libero.envs.objects import OBJECTS_DICT
    return ("scene", "robot", *sorted(OBJECTS_DICT))


def evaluation_views(family: str) -> list[str]:
    """The named views a pretraining camera must stay away from: every named view but `original`."""
    return [v for v in named_views(family) if v != "original"]


def camera_angles(env, view: View | str) -> tuple[float, float]:
    """(azimuth, elevation) in degrees of the agentview camera at `view`, seen from the view pivot."""
    env.set_view(view)
    d = env._camera_default
    pos, _ = env.view.pose(d.pos, d.quat, d.pivot)
    v = np.asarray(pos) - d.pivot
    return math.degrees(math.atan2(v[1], v[0])), math.degrees(math.asin(v[2] / np.linalg.norm(v)))


def angular_distance(a: tuple[float, float], b: tuple[float, float]) -> tuple[float, float]:
    daz = abs((a[0] - b[0] + 180.0) % 360.0 - 180.0)
    return daz, abs(a[1] - b[1])


def check_camera_held_out(env, view: View, reference: dict[str, tuple[float, float]]) -> str | None:
    """The evaluation view `view` comes within MIN_ANGLE_DEG of (in azimuth and elevation), or None."""
    ang = camera_angles(env, view)
    for name, ref in reference.items():
        daz, delev = angular_distance(ang, ref)
        if daz < MIN_ANGLE_DEG and delev < MIN_ANGLE_DEG:
            return name
    return None


def reference_angles(env) -> dict[str, tuple[float, float]]:
    """{evaluation view: its (azimuth, elevation)} for the env's scene family (the view is restored)."""
    before = env.view
    try:
        return {name: camera_angles(env, name) for name in evaluation_views(env.family)}
    finally:
        env.set_view(before)


def draw_views(env, rng: np.random.Generator, n: int, reference: dict | None = None, tries: int = 500) -> list[View]:
    """`n` agentview views from the orbit family, none within MIN_ANGLE_DEG of an evaluation view."""
    reference = reference_angles(env) if reference is None else reference
    before = env.view
    out = []
    try:
        for _ in range(tries):
            if len(out) == n:
                break
            yaw, elev = rng.uniform(*DRAW_YAW), rng.uniform(*DRAW_ELEV)
            dist, pan, tilt = rng.uniform(*DRAW_DIST), rng.uniform(-DRAW_TURN, DRAW_TURN), rng.uniform(-DRAW_TURN, DRAW_TURN)
            v = View(f"yaw={yaw:.2f},elev={elev:.2f},dist={dist:.3f},pan={pan:.2f},tilt={tilt:.2f}",
                     yaw=round(yaw, 2), elev=round(elev, 2), dist=round(dist, 3), pan=round(pan, 2), tilt=round(tilt, 2))
            try:
                if check_camera_held_out(env, v, reference) is None:
                    out.append(v)
            except ValueError:      # an elevation outside (-90, 90): not a camera
                continue
    finally:
        env.set_view(before)
    if len(out) < n:
        raise RuntimeError(f"draw_views: only {len(out)} of {n} cameras in {tries} draws")
    return out


def geom_classes(env) -> np.ndarray:
    """Segmentation class (see the module docstring) of every geom of the env's current model."""
    m = env.sim.model._model
    cache = getattr(env, "_geom_classes", None)
    if cache is not None and cache[0] is m:
        return cache[1]
    names = categories()
    index = {c: i for i, c in enumerate(names)}
    inner = env._env.env
    owner = {}
    for o in (*inner.objects_dict.values(), *inner.fixtures_dict.values()):
        cat = getattr(o, "category_name", None)
        if cat in index:
            owner[o.root_body] = index[cat]
    from sims.libero.env import ROBOT_ROOTS, geom_roots
    out = np.zeros(m.ngeom, dtype=np.uint8)
    for g, root in enumerate(geom_roots(m)):
        if root in owner:
            out[g] = owner[root]
        elif root.startswith(ROBOT_ROOTS):
            out[g] = 1
    env._geom_classes = (m, out)
    return out


@dataclass
class ViewSet:
    rgb: np.ndarray
    depth: np.ndarray
    seg: np.ndarray
    K: np.ndarray
    T: np.ndarray
    views: list[str]


def render_set(env, state: np.ndarray, views: list, size: int) -> ViewSet:
    """One multi-view set of the flat simulator `state`: `views` holds `View`s or names of the agentview
    camera, and WRIST for the wrist camera. The env's view is restored afterwards."""
    if env.image_size != size:
        raise ValueError(f"render_set: the env renders {env.image_size} px, the set asks for {size} px; "
                         f"build the env with image_size={size}")
    before = env.view
    rgb, depth, seg, K, T, names = [], [], [], [], [], []
    try:
        for v in views:
            cam = WRIST_CAMERA if v == WRIST else MOVABLE_CAMERA
            if v != WRIST:
                env.set_view(v)
            env.sim.set_state_from_flattened(np.asarray(state, dtype=np.float64))
            env.sim.forward()
            img = env._render(cam)
            (g,) = env._geometry(size, cameras=(cam,), geoms=True)
            classes = geom_classes(env)
            rgb.append(img)
            depth.append(g.depth.astype(np.float16))
            seg.append(np.where(g.geoms >= 0, classes[np.clip(g.geoms, 0, None)], 0).astype(np.uint8))
            K.append(g.camera.K.astype(np.float32))
            T.append(g.camera.world_from_camera.astype(np.float32))
            names.append(v if isinstance(v, str) else v.name)
    finally:
        env.set_view(before)
    return ViewSet(np.stack(rgb), np.stack(depth), np.stack(seg), np.stack(K), np.stack(T), names)


def episode_states(env, seed: int, n_states: int, stride: int, max_steps: int = 400) -> list[np.ndarray]:
    """Flat states of one episode: the wide-placement scene of `seed`, then the scripted expert's
    episode from it every `stride` steps (fewer when it ends early), `n_states` in all at most."""
    from sims.libero.expert import Expert, reset_env
    from sims.libero.placement import PlacementError, sample_placement
    for k in range(PLACEMENT_TRIES):      # a crowded scene may have no wide layout for a seed: the next seed
        try:
            p = sample_placement(env, "wide", seed + k)
            break
        except PlacementError:
            if k == PLACEMENT_TRIES - 1:
                raise
    obs = reset_env(env, p.state, p.seed)
    expert = Expert(env)
    expert.reset()
    states = [env.sim_state().copy()]
    for step in range(1, max_steps + 1):
        if len(states) >= n_states:
            break
        obs, success, done = env.step(expert.act(obs))
        if step % stride == 0:
            states.append(env.sim_state().copy())
        if success or done or expert.failure is not None:
            break
    return states


def episode_sets(env, seed: int, n_states: int, stride: int, n_views: int, size: int,
                 reference: dict | None = None) -> list[ViewSet]:
    """Every set of one episode (module docstring), a pure function of (task, seed)."""
    rng = np.random.default_rng([seed, 7])
    reference = reference_angles(env) if reference is None else reference
    sets = []
    for state in episode_states(env, seed, n_states, stride):
        extra = draw_views(env, rng, max(0, n_views - 2), reference)
        sets.append(render_set(env, state, ["original", WRIST, *extra][:n_views], size))
    return sets


__all__ = ["ADAPT3R", "MIN_ANGLE_DEG", "WRIST", "ViewSet", "camera_angles", "categories", "check_camera_held_out",
           "draw_views", "episode_sets", "episode_states", "evaluation_views", "geom_classes", "reference_angles",
           "render_set"]
