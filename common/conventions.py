"""Conventions shared by every stage. Each one lives here and nowhere else.

* Image orientation: MuJoCo/robosuite render OpenGL-style, bottom row first, and the official LIBERO
  HDF5 files store images that way (`macros_image_convention = "opengl"`). The project works with
  *upright* images (row 0 = top of the picture) everywhere; `upright()` is the one flip, applied when
  images leave the simulator and when they are read from / written to an "opengl" HDF5 file.
* Camera / view order: agentview first, wrist second (VGGT treats frame 0 as the reference frame).
* Proprioception: 8-D = end-effector position (3) + end-effector orientation as axis-angle (3) +
  gripper finger qpos (2), exactly the `ee_states` + `gripper_states` of the public datasets.
* Action: 7-D in [-1, 1], OSC_POSE deltas (xyz, axis-angle) + gripper (-1 open, +1 close).
* Placement seeds: demos below EVAL_SEED_START, evaluations from it (held-out initial scenes).
"""
from __future__ import annotations

import numpy as np

# (simulator camera name, official HDF5 obs key, short name), in the one fixed view order.
CAMERAS = (
    ("agentview", "agentview_rgb", "agentview"),
    ("robot0_eye_in_hand", "eye_in_hand_rgb", "wrist"),
)
CAMERA_NAMES = tuple(c[0] for c in CAMERAS)
HDF5_IMAGE_KEYS = tuple(c[1] for c in CAMERAS)
VIEW_ORDER = tuple(c[2] for c in CAMERAS)
HDF5_IMAGE_KEY = dict(zip(VIEW_ORDER, HDF5_IMAGE_KEYS))   # short name -> obs/<key> in LIBERO's HDF5 files
MOVABLE_CAMERA = "agentview"  # only this camera moves with a view; the wrist camera never does

# Placement seeds (sampled / wide scenes, sims/libero/placement.py): demo try k uses seed k, below this;
# evaluation seeds start here, so an evaluation never starts from a training demo's scene.
EVAL_SEED_START = 100_000

IMAGE_CONVENTION = "opengl"  # how robosuite renders and how LIBERO files store images
PROPRIO_DIM = 8
ACTION_DIM = 7
GRIPPER_OPEN = -1.0
SETTLE_ACTION = np.array([0, 0, 0, 0, 0, 0, GRIPPER_OPEN], dtype=np.float64)


def upright(images: np.ndarray, convention: str = IMAGE_CONVENTION) -> np.ndarray:
    """Convert image(s) `[..., H, W, 3]` between the stored/rendered convention and upright.

    The flip is its own inverse, so the same call turns upright images back into "opengl" ones for
    writing. Returns a contiguous copy.
    """
    if convention == "opencv":
        return np.ascontiguousarray(images)
    if convention != "opengl":
        raise ValueError(f"unknown image convention {convention!r}; valid: 'opengl', 'opencv'")
    return np.ascontiguousarray(images[..., ::-1, :, :])


# LeRobot's LIBERO conversions (lerobot/libero, HuggingFaceVLA/libero) hold LIBERO's raw ("opengl") renders
# rotated 180 degrees; `rot180` converts between the two (its own inverse); make export writes the same.
def rot180(images: np.ndarray) -> np.ndarray:
    """Rotate image(s) `[..., H, W, 3]` by 180 degrees (both axes flipped); a contiguous copy."""
    return np.ascontiguousarray(images[..., ::-1, ::-1, :])


def quat_xyzw_to_axis_angle(quat: np.ndarray) -> np.ndarray:
    """Quaternion(s) `[..., 4]` in robosuite's (x, y, z, w) order -> axis-angle `[..., 3]`.

    Same result as robosuite's `quat2axisangle` (which the public datasets used: no sign
    normalisation, so w < 0 gives an angle above pi), batched.
    """
    q = np.asarray(quat, dtype=np.float64)
    w = np.clip(q[..., 3], -1.0, 1.0)
    den = np.sqrt(np.maximum(1.0 - w * w, 0.0))
    angle = 2.0 * np.arccos(w)
    safe = den > 1e-12
    scale = np.where(safe, angle / np.where(safe, den, 1.0), 0.0)
    return q[..., :3] * scale[..., None]


def proprio_from_parts(eef_pos: np.ndarray, eef_quat_xyzw: np.ndarray, gripper_qpos: np.ndarray) -> np.ndarray:
    """8-D proprio `[..., 8]` = eef pos (3) + eef axis-angle (3) + gripper qpos (2), float32."""
    aa = quat_xyzw_to_axis_angle(eef_quat_xyzw)
    return np.concatenate([eef_pos, aa, gripper_qpos], axis=-1).astype(np.float32)
