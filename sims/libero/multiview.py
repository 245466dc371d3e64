"""Multi-view sets of LIBERO scenes, the data `make pretrain-backbone` trains a small VGGT on (what a set is,
the held-out cameras and the drawn views: sims/multiview.py; here what is LIBERO's).

    seg    class per pixel: 0 the static scene, 1 the robot, 2 + i the i-th LIBERO object category
           (`categories()`; 85 categories, fixtures included)

States come from a scene drawn with the wide placement (sims/libero/placement.py) and from the scripted
expert's episode from it (sims/libero/expert/), every `stride` steps, so the arm, grasped objects and open
drawers appear. Everything is a function of (task, seed): `episode_sets`.
"""
from __future__ import annotations

import numpy as np

from common.conventions import MOVABLE_CAMERA
from sims.multiview import (DRAW_DIST, DRAW_ELEV, DRAW_TURN, DRAW_YAW, MIN_ANGLE_DEG, WRIST, ViewSet,
                            angular_distance, camera_angles, check_camera_held_out, draw_views, evaluation_views,
                            expert_states, reference_angles, stack_views)
from sims.multiview import episode_sets as _episode_sets
from sims.views import ADAPT3R

WRIST_CAMERA = "robot0_eye_in_hand"
PLACEMENT_TRIES = 10


def categories() -> tuple[str, ...]:
    """Class names of the segmentation labels: scene, robot, then LIBERO's object categories (sorted)."""
    from libero.libero.envs.objects import OBJECTS_DICT
    return ("scene", "robot", *sorted(OBJECTS_DICT))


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


def render_set(env, state: np.ndarray, views: list, size: int) -> ViewSet:
    """One multi-view set of the flat simulator `state`: `views` holds `View`s or names of the agentview
    camera, and WRIST for the wrist camera. The env's view is restored afterwards."""
    if env.image_size != size:
        raise ValueError(f"render_set: the env renders {env.image_size} px, the set asks for {size} px; "
                         f"build the env with image_size={size}")
    before = env.view
    out = []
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
            seg = np.where(g.geoms >= 0, classes[np.clip(g.geoms, 0, None)], 0)
            out.append((img, g.depth, seg, g.camera.K, g.camera.world_from_camera, v if isinstance(v, str) else v.name))
    finally:
        env.set_view(before)
    return stack_views(out)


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
    return expert_states(env, expert, obs, env.sim_state, n_states, stride, max_steps)


def episode_sets(env, seed: int, n_states: int, stride: int, n_views: int, size: int,
                 reference: dict | None = None) -> list[ViewSet]:
    """Every set of one episode (sims/multiview.py), a pure function of (task, seed)."""
    return _episode_sets(env, seed, n_states, stride, n_views, size, episode_states, render_set, reference)


__all__ = ["ADAPT3R", "DRAW_DIST", "DRAW_ELEV", "DRAW_TURN", "DRAW_YAW", "MIN_ANGLE_DEG", "WRIST", "ViewSet",
           "angular_distance", "camera_angles", "categories", "check_camera_held_out", "draw_views", "episode_sets",
           "episode_states", "evaluation_views", "geom_classes", "reference_angles", "render_set"]
