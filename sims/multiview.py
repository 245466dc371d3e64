"""Multi-view sets of simulator scenes, the data `make pretrain-backbone` trains a small VGGT on: what every
simulator shares. A simulator's own module (`sims/libero/multiview.py`, `sims/calvin/multiview.py`) says how
a state is rendered (`render_set`), which states an episode visits (`episode_states`) and its classes.

A **set** is S views of one simulator state, rendered at `size` px: view 0 the agentview camera at its
default pose (`original`), view 1 the wrist camera, views 2.. the agentview camera moved to views drawn from
the parametric orbit family around the work surface (`draw_views`). Each view carries what VGGT's objectives
need, exact from the simulator:

    rgb    [S, H, W, 3] uint8   the image (upright)
    depth  [S, H, W]    float16 metres along the optical axis (OpenCV camera z), clipped at 8 m
    seg    [S, H, W]    uint8   class per pixel: 0 the static scene, 1 the robot, 2 + i the i-th object class
                                of the simulator (its `categories()`)
    K      [S, 3, 3]    float32 intrinsics (pixel centres at +0.5)
    T      [S, 4, 4]    float32 world_from_camera (OpenCV axes: x right, y down, z forward)

**Held-out cameras.** No drawn camera lies within MIN_ANGLE_DEG in azimuth AND elevation (about the view
pivot, where the default optical axis meets the work surface) of a named evaluation view other than
`original` (the family's unseen views and the Adapt3R presets): `check_camera_held_out` measures the angles
from the camera poses themselves, so it holds for offset views too. An env here has `set_view`, `view`,
`family` and `camera_default` (its agentview camera's default `pos`, `quat` (MuJoCo's) and `pivot`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from sims.views import View, named_views

MIN_ANGLE_DEG = 10.0
WRIST = "wrist"
# The family the extra cameras are drawn from: an orbit about the pivot, then a small in-place turn.
DRAW_YAW = (-75.0, 75.0)
DRAW_ELEV = (-15.0, 35.0)
DRAW_DIST = (0.8, 1.3)
DRAW_TURN = 5.0


def evaluation_views(family: str) -> list[str]:
    """The named views a pretraining camera must stay away from: every named view but `original`."""
    return [v for v in named_views(family) if v != "original"]


def camera_angles(env, view: View | str) -> tuple[float, float]:
    """(azimuth, elevation) in degrees of the agentview camera at `view`, seen from the view pivot."""
    env.set_view(view)
    d = env.camera_default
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


@dataclass
class ViewSet:
    rgb: np.ndarray
    depth: np.ndarray
    seg: np.ndarray
    K: np.ndarray
    T: np.ndarray
    views: list[str]


def stack_views(views: list) -> ViewSet:
    """A ViewSet of per-view (rgb, depth, seg, K, T, name) tuples, in the dtypes above."""
    rgb, depth, seg, K, T, names = zip(*views)
    return ViewSet(np.stack(rgb).astype(np.uint8), np.stack(depth).astype(np.float16), np.stack(seg).astype(np.uint8),
                   np.stack(K).astype(np.float32), np.stack(T).astype(np.float32), list(names))


def expert_states(env, expert, obs: dict, state, n_states: int, stride: int, max_steps: int) -> list[np.ndarray]:
    """The reset scene's flat state (`state()`), then the scripted `expert`'s episode from `obs` every `stride`
    steps until it succeeds, ends or fails, `n_states` in all at most."""
    states = [state().copy()]
    for step in range(1, max_steps + 1):
        if len(states) >= n_states:
            break
        obs, success, done = env.step(expert.act(obs))
        if step % stride == 0:
            states.append(state().copy())
        if success or done or expert.failure is not None:
            break
    return states


def episode_sets(env, seed: int, n_states: int, stride: int, n_views: int, size: int,
                 states: Callable, render: Callable, reference: dict | None = None) -> list[ViewSet]:
    """Every set of one episode, a pure function of (task, seed): `states(env, seed, n_states, stride)` the
    episode's flat states, `render(env, state, views, size)` one set (the simulator module's functions)."""
    rng = np.random.default_rng([seed, 7])
    reference = reference_angles(env) if reference is None else reference
    sets = []
    for state in states(env, seed, n_states, stride):
        extra = draw_views(env, rng, max(0, n_views - 2), reference)
        sets.append(render(env, state, ["original", WRIST, *extra][:n_views], size))
    return sets
