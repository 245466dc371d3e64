"""Multi-view sets of CALVIN env D scenes for `make pretrain-data SUITES=calvin` (what a set is, the held-out
cameras and the drawn views: sims/multiview.py; here what is CALVIN's).

    seg    class per pixel (`categories()`): 0 the static scene (the table's body and plank, the floor), 1 the
           robot, then the three blocks and the table's six moving or lit parts (button, switch, slide, drawer,
           LED, light bulb), each a class of its own

Every CALVIN task plays in the same scene (env D): a task changes which fixture its `wide` placement spreads
and what the scripted expert does. States: the task's `wide` initial scene (sims/calvin/env.py), then the
scripted expert's episode from it (sims/calvin/expert.py) every `stride` steps. Everything is a function of
(task, seed): `episode_sets`. PyBullet's TinyRenderer renders the RGB, depth and segmentation of a view in one
call, at the set's size for both cameras.
"""
from __future__ import annotations

import numpy as np

from sims.multiview import MIN_ANGLE_DEG, WRIST, ViewSet, expert_states, stack_views
from sims.multiview import episode_sets as _episode_sets

BLOCK_CLASSES = ("block_blue", "block_pink", "block_red")
TABLE_PARTS = ("button", "switch", "slide", "drawer", "led", "light")   # the table's `<part>_link`s


def categories() -> tuple[str, ...]:
    """Class names of the segmentation labels: scene, robot, the blocks, the table's parts."""
    return ("scene", "robot", *BLOCK_CLASSES, *TABLE_PARTS)


def classes(env, seg: np.ndarray) -> np.ndarray:
    """PyBullet's segmentation (uid + (link + 1) << 24, -1 for nothing) -> class ids of `categories()`."""
    from sims.calvin.env import segmentation_ids
    index = {c: i for i, c in enumerate(categories())}
    uid, link = segmentation_ids(seg)
    out = np.zeros(seg.shape, dtype=np.uint8)
    out[uid == env.robot.robot_uid] = index["robot"]
    for o in env.scene.movable_objects:
        out[uid == o.uid] = index[o.name]
    links = env._env.get_info()["scene_info"]["fixed_objects"]["table"]["links"]
    for part in TABLE_PARTS:
        out[(uid == env.table_uid) & (link == links[f"{part}_link"])] = index[part]
    return out


def render_set(env, state: np.ndarray, views: list, size: int) -> ViewSet:
    """One multi-view set of the 47-D `state`: `views` holds `View`s or names of the static camera, and WRIST
    for the gripper camera. The env's view is restored afterwards."""
    before = env.view
    env._set_state(state)
    cam_pose = env._read()[1]
    out = []
    try:
        for v in views:
            if v != WRIST:
                env.set_view(v)
            ((rgb, depth, seg, info),) = env.camera_images(size, cam_pose, ("wrist",) if v == WRIST else ("agentview",))
            out.append((rgb, depth, classes(env, seg), info.K, info.world_from_camera, v if isinstance(v, str) else v.name))
    finally:
        env.set_view(before)
    return stack_views(out)


def episode_states(env, seed: int, n_states: int, stride: int, max_steps: int = 360) -> list[np.ndarray]:
    """47-D states of one episode: the task's `wide` scene of `seed`, then the scripted expert's episode from
    it every `stride` steps (fewer when it ends early), `n_states` in all at most."""
    from sims.calvin.expert import CalvinExpert
    obs = env.reset(env.initial_state(seed, placement="wide"))
    expert = CalvinExpert(env)
    expert.reset()
    return expert_states(env, expert, obs, env.get_state, n_states, stride, max_steps)


def episode_sets(env, seed: int, n_states: int, stride: int, n_views: int, size: int,
                 reference: dict | None = None) -> list[ViewSet]:
    """Every set of one episode (sims/multiview.py), a pure function of (task, seed)."""
    return _episode_sets(env, seed, n_states, stride, n_views, size, episode_states, render_set, reference)


__all__ = ["MIN_ANGLE_DEG", "WRIST", "ViewSet", "categories", "classes", "episode_sets", "episode_states", "render_set"]
