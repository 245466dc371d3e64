"""The LIBERO expert's geometry constants, rotation helpers and `Motion`: robot state and the motion
primitives every skill uses (servo, move, carry, wait, close / open the gripper)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.conventions import GRIPPER_OPEN
from sims.libero.bddl_goals import Goal

GRIP_CLOSE = 1.0

# Gripper geometry (Panda, robosuite), relative to the end-effector site `robot0_eef_pos`.
FINGER_BELOW_EEF = 0.012   # finger tips reach this far below the eef site
PALM_ABOVE_EEF = 0.03      # the palm's underside is this far above it
# Footprint in the gripper frame (a: along the closing axis, b: across it), measured on the model.
PALM_A, PALM_B = (-0.10, 0.10), (-0.03, 0.037)
FINGER_A = (0.039, 0.065)  # open fingers, either side of the centre
FINGER_B = 0.01
MAX_OPENING = 0.075        # usable finger opening (m)

# Controller gains (tuned on the OSC_POSE controller LIBERO uses: ~1.1 cm/step at action 1.0).
KP, KD = 40.0, 40.0        # position: action = KP * error - KD * velocity(m/step)
KR = 1.0 / 0.065           # rotation: full action for 0.065 rad error (~ one step of rotation)
# Far from the base the arm cannot hold the hand vertical (elbow at its limit): lean the hand's top
# back toward the robot by up to TILT_MAX, starting at TILT_FROM metres (horizontal, base to target).
TILT_FROM, TILT_GAIN, TILT_MAX = 0.62, 2.0, 0.4
# Pushing a drawer shut: the hand's approach axis tipped this far (rad) from straight down toward the
# push, finger tips on the drawer front (keeps the forearm off the cabinet top, adds reach).
PUSH_LEAN = 0.8
# Pushing a dish from inside: the finger tips are commanded this far (m) below its floor, so the hand
# presses down and does not ride up the inner slope of the rim.
PUSH_PRESS = 0.015


# ---- small rotation helpers ------------------------------------------------------------------
def _quat_xyzw_to_mat(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _mat_to_axis_angle(R: np.ndarray) -> np.ndarray:
    cos = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    if np.pi - angle < 1e-4:  # 180 deg: axis from the symmetric part
        axis = np.sqrt(np.maximum((np.diag(R) + 1) / 2, 0))
        i = int(np.argmax(axis))
        axis[(i + 1) % 3] *= np.sign(R[i, (i + 1) % 3] + 1e-12)
        axis[(i + 2) % 3] *= np.sign(R[i, (i + 2) % 3] + 1e-12)
        return axis / np.linalg.norm(axis) * angle
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * np.sin(angle))
    return axis * angle


def _axis_angle_to_mat(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


R_DOWN = np.diag([1.0, -1.0, -1.0])  # gripper pointing down, fingers closing along world y (yaw 0)


def _wrap_half_pi(a: float) -> float:
    """Angle modulo pi into (-pi/2, pi/2]: a parallel gripper is symmetric under a half turn."""
    return float((a + np.pi / 2) % np.pi - np.pi / 2)


@dataclass
class Grasp:
    pos: np.ndarray        # eef target at the grasp
    yaw: float             # gripper yaw (closing axis = world direction (-sin yaw, cos yaw))
    kind: str              # "across" (fingers span the object) or "rim" (one finger inside a wall)
    side: np.ndarray | None = None   # rim: unit xy direction from the container's centre to the grasp



class Motion:
    """Robot state and motion primitives (generators of 7-D actions); `Expert` mixes them in."""

    # ---- robot state ------------------------------------------------------------------------
    @property
    def raw(self) -> dict:
        return self.env.raw_obs

    @property
    def eef(self) -> np.ndarray:
        return np.array(self.raw["robot0_eef_pos"], np.float64)

    @property
    def eef_rot(self) -> np.ndarray:
        return _quat_xyzw_to_mat(np.asarray(self.raw["robot0_eef_quat"], np.float64))

    @property
    def eef_yaw(self) -> float:
        R = self.eef_rot @ R_DOWN.T
        return float(np.arctan2(R[1, 0], R[0, 0]))

    @property
    def opening(self) -> float:
        q = self.raw["robot0_gripper_qpos"]
        return float(q[0] - q[1])

    def _settled(self, goal: Goal, steps: int = 5):
        """Hold still up to `steps` steps until the goal holds (the scene settles after a release or a
        push); returns whether it does."""
        for _ in range(steps):
            if self.scene.holds(goal):
                return True
            yield self._hold()
        return self.scene.holds(goal)

    def _hold(self) -> np.ndarray:
        return np.r_[np.zeros(6), self._grip]

    _grip = GRIPPER_OPEN

    # ---- motion primitives ------------------------------------------------------------------
    def _servo(self, target: np.ndarray, yaw, grip: float, speed: float = 1.0) -> np.ndarray:
        """One action toward eef position `target` and orientation `yaw` (hand pointing down, this
        yaw; None = keep the current one; or a full 3x3 world rotation)."""
        p = self.eef
        v = np.zeros(3) if self._prev_pos is None else p - self._prev_pos
        self._prev_pos = p
        a = KP * (target - p) - KD * v
        n = np.abs(a).max()
        if n > speed:
            a = a * speed / n
        if isinstance(yaw, np.ndarray) and yaw.shape == (3, 3):
            R = yaw
        else:
            R = self._target_rot(target, self.eef_yaw if yaw is None else yaw)
        err = _mat_to_axis_angle(R @ self.eef_rot.T)
        r = np.clip(KR * err, -1, 1)
        self._grip = grip
        return np.r_[a, r, grip]

    def _target_rot(self, target: np.ndarray, yaw: float) -> np.ndarray:
        R = _rot_z(yaw) @ R_DOWN
        radial = self.eef[:2] - self.base_xy   # from where the hand is: the lean grows smoothly
        dist = float(np.linalg.norm(radial))
        tilt = float(np.clip(TILT_GAIN * (dist - TILT_FROM), 0.0, TILT_MAX))
        if tilt <= 0:
            return R
        r = radial / dist
        # rotating about z x r tips the approach direction (-z) outward, away from the base
        return _axis_angle_to_mat(np.r_[-r[1], r[0], 0.0], -tilt) @ R

    @property
    def base_xy(self) -> np.ndarray:
        m = self.env.sim.model
        return np.array(self.env.sim.data.body_xpos[m.body_name2id("robot0_base")][:2])

    def move(self, target, grip: float, yaw: float | None = None, tol: float = 0.006, speed: float = 1.0,
             max_steps: int = 120, stall: bool = True):
        """Servo the eef to `target` (and yaw). Returns True within tol (position) and 0.05 rad (yaw),
        False after max_steps or, with `stall`, when the hand has stopped short (blocked)."""
        target = np.asarray(target, np.float64)
        trail = []
        for _ in range(max_steps):
            if yaw is None:
                yaw_err = 0.0
            elif isinstance(yaw, np.ndarray):
                yaw_err = float(np.linalg.norm(_mat_to_axis_angle(yaw @ self.eef_rot.T)))
            else:
                yaw_err = abs(_wrap_half_pi(yaw - self.eef_yaw))
            if np.linalg.norm(target - self.eef) < tol and yaw_err < 0.05:
                return True
            if stall and self._stalled(trail):
                self._note(f"stalled {1000 * np.linalg.norm(target - self.eef):.0f} mm short of {np.round(target, 3)}")
                return False
            yield self._servo(target, yaw, grip, speed)
        return False

    def _stalled(self, trail: list, window: int = 10, eps: float = 0.0015) -> bool:
        """Track the hand; True when it moved less than eps over the last `window` steps."""
        trail.append(self.eef)
        return len(trail) > window and np.linalg.norm(trail[-1] - trail[-1 - window]) < eps

    def carry(self, obj: str, xy, eef_z: float, yaw: float | None, tol: float = 0.008, speed: float = 1.0,
              max_steps: int = 120):
        """Closed loop on the held object: move the hand so that the object's body reaches `xy` (the
        grasp may slip or swing) with the hand at height eef_z."""
        xy = np.asarray(xy, np.float64)
        held = self.scene.pos(obj) - self.eef
        trail = []
        for _ in range(max_steps):
            if not self._in_hand(obj, held) or self._stalled(trail):
                return False
            err = xy - self.scene.pos(obj)[:2]
            if np.linalg.norm(err) < tol and abs(self.eef[2] - eef_z) < tol:
                return True
            yield self._servo(np.r_[self.eef[:2] + err, eef_z], yaw, GRIP_CLOSE, speed)
        return False

    def wait(self, steps: int, grip: float):
        target, rot = self.eef, self.eef_rot   # hold the pose as it is (also a turned hand)
        for _ in range(steps):
            yield self._servo(target, rot, grip, speed=0.3)

    def close_gripper(self, max_steps: int = 14):
        target, rot = self.eef, self.eef_rot
        prev = self.opening
        for i in range(max_steps):
            yield self._servo(target, rot, GRIP_CLOSE, speed=0.3)
            o = self.opening
            if i >= 5 and abs(prev - o) < 0.0005:
                break
            prev = o

    def open_gripper(self, max_steps: int = 10, until: float = 0.07):
        """Open until the fingers are `until` (m) apart."""
        target, rot = self.eef, self.eef_rot
        for _ in range(max_steps):
            yield self._servo(target, rot, GRIPPER_OPEN, speed=0.3)
            if self.opening > until:
                break
