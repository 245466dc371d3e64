"""What a camera sees as geometry, the same for every simulator: metric depth, a role per pixel, the camera.

Each environment (LiberoEnv, CalvinEnv) built with `geometry=S` adds `obs["geometry"]`: one `Geometry`
per view in VIEW_ORDER, rendered at S x S pixels (upright, like the images), from the same state as
the rest of the observation; `env.render_geometry(state, S)` does the same for a stored state (no
physics step), which is how `make features BACKBONE=oracle` re-renders demos. The oracle backbone
(policy/backbones/oracle.py) turns these into tokens; nothing here knows about tokens.

Roles: every pixel is labelled with what it belongs to, by a fixed code per kind of scene part:
the task's target object (the first of its objects of interest), its container or goal fixture (the
second, when there is one), the robot (arm and gripper), every other movable object, and the static
scene (table, floor, walls, fixtures that are not of interest). LIBERO reads them from MuJoCo's
segmentation render (geom -> root body -> object name); CALVIN from PyBullet's segmentation mask
(body and link ids).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sims.views import CameraInfo

ROLES = ("scene", "robot", "target", "container", "other")   # code = index
ROLE_CODE = {name: i for i, name in enumerate(ROLES)}
MAX_DEPTH_M = 8.0   # farther pixels (sky, far walls) are clipped here (CALVIN's static camera is 4.1 m away)


@dataclass(frozen=True)
class Geometry:
    """One camera's geometry at one moment: `depth` [S, S] float32, metres along the optical axis (the
    camera-frame z, OpenCV convention), clipped to MAX_DEPTH_M; `roles` [S, S] uint8 codes of ROLES;
    `camera`: its intrinsics and pose at this size (CameraInfo: upright pixels, K, world_from_camera);
    `geoms` [S, S] int32 (LIBERO, when asked for: the multi-view pretraining sets of sims/libero/multiview.py):
    the MuJoCo geom id under each pixel, -1 where none; `hand` (3,) the world position (metres) of the
    gripper's grasp point at that moment (LIBERO: the end-effector site, the proprio's eef position;
    CALVIN: the TCP), the same for every camera of the moment."""
    depth: np.ndarray
    roles: np.ndarray
    camera: CameraInfo
    geoms: np.ndarray | None = None
    hand: np.ndarray | None = None

    def __post_init__(self):
        s = self.depth.shape
        if self.depth.ndim != 2 or self.roles.shape != s or (self.camera.height, self.camera.width) != s:
            raise ValueError(f"geometry: depth {self.depth.shape}, roles {self.roles.shape} and camera "
                             f"{self.camera.height}x{self.camera.width} must agree")

    def world_points(self) -> np.ndarray:
        """[S, S, 3] world coordinates (metres) of every pixel's surface point: the pixel centre lifted
        with its depth through K, then the camera's pose."""
        return lift(self.depth, self.camera)


def lift(depth: np.ndarray, camera: CameraInfo) -> np.ndarray:
    """Pixel centres (u + 0.5, v + 0.5) of upright images at metric camera-z `depth` [H, W] -> world [H, W, 3]."""
    H, W = depth.shape
    K = camera.K
    u = np.arange(W, dtype=np.float64) + 0.5
    v = np.arange(H, dtype=np.float64) + 0.5
    x = (u[None, :] - K[0, 2]) / K[0, 0] * depth
    y = (v[:, None] - K[1, 2]) / K[1, 1] * depth
    pc = np.stack([x, y, depth.astype(np.float64)], axis=-1)          # camera frame, OpenCV axes
    T = camera.world_from_camera
    return pc @ T[:3, :3].T + T[:3, 3]


def gl_depth_to_metric(z: np.ndarray, near: float, far: float) -> np.ndarray:
    """An OpenGL depth buffer in [0, 1] (perspective projection with planes near, far) -> metres along the axis."""
    z = np.asarray(z, dtype=np.float64)
    return near * far / (far - z * (far - near))


def finish_depth(depth_m: np.ndarray) -> np.ndarray:
    return np.minimum(depth_m, MAX_DEPTH_M).astype(np.float32)


def owner_of(name: str, owners) -> str | None:
    """The scene part a task's object-of-interest name refers to: itself, or the longest owner name it
    starts with (LIBERO names regions of fixtures, e.g. `wooden_cabinet_1_middle_region`)."""
    best = None
    for owner in owners:
        if (name == owner or name.startswith(owner + "_")) and (best is None or len(owner) > len(best)):
            best = owner
    return best


def interest_roles(objects_of_interest, owners) -> dict[str, int]:
    """{owner: role} of the task's objects of interest: the last is the container when there are several
    (LIBERO-Object's basket, LIBERO-Long's basket after two targets), every other one a target."""
    names = [owner_of(n, owners) for n in objects_of_interest]
    names = [n for n in names if n is not None]
    roles = {}
    for i, n in enumerate(names):
        role = "container" if len(names) > 1 and i == len(names) - 1 else "target"
        roles.setdefault(n, ROLE_CODE[role])
    return roles
