"""A scripted expert for LIBERO driven by the task's BDDL goal, using privileged simulator state.

    env = LiberoEnv("object", 0)
    ok, steps, demo, reason = run_episode(env, init_state=3, noise=0.0, rng=np.random.default_rng(0))

    expert = Expert(env); obs = env.reset(3); expert.reset()
    while not done: obs, success, done = env.step(expert.act(obs))

Design: the goal predicates (sims.libero.bddl_goals) are ordered (open, then pick-and-place, then close,
then switch on/off) and each becomes a skill written as a Python generator that yields one 7-D
OSC_POSE delta action per step and re-reads the live scene after every step (closed loop, so action
noise is corrected). Pick-and-place: the grasp comes from the object's collision geometry (AABB and
horizontal principal axes of its geom points): fingers close across the narrow horizontal side, at
a height that keeps the finger tips above the support (flat boxes) and below the palm (bottles);
containers too wide for the hand (bowls, mugs) are grasped at the rim wall. Lift, carry at a height
that clears the target, lower until the object's bottom is just above the surface a ray finds
under the target, release, retreat. A grasp that did not lift the object, or an object dropped in
transit, is retried from its new pose (also when it toppled); a carry that runs out of reach is set
back and regrasped from another rim side; a sub-goal that still fails after the retries ends the
episode with a reason. A region with a roof low over it (a microwave's cavity) is entered from its
open side, the object held by its handle; a hinged door is closed by pushing it along its arc.

Action convention (common.conventions): xyz in [-1, 1] (x 0.05 m commanded; the arm moves about
1 cm per step at 1.0), axis-angle in [-1, 1] (x 0.5 rad), gripper -1 open / +1 close.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sims.libero.bddl_goals import Goal, Scene, order_goals
from common.conventions import GRIPPER_OPEN
from sims.protocols import ExpertFailure, PlanExpert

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


class Expert(PlanExpert):
    """Closed-loop scripted policy for one LiberoEnv (sims.protocols.Expert). Call `reset()` after every
    `env.reset()`."""

    def __init__(self, env, max_retries: int = 3):
        self.env = env
        self.max_retries = max_retries
        self.scene: Scene | None = None
        self.phase = "idle"
        self.failure: str | None = None
        self._plan = None
        self._prev_pos: np.ndarray | None = None

    # ---- public interface -------------------------------------------------------------------
    def reset(self) -> None:
        self.scene = Scene(self.env)
        unsupported = [g for g in self.scene.goals if g.predicate not in ("in", "on", "open", "close", "turnon", "turnoff")]
        if unsupported:
            raise ExpertFailure(f"unsupported goal predicate(s): {', '.join(map(str, unsupported))}")
        self.goals = self._with_implicit_opens(order_goals(self.scene.goals))
        self.phase = "start"
        self.failure = None
        self._prev_pos = None
        self._failed_sides: dict[str, list[np.ndarray]] = {}   # rim sides whose carry stalled, per object
        self.log: list[tuple[int, str]] = []
        self._plan = self._run()

    def _with_implicit_opens(self, goals: list[Goal]) -> list[Goal]:
        """Put an `open` sub-goal before placing something into a closed drawer region."""
        sc, out = self.scene, []
        for g in goals:
            tgt = g.target
            if g.predicate in ("in", "on") and tgt and sc.is_region(tgt) and sc.joints(tgt):
                opener = Goal("open", (tgt,))
                if sc.articulation_range(opener) is not None and opener not in goals and opener not in out \
                        and not sc.holds(opener):
                    out.append(opener)
            out.append(g)
        return out

    def _note(self, msg: str) -> None:
        self.log.append((self.env.steps, msg))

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

    # ---- plan -------------------------------------------------------------------------------
    def _run(self):
        for goal in self.goals:
            self.phase = str(goal)
            if goal.predicate in ("in", "on"):
                yield from self._pick_place(goal)
            else:
                yield from self._clear_under_drawer(goal)
                yield from self._articulate(goal)
        self.phase = "done"
        yield from self.wait(1000, self._grip)

    # ---- articulated objects -----------------------------------------------------------------
    def _articulate(self, goal: Goal):
        sc = self.scene
        joints = sc.joints(goal.subject)
        rng = sc.articulation_range(goal)
        if not joints or rng is None:
            raise ExpertFailure(f"{goal}: {goal.subject} has no joint / range to move")
        for attempt in range(self.max_retries + 1):
            if sc.holds(goal):
                return
            j = sc.joints(goal.subject)[0]
            target = self._joint_target(j, rng)
            self._note(f"{goal}: joint {j.name} ({j.kind}) {j.qpos:.3f} -> {target:.3f}")
            if j.kind == "slide":
                yield from self._slide(goal, j, target)
            elif abs(j.axis[2]) > 0.9 and goal.predicate in ("turnon", "turnoff"):
                yield from self._twist(goal, j, target)
            elif abs(j.axis[2]) > 0.9 and goal.predicate == "close":
                yield from self._swing(goal, j, target)
            else:   # opening a shut door needs a grip on its handle
                raise ExpertFailure(f"{goal}: {j.kind} joint {j.name} (opening doors) is not supported")
            if (yield from self._settled(goal)):
                return
            self.phase = f"{goal}: retry {attempt + 1}"
        raise ExpertFailure(f"{goal}: not reached after {self.max_retries + 1} attempts")

    @staticmethod
    def _open_end(j, rng: tuple[float, float]) -> float:
        """The joint limit on the side of the goal's interval (where an opened drawer ends up)."""
        return j.limits[0] if abs(rng[0] - j.limits[0]) <= abs(rng[1] - j.limits[1]) else j.limits[1]

    def _clear_under_drawer(self, goal: Goal):
        """Before pulling a drawer out: an object to be picked later that the pulled-out drawer would
        overhang (the hand could not come down beside it any more) is pushed out of the drawer's
        footprint first, far enough for the palm (which reaches PALM_A[1] from the grasp point)."""
        sc = self.scene
        joints = sc.joints(goal.subject) if goal.predicate == "open" else []
        rng = sc.articulation_range(goal)
        if not joints or joints[0].kind != "slide" or rng is None or sc.holds(goal):
            return
        j = joints[0]
        d = sc.body_shape(self._owner(goal), j.body)
        shift = (self._open_end(j, rng) - j.qpos) * j.axis
        lo = np.minimum(d.lo, d.lo + shift)[:2]            # the drawer's swept footprint
        hi = np.maximum(d.hi, d.hi + shift)[:2]
        later = self.goals[self.goals.index(goal) + 1:]
        for g in later:
            obj = g.subject
            if g.predicate not in ("in", "on") or sc.is_fixture(obj):
                continue
            o = sc.shape(obj)
            if o.hi[2] > d.lo[2]:                           # not under the drawer
                continue
            radius = 0.5 * float(np.max(o.hi[:2] - o.lo[:2]))
            room = max(0.0, PALM_A[1] - radius) + 0.015     # centre to footprint
            c = sc.pos(obj)[:2]
            glo, ghi = lo - room, hi + room
            if not ((c > glo) & (c < ghi)).all():
                continue
            # out through the nearest side of the grown footprint
            exits = [(c[0] - glo[0], np.r_[glo[0] - 0.005, c[1]]), (ghi[0] - c[0], np.r_[ghi[0] + 0.005, c[1]]),
                     (c[1] - glo[1], np.r_[c[0], glo[1] - 0.005]), (ghi[1] - c[1], np.r_[c[0], ghi[1] + 0.005])]
            dist, tgt = min(exits, key=lambda e: e[0])
            self._note(f"{goal}: {obj} would be under the open drawer; pushing it {1000 * dist:.0f} mm to {np.round(tgt, 3)}")
            self.phase = f"{goal}: clear {obj}"
            yield from self._push_behind(g, o, tgt=tgt)
        self.phase = str(goal)

    @staticmethod
    def _joint_target(j, rng: tuple[float, float]) -> float:
        """A qpos a little inside the goal's interval, on the side nearest to the current one."""
        lo, hi = max(rng[0], j.limits[0]), min(rng[1], j.limits[1])
        margin = min(0.3 * (hi - lo), 0.25)
        return lo + margin if abs(j.qpos - lo) <= abs(j.qpos - hi) else hi - margin

    def _slide(self, goal: Goal, j, target: float):
        """Push a drawer along its axis with the closed fingers against the face that leads away
        from the motion (closing: the front). Pulling a closed drawer needs its handle: not done."""
        sc = self.scene
        dq = target - j.qpos
        m = np.sign(dq) * j.axis[:2]
        if np.linalg.norm(m) < 0.5:
            raise ExpertFailure(f"{goal}: joint {j.name} does not move horizontally")
        m = m / np.linalg.norm(m)
        s = sc.body_shape(self._owner(goal), j.body)
        face = float((s.points[:, :2] @ m).min())          # the face the fingers push on
        lateral = np.r_[-m[1], m[0]]
        mid = float((s.points[:, :2] @ lateral).mean())
        base_xy = face * m + mid * lateral
        if float(m @ (self.base_xy - base_xy)) > 0:         # the face looks away from the robot: pull
            yield from self._pull_handle(goal, j, target, s, m)
            return
        # the hand leans back (top away from the push) with the finger tips on the face: a vertical
        # hand far from the base runs out of reach and lays the forearm over the cabinet top
        R = self._lean_rot(m, PUSH_LEAN)
        approach = R[:, 2]
        tip_z = max(s.lo[2] + 0.012, s.hi[2] - 0.022 - FINGER_BELOW_EEF)
        contact = np.r_[base_xy, tip_z] - FINGER_BELOW_EEF * approach - np.r_[0.004 * m, 0.0]
        start = contact - np.r_[0.025 * m, 0.0]
        above = np.r_[start[:2], max(start[2], s.hi[2]) + 0.06]
        yield from self.transit(above, None, GRIP_CLOSE)
        yield from self.move(above, GRIP_CLOSE, R, tol=0.01, max_steps=40)
        yield from self.move(start, GRIP_CLOSE, R, tol=0.006, speed=0.6, max_steps=60)
        push = abs(dq) + 0.02
        yield from self.move(start + np.r_[m * (push + 0.025), 0.0], GRIP_CLOSE, R, tol=0.005, speed=0.5,
                             max_steps=80)
        yield from self.move(self.eef - np.r_[m * 0.04, 0.0], GRIP_CLOSE, R, tol=0.01, max_steps=20)
        yield from self.move(self.eef + np.r_[0, 0, 0.06], GRIP_CLOSE, None, tol=0.01, max_steps=30)

    def _lean_rot(self, m: np.ndarray, lean: float) -> np.ndarray:
        """Hand rotation for pushing along horizontal unit m: fingers side by side across the push
        (closing axis horizontal, perpendicular to m, the sign nearest the current one), the approach
        axis tipped from straight down toward m by `lean` rad."""
        closing = np.r_[-m[1], m[0], 0.0]
        if float(closing @ self.eef_rot[:, 1]) < 0:
            closing = -closing
        approach = np.r_[np.sin(lean) * m, -np.cos(lean)]
        return np.c_[np.cross(closing, approach), closing, approach]

    def _pull_handle(self, goal: Goal, j, target: float, s, m: np.ndarray):
        """Open a drawer by its handle: the hand turned horizontal, pointing into the drawer front,
        fingers closing vertically around the handle bar, then pulled out along the slide."""
        c = s.points[:, :2] @ m
        handle = s.points[c > c.max() - 0.017]              # what stands out of the front: the bar
        hc = (handle.min(0) + handle.max(0)) / 2
        depth = float(c.max() - (handle[:, :2] @ m).min())
        approach = np.r_[-m, 0.0]                            # gripper z axis: into the drawer
        closing = np.r_[0.0, 0.0, 1.0]
        R = np.c_[np.cross(closing, approach), closing, approach]
        grasp = hc + np.r_[m * 0.004, 0.0]                   # pads centred on the bar
        pre = grasp + np.r_[m * 0.09, 0.0]
        self._note(f"{goal}: handle at {np.round(hc, 3)} (bar {1000 * depth:.0f} mm deep)")
        yield from self.transit(np.r_[pre[:2], max(pre[2], s.hi[2] + 0.03)], None)
        yield from self.move(pre, GRIPPER_OPEN, R, tol=0.01, max_steps=80)
        yield from self.move(grasp, GRIPPER_OPEN, R, tol=0.005, speed=0.8, max_steps=60)
        yield from self.close_gripper()
        pull = abs(target - j.qpos) + 0.03        # the handle slips a centimetre or two; the joint limit stops it
        # stop as soon as the drawer is at the end of its range (not after the hand has stalled there)
        lim = j.limits[0] if target < j.qpos else j.limits[1]
        trail = []
        for _ in range(80):
            q = self.scene.joints(goal.subject)[0].qpos
            if abs(lim - q) < 0.003 or self._stalled(trail):
                break
            yield self._servo(grasp + np.r_[m * pull, 0.0], R, GRIP_CLOSE, speed=1.0)
        self._note(f"{goal}: pulled {j.name} to {self.scene.joints(goal.subject)[0].qpos:.3f}")
        yield from self.open_gripper(until=0.045)         # enough to let go of the bar
        yield from self.move(self.eef + np.r_[m * 0.06, 0.0], GRIPPER_OPEN, R, tol=0.01, max_steps=30)
        # up, turning the hand down about the horizontal axis across the pull (a fixed target: the
        # yaw of a horizontal hand is ill-defined, and chasing it swung the hand back into the drawer)
        a = self.eef_rot[:, 2]
        axis = np.cross(a, [0.0, 0.0, -1.0])
        angle = float(np.arccos(np.clip(-a[2], -1.0, 1.0)))
        down = _axis_angle_to_mat(axis, angle) @ self.eef_rot if np.linalg.norm(axis) > 1e-6 else self.eef_rot
        yield from self.move(self.eef + np.r_[0, 0, 0.08], GRIPPER_OPEN, down, tol=0.015, max_steps=40)

    def _twist(self, goal: Goal, j, target: float):
        """Turn a knob about its vertical axis: grasp its raised bar over the axis, turn the wrist."""
        sc = self.scene
        s = sc.body_shape(self._owner(goal), j.body)
        bar = s.points[s.points[:, 2] > s.lo[2] + 0.55 * s.height]
        from sims.libero.bddl_goals import Shape
        bar_shape = Shape(bar, bar.min(0), bar.max(0))
        long_ax, _, _ = bar_shape.axes()
        short_ax = np.array([-long_ax[1], long_ax[0]])
        yaw0 = _wrap_half_pi(np.arctan2(short_ax[1], short_ax[0]) - np.pi / 2)
        z = max(bar_shape.lo[2] + 0.004, s.hi[2] - 0.012)
        p = np.r_[j.anchor[:2], z]
        yield from self.transit(np.r_[p[:2], s.hi[2] + 0.05], yaw0)
        yield from self.move(p, GRIPPER_OPEN, yaw0, tol=0.004, speed=0.6, max_steps=60)
        yield from self.close_gripper()
        turn = (target - j.qpos) * np.sign(j.axis[2])        # world yaw change that moves the joint
        yaw_goal = self.eef_yaw + turn + np.sign(turn) * 0.15
        for _ in range(80):
            q = sc.joints(goal.subject)[0].qpos
            if (target - q) * np.sign(target - j.qpos) <= 0 or abs(yaw_goal - self.eef_yaw) < 0.03:
                break
            step_yaw = self.eef_yaw + np.clip(yaw_goal - self.eef_yaw, -0.08, 0.08)
            yield self._servo(p, step_yaw, GRIP_CLOSE, speed=0.5)
        yield from self.open_gripper()
        yield from self.move(self.eef + np.r_[0, 0, 0.06], GRIPPER_OPEN, None, tol=0.01, max_steps=30)

    def _swing(self, goal: Goal, j, target: float):
        """Swing a door about its vertical hinge by pushing its face with the closed hand, a point 3/4
        out along the door kept just outside the face and a little ahead along the arc (a microwave's
        door, open 80-110 deg at the start, pushed shut)."""
        sc = self.scene
        owner = self._owner(goal)
        a = j.anchor[:2]
        sgn = float(np.sign(target - j.qpos) * np.sign(j.axis[2]))   # +1: the door turns counter-clockwise

        def frame():
            door = sc.body_shape(owner, j.body)
            rel = door.points[:, :2] - a
            far = rel[np.argmax(np.linalg.norm(rel, axis=1))]
            u = far / np.linalg.norm(far)                  # along the door, hinge -> free edge
            t = sgn * np.r_[-u[1], u[0]]                   # the way the door's points move
            behind = float(np.max(-(rel @ t)))             # the face the hand pushes, behind the motion
            return u, t, behind, float(np.linalg.norm(far)), door

        u, t, behind, L, door = frame()
        z = 0.5 * (door.lo[2] + door.hi[2]) + FINGER_BELOW_EEF
        yaw = _wrap_half_pi(np.arctan2(u[1], u[0]) - np.pi / 2)   # closing axis along the door: broad side on it
        rho, clear = 0.75 * L, 0.025
        start = a + rho * u - t * (behind + clear)
        yield from self.transit(np.r_[start, z], yaw, GRIP_CLOSE)
        yield from self.close_gripper()
        trail = []
        for _ in range(160):
            q = sc.joints(goal.subject)[0].qpos
            if sc.holds(goal) or (target - q) * sgn * np.sign(j.axis[2]) <= 0:
                break
            u, t, behind, L, _ = frame()
            ahead = np.cos(0.25) * u + np.sin(0.25) * np.r_[-u[1], u[0]] * sgn   # 0.25 rad further along
            p = a + rho * ahead - t * max(behind - 0.01, 0.0)
            if self._stalled(trail, window=15):
                self._note(f"{goal}: door push stalled at qpos {q:.3f}")
                break
            yield self._servo(np.r_[p, z], _wrap_half_pi(np.arctan2(u[1], u[0]) - np.pi / 2), GRIP_CLOSE, speed=0.6)
        yield from self.move(self.eef - np.r_[t * 0.05, 0.0], GRIP_CLOSE, None, tol=0.01, max_steps=20)
        yield from self.move(self.eef + np.r_[0, 0, 0.08], GRIP_CLOSE, None, tol=0.01, max_steps=30)

    def _owner(self, goal: Goal) -> str:
        sc = self.scene
        return sc.region(goal.subject).parent if sc.is_region(goal.subject) else goal.subject

    # ---- pick and place ---------------------------------------------------------------------
    def _grasp_for(self, name: str, place_xy: np.ndarray | None = None) -> Grasp:
        sc = self.scene
        s = sc.shape(name)
        long_ax, ext_long, ext_short = s.axes()
        support = s.lo[2]
        h = s.height
        center = s.center
        short_ax = np.array([-long_ax[1], long_ax[0]])
        if ext_short <= MAX_OPENING:
            # close across the short side; a round footprint (cans) may take any yaw: the current one
            # unless the open hand would come down on a neighbour (wide placements put a tall can next
            # to the target): then the clear yaw nearest to it, else a higher grasp
            z = max(support + FINGER_BELOW_EEF + 0.002, s.hi[2] - min(0.035, 0.55 * h))
            if ext_long - ext_short < 0.01:
                yaw0 = _wrap_half_pi(self.eef_yaw)
                yaws = [_wrap_half_pi(yaw0 + d) for d in (0.0, 0.26, -0.26, 0.52, -0.52, 0.79, -0.79, 1.05, -1.05,
                                                          1.31, -1.31, np.pi / 2)]
            else:
                yaw0 = _wrap_half_pi(np.arctan2(short_ax[1], short_ax[0]) - np.pi / 2)
                yaws = [yaw0]    # the closing axis is fixed by the shape; only the height can change
            p = np.r_[center[:2], z]
            # the finger tips just over the support read as a few mm of overlap: not a neighbour
            tol = max(0.0, support - (z - FINGER_BELOW_EEF)) + 0.006
            best = None
            for yaw in yaws:
                hit = self._hand_collision(p, yaw, name)
                if hit <= tol:
                    best = (yaw, z, 0.0)
                    break
                if best is None or hit < best[2]:
                    best = (yaw, z, hit)
            yaw, z, hit = best
            if hit > 0.0:
                z_hi = max(z, s.hi[2] - 0.012)     # keep at least 12 mm of the object between the pads
                z = min(z + hit, z_hi)
                hit = self._hand_collision(np.r_[center[:2], z], yaw, name)
                self._note(f"across grasp {name}: hand blocked at every yaw; grasp raised to z {z:.3f}, "
                           f"overlap left {1000 * hit:.0f} mm")
            elif yaw != yaws[0]:
                self._note(f"across grasp {name}: yaw {yaws[0]:.2f} blocked, using {yaw:.2f}")
            return Grasp(np.r_[center[:2], z], yaw, "across")
        return self._rim_grasp(name, s, place_xy)

    def _rim_grasp(self, name: str, s, place_xy: np.ndarray | None) -> Grasp:
        """Containers wider than the hand (bowls): one finger inside, one outside the wall, closing
        radially. The side is the one with room for the outer finger, nearest the robot, needing the
        least wrist rotation."""
        sc = self.scene
        top = s.points[s.points[:, 2] > s.hi[2] - 0.012]
        c = (top[:, :2].min(0) + top[:, :2].max(0)) / 2
        r = float(np.median(np.linalg.norm(top[:, :2] - c, axis=1))) - 0.003
        base = self.base_xy
        place = c if place_xy is None else place_xy
        best, best_cost = None, np.inf
        for depth in (0.016, 0.011):      # a shallower grasp lifts the palm over nearby walls
            z = max(s.lo[2] + FINGER_BELOW_EEF + 0.004, s.hi[2] - depth)
            for ang in np.linspace(-np.pi, np.pi, 24, endpoint=False):
                u = np.r_[np.cos(ang), np.sin(ang)]
                yaw = _wrap_half_pi(np.arctan2(u[1], u[0]) - np.pi / 2)
                p = np.r_[c + r * u, z]
                collide = self._hand_collision(p, yaw, name)
                # reach: the hand sits r*u off the bowl centre, at the pick and at the place
                reach = np.linalg.norm(p[:2] - base) + np.linalg.norm(place + r * u - base)
                cost = (0.5 * abs(_wrap_half_pi(yaw - self.eef_yaw)) + 10.0 * reach + 1000.0 * collide
                        + 20.0 * (0.016 - depth)
                        + sum(5.0 * max(0.0, float(u @ f)) for f in self._failed_sides.get(name, ())))
                if cost < best_cost:
                    best, best_cost = (u, yaw, collide, z), cost
            if best[2] == 0.0:
                break
        u, yaw, collide, z = best
        self._note(f"rim grasp {name}: side {np.degrees(np.arctan2(u[1], u[0])):.0f} deg, yaw {yaw:.2f}, "
                   f"depth {s.hi[2] - z:.3f}, hand overlap {1000 * collide:.0f} mm")
        return Grasp(np.r_[c + r * u, z], yaw, "rim", side=u)

    def _hand_collision(self, p: np.ndarray, yaw: float, obj: str) -> float:
        """How deep (m) the open hand at eef position p / yaw would sink into anything but `obj`
        (obstacle tops from vertical rays under the palm and finger footprints); 0 when clear."""
        a_dir = np.r_[-np.sin(yaw), np.cos(yaw)]     # closing axis (world y at yaw 0)
        b_dir = np.r_[np.cos(yaw), np.sin(yaw)]
        sc = self.scene
        worst = 0.0
        # dense enough (<= 1 cm) not to slip past thin walls (drawer sides)
        probes = [(a, b, p[2] + PALM_ABOVE_EEF) for a in np.linspace(*PALM_A, 21) for b in (PALM_B[0], 0.0, PALM_B[1])]
        probes += [(sgn * a, b, p[2] - FINGER_BELOW_EEF) for sgn in (-1, 1)
                   for a in np.linspace(FINGER_A[0] - 0.003, FINGER_A[1] + 0.003, 5)
                   for b in (-FINGER_B, 0.0, FINGER_B)]
        for a, b, bottom in probes:
            xy = p[:2] + a * a_dir + b * b_dir
            top = sc.surface_z(xy, p[2] + 0.5, exclude=(obj,), depth=1.0)
            if top is not None:
                worst = max(worst, top - bottom + 0.004)
        return worst

    def _pushable(self, goal: Goal) -> bool:
        """Wide, flat things (plates) going to a spot on the same surface are pushed, not lifted."""
        sc = self.scene
        s = sc.shape(goal.subject)
        _, _, ext_short = s.axes()
        if ext_short <= MAX_OPENING or s.height > 0.03 or not sc.is_region(goal.target):
            return False
        return abs(sc.region(goal.target).center[2] - s.lo[2]) < 0.03

    def _push(self, goal: Goal):
        """Slide the object over the surface to the target region. A dish (its floor lower than its
        rim) is pushed from inside; anything else from behind."""
        sc = self.scene
        obj = goal.subject
        for attempt in range(self.max_retries + 1):
            if sc.holds(goal):
                return
            s = sc.shape(obj)
            floor = sc.surface_z(sc.pos(obj)[:2], s.hi[2] + 0.05, depth=0.2)
            if floor is not None and floor < s.hi[2] - 0.008:
                yield from self._push_inside(goal, s, floor)
            else:
                yield from self._push_behind(goal, s)
            yield from self.move(self.eef + np.r_[0, 0, 0.06], GRIP_CLOSE, None, tol=0.01, max_steps=30)
            if (yield from self._settled(goal, 3)):
                return
            self.phase = f"{goal}: push again {attempt + 1}"
        raise ExpertFailure(f"{goal}: not reached after {self.max_retries + 1} pushes")

    def _push_inside(self, goal: Goal, s, floor: float):
        """The closed fingers go down onto the dish's floor, pressing on it, and move toward the
        target: they meet the inner slope of the rim ahead and carry the dish along (pressed down,
        they cannot ride up the slope; a concave contact keeps the push centred). The hand stays
        over the dish, so it needs no room beside it (a plate next to a cabinet)."""
        sc = self.scene
        obj = goal.subject
        tgt = sc.region(goal.target).center[:2]
        radius = 0.5 * float(np.max(s.hi[:2] - s.lo[:2]))
        yaw = _wrap_half_pi(self.eef_yaw)
        z = floor + FINGER_BELOW_EEF - PUSH_PRESS
        self._note(f"push {obj} from inside: floor {floor:.3f}, rim top {s.hi[2]:.3f}")
        # the closed hand is narrow: a tall fixture beside the dish need not be cleared
        yield from self.transit(np.r_[sc.pos(obj)[:2], s.hi[2] + 0.05], yaw, GRIP_CLOSE, radius=0.05)
        yield from self.move(np.r_[sc.pos(obj)[:2], z], GRIP_CLOSE, yaw, tol=0.005, speed=0.6, max_steps=40)
        trail = []
        for _ in range(200):
            pos = sc.pos(obj)[:2]
            err = tgt - pos
            if sc.holds(goal) or np.linalg.norm(err) < 0.008:
                break
            if np.linalg.norm(self.eef[:2] - pos) > radius or self._stalled(trail, window=12, eps=0.001):
                self._note(f"push {obj}: lost it or blocked at {np.round(sc.pos(obj), 3)}")
                break
            step = self.eef[:2] + err / np.linalg.norm(err) * min(0.03, float(np.linalg.norm(err)) + 0.01)
            yield self._servo(np.r_[step, z], yaw, GRIP_CLOSE, speed=0.5)

    def _push_behind(self, goal: Goal, s, tgt: np.ndarray | None = None):
        """The closed fingers held low behind the object, steering so that the pushing point stays
        on the line from the target through the object. `tgt`: where its body goes (default: the
        goal's region centre)."""
        sc = self.scene
        obj = goal.subject
        radius = 0.5 * float(np.max(s.hi[:2] - s.lo[:2]))
        z = s.lo[2] + FINGER_BELOW_EEF + 0.006
        tgt = sc.region(goal.target).center[:2] if tgt is None else tgt
        pos = sc.pos(obj)[:2]
        u = (tgt - pos) / max(1e-6, np.linalg.norm(tgt - pos))
        yaw = _wrap_half_pi(np.arctan2(u[1], u[0]))      # fingers side by side across the push
        start = pos - u * (radius + 0.03)
        yield from self.transit(np.r_[start, s.hi[2] + 0.05], yaw, GRIP_CLOSE)
        yield from self.move(np.r_[start, z], GRIP_CLOSE, yaw, tol=0.006, speed=0.6, max_steps=50)
        trail = []
        for _ in range(150):
            pos = sc.pos(obj)[:2]
            err = tgt - pos
            if sc.holds(goal) or np.linalg.norm(err) < 0.01:
                break
            u = err / np.linalg.norm(err)
            behind = pos - u * (radius + 0.004)          # contact point, slightly pressing
            rel = self.eef[:2] - pos
            if float(rel @ u) > -0.6 * radius or abs(float(rel @ np.r_[-u[1], u[0]])) > 0.03:
                break                                     # lost the object: set up again
            if self._stalled(trail, window=12, eps=0.001):
                break
            step = behind + u * min(0.03, float(np.linalg.norm(err)))
            yield self._servo(np.r_[step, z], yaw, GRIP_CLOSE, speed=0.5)

    def _pick_place(self, goal: Goal):
        sc = self.scene
        obj, target = goal.subject, goal.target
        if self._pushable(goal):
            yield from self._push(goal)
            return
        yield from self._open_wider(goal)
        opening = self._roofed_opening(goal)
        if opening is not None:
            yield from self._insert_sideways(goal, *opening)
            return
        for attempt in range(self.max_retries + 1):
            if sc.holds(goal):
                return
            # -- approach and grasp
            place_xy = self._target_xy(goal)
            g = self._grasp_for(obj, place_xy)
            top = sc.shape(obj).hi[2]
            hover = np.r_[g.pos[:2], max(top + 0.05, g.pos[2] + 0.06)]
            yield from self.transit(hover, g.yaw)
            yield from self.move(hover, GRIPPER_OPEN, g.yaw, tol=0.008)
            g = self._grasp_for(obj, place_xy)  # re-read: the object may have been nudged
            yield from self.move(np.r_[g.pos[:2], hover[2]], GRIPPER_OPEN, g.yaw, tol=0.004, max_steps=30)
            yield from self.move(g.pos, GRIPPER_OPEN, g.yaw, tol=0.004, speed=0.6, max_steps=60)
            yield from self.close_gripper()
            obj_z0 = sc.pos(obj)[2]
            pick_xy = sc.pos(obj)[:2].copy()
            # -- lift
            lift_to = self.eef + np.r_[0, 0, 0.06]
            yield from self.move(lift_to, GRIP_CLOSE, None, tol=0.01, speed=0.7, max_steps=40)
            if sc.pos(obj)[2] - obj_z0 < 0.03 or self.opening < 0.002:
                self.phase = f"{goal}: regrasp {attempt + 1}"
                yield from self.open_gripper()
                yield from self.move(self.eef + np.r_[0, 0, 0.05], GRIPPER_OPEN, None, tol=0.01, max_steps=20)
                continue
            # -- carry over the target
            bottom_off = sc.shape(obj).lo[2] - self.eef[2]
            tgt_xy = self._target_xy(goal)
            yaw = g.yaw if not self.place_turn else self.eef_yaw + self.place_turn   # turned to fit
            surf = self._surface_below(tgt_xy, obj)
            held = sc.shape(obj)
            radius = 0.5 * float(np.linalg.norm(held.hi[:2] - held.lo[:2])) + 0.01
            obstacle = max(self._obstacle_top(sc.pos(obj)[:2], tgt_xy, obj, radius), self._container_top(goal))
            carry_z = max(self.eef[2], surf + 0.06 - bottom_off, obstacle + 0.03 - bottom_off)
            self._note(f"carry: obstacle {obstacle:.3f} surface {surf:.3f} bottom_off {bottom_off:.3f} -> z {carry_z:.3f}")
            yield from self.move(np.r_[self.eef[:2], carry_z], GRIP_CLOSE, yaw, tol=0.015)
            held = yield from self.carry(obj, tgt_xy, carry_z, yaw, tol=0.008)
            if not held and not self._in_hand(obj):
                self.phase = f"{goal}: dropped, retry {attempt + 1}"
                yield from self.open_gripper()
                continue
            short = float(np.linalg.norm(tgt_xy - sc.pos(obj)[:2]))
            if not held and short > 0.02 and g.side is not None:
                # the arm ran out of reach with this grasp (a mug held by its far rim over a plate at
                # the table's edge): released here it would land on the target's edge and topple.
                # Put it back where it was picked and regrasp from another side.
                self.phase = f"{goal}: out of reach, set back, retry {attempt + 1}"
                self._note(f"{goal}: carry stalled {1000 * short:.0f} mm short; set back down, next grasp "
                           f"avoids side {np.degrees(np.arctan2(g.side[1], g.side[0])):.0f} deg")
                self._failed_sides.setdefault(obj, []).append(g.side)
                yield from self.carry(obj, pick_xy, carry_z, g.yaw, tol=0.01)
                yield from self._lower_and_release(obj, pick_xy, bottom_off, g.yaw)
                yield from self.move(self.eef + np.r_[0, 0, 0.06], GRIPPER_OPEN, None, tol=0.01, max_steps=30)
                continue
            # -- lower and release
            yield from self._lower_and_release(obj, tgt_xy, bottom_off, yaw)
            # retreat straight up until the finger tips clear the container's rim
            up = max(self.eef[2] + 0.06, self._container_top(goal) + FINGER_BELOW_EEF + 0.03)
            yield from self.move(np.r_[self.eef[:2], up], GRIPPER_OPEN, None, tol=0.01, max_steps=40)
            if (yield from self._settled(goal)):
                return
        if not sc.holds(goal):
            raise ExpertFailure(f"{goal}: not reached after {self.max_retries + 1} attempts")

    def _roofed_opening(self, goal: Goal):
        """For `in` a fixture's region with a roof low over it (a microwave's cavity): (floor, roof,
        outward unit xy normal of the open side, distance from the region's centre to the roof's
        edge on that side); None for a region open from above."""
        sc = self.scene
        if goal.predicate != "in" or not sc.is_region(goal.target):
            return None
        reg = sc.region(goal.target)
        c, half = reg.center, reg.half_extent_world()
        # the roof is the region owner's: movable objects (a can already in the basket) are not
        movable = tuple(o for o in sc.problem.objects_dict if o != reg.parent)
        # from the region's centre, in the cavity's air: down to its floor, up to its roof
        floor = sc.surface_z(c[:2], c[2], exclude=movable, depth=2 * half[2] + 0.05)
        roof = sc.surface_z(c[:2], c[2], exclude=movable, depth=2 * half[2] + 0.05, up=True)
        if floor is None or roof is None or roof - floor > sc.shape(goal.subject).height + 0.08:
            return None
        # the open side: walking out from the centre, the roof ends first there (rays down from over it)
        best = None
        for ang in np.linspace(0, 2 * np.pi, 16, endpoint=False):
            n = np.r_[np.cos(ang), np.sin(ang)]
            for d in np.arange(0.0, 0.4, 0.005):
                hit = sc.surface_z(c[:2] + d * n, roof + 0.05, exclude=movable, depth=0.2)
                if hit is None or hit < roof - 0.005:
                    break
            wall = sc.surface_z(c[:2] + (d - 0.01) * n, roof - 0.005, exclude=movable,
                                depth=roof - floor - 0.01)
            if wall is None and (best is None or d < best[1]):   # no wall under the roof's edge there
                best = (n, d)
        if best is None:
            return None
        self._note(f"{goal}: roofed region (floor {floor:.3f}, roof {roof:.3f}); open toward "
                   f"{np.round(best[0], 2)}, roof edge {best[1]:.3f} m out")
        return floor, roof, best[0], best[1]

    def _insert_sideways(self, goal: Goal, floor: float, roof: float, n: np.ndarray, edge: float):
        """Into a roofed cavity through its open side: grasp the object's handle (pointing out of the
        opening) across, lift it just over the cavity's floor, slide it in along -n with the hand kept
        outside the roof's edge, set it down, back out."""
        sc = self.scene
        obj = goal.subject
        s = sc.shape(obj)
        reg = sc.region(goal.target)
        if s.height > roof - floor - 0.02:
            raise ExpertFailure(f"{goal}: {obj} ({s.height:.3f} m) does not fit under the roof ({roof - floor:.3f} m)")
        top = s.points[s.points[:, 2] > s.hi[2] - 0.012]
        c = (top[:, :2].min(0) + top[:, :2].max(0)) / 2
        r = float(np.median(np.linalg.norm(top[:, :2] - c, axis=1)))
        handle = s.points[np.linalg.norm(s.points[:, :2] - c, axis=1) > r + 0.012]
        if len(handle) == 0:
            raise ExpertFailure(f"{goal}: {obj} has no handle to hold it by from outside the cavity")
        hc = handle[:, :2].mean(0)
        if float((hc - c) @ n) < 0.7 * float(np.linalg.norm(hc - c)):
            raise ExpertFailure(f"{goal}: {obj}'s handle does not point out of the opening")
        reach = float((hc - c) @ n)                       # hand ahead of the rim centre along n
        yaw = _wrap_half_pi(np.arctan2(n[1], n[0]))       # closing axis across n: pads on the handle's sides
        gz = float(handle[:, 2].max()) - 0.018 + FINGER_BELOW_EEF   # pads over the handle's top bar
        yield from self.transit(np.r_[hc, s.hi[2] + 0.06], yaw)
        yield from self.move(np.r_[hc, gz], GRIPPER_OPEN, yaw, tol=0.004, speed=0.6, max_steps=60)
        yield from self.close_gripper()
        off = sc.pos(obj)[:2] - c                         # body position relative to the rim centre
        lift = floor + 0.016 - s.lo[2]
        carry_z = self.eef[2] + lift
        yield from self.move(np.r_[self.eef[:2], carry_z], GRIP_CLOSE, yaw, tol=0.008, speed=0.6, max_steps=40)
        if sc.pos(obj)[2] - s.lo[2] < 0.5 * lift:
            raise ExpertFailure(f"{goal}: {obj} not lifted by its handle")
        # in front of the opening, then in: the rim centre as deep as the hand may go
        ctr = reg.center[:2]
        stage = ctr + n * (edge + 0.04)              # the rim centre 4 cm outside the roof's edge
        deep = ctr + n * (edge + 0.02 - reach)       # the hand 2 cm outside it
        yield from self.carry(obj, stage + off, carry_z, yaw, tol=0.01)
        yield from self.carry(obj, deep + off, carry_z, yaw, tol=0.008, speed=0.5)
        self._note(f"insert: {obj} at {np.round(sc.pos(obj), 3)} (region centre {np.round(reg.center, 3)})")
        yield from self.move(self.eef - np.r_[0, 0, lift - 0.006], GRIP_CLOSE, yaw, tol=0.005, speed=0.4,
                             max_steps=30)
        yield from self.open_gripper()
        yield from self.move(self.eef + np.r_[n * 0.06, 0.0], GRIPPER_OPEN, yaw, tol=0.01, max_steps=30)
        yield from self.move(self.eef + np.r_[0, 0, 0.08], GRIPPER_OPEN, None, tol=0.01, max_steps=30)
        if not (yield from self._settled(goal)):
            raise ExpertFailure(f"{goal}: not inside after the sideways insertion (at {np.round(sc.pos(obj), 3)})")

    def _lower_and_release(self, obj: str, xy: np.ndarray, bottom_off: float, yaw: float):
        """Down with the object kept over xy (a swinging bowl drifts) until its bottom is 15 mm over the
        surface there, then open; a blocked descent (stall) means it already rests on something:
        released there."""
        surf = self._surface_below(xy, obj)
        release_z = surf + 0.015 - bottom_off
        self._note(f"release: surface {surf:.3f} bottom_off {bottom_off:.3f} -> eef z {release_z:.3f}")
        yield from self.carry(obj, xy, release_z, yaw, tol=0.006, speed=0.6, max_steps=60)
        yield from self.open_gripper()

    def _in_hand(self, obj: str, held: np.ndarray | None = None) -> bool:
        """The object still moves with the hand (within 4 cm of where it was held) and the fingers are
        not closed on nothing."""
        rel = self.scene.pos(obj) - self.eef
        near = np.linalg.norm(rel) < 0.12 if held is None else np.linalg.norm(rel - held) < 0.04
        return bool(near and self.opening > 0.0015)

    def _target_xy(self, goal: Goal) -> np.ndarray:
        """Where the object's body should end up: the target object's centre, or the point of the
        target region nearest its centre whose column above is open (a drawer under a closed one),
        turned about the vertical by `self.place_turn` (rad) where it fits only so."""
        sc = self.scene
        self.place_turn = 0.0
        if not sc.is_region(goal.target):
            return sc.pos(goal.target)[:2]
        reg = sc.region(goal.target)
        half = reg.half_extent_world()
        s = sc.shape(goal.subject)
        floor = self._region_floor(goal)
        # the object's own footprint (its outline around its body position, as it is held now),
        # as a convex polygon: support distance along 24 directions
        rel = s.points[:, :2] - sc.pos(goal.subject)[:2]
        dirs = np.c_[np.cos(np.linspace(0, 2 * np.pi, 24, endpoint=False)),
                     np.sin(np.linspace(0, 2 * np.pi, 24, endpoint=False))]
        support = (rel @ dirs.T).max(0)
        cells, bad = self._region_map(goal, floor, float(support.max()) + 0.02)

        def blocked(xy, margin, sup=support) -> int:
            """Map cells under the footprint (grown by margin) with something above them (a closed
            drawer over this one) or, going into a container, higher than its floor (a drawer's
            front wall, a basket's rim): the object would not go down there and sit flat."""
            inside = ((cells - xy) @ dirs.T <= sup + margin).all(1)
            return int((inside & bad).sum())

        # several objects go onto one region (two moka pots on a stove): give each its own slot
        # along the region's longer side, so the first does not take the middle
        sharing = [g for g in self.goals if g.predicate == "on" and g.target == goal.target]
        prefer = reg.center[:2].copy()
        if goal.predicate == "on" and len(sharing) > 1:
            k, K = sharing.index(goal), len(sharing)
            ax = 0 if half[0] >= half[1] else 1
            prefer[ax] += -0.6 * half[ax] + 1.2 * half[ax] * k / (K - 1)
        cands = [prefer] + [reg.center[:2] + np.r_[fx * half[0], fy * half[1]] * 0.8
                            for fx in np.linspace(-1, 1, 7) for fy in np.linspace(-1, 1, 7)]
        fine = [reg.center[:2] + np.r_[fx * half[0], fy * half[1]] * 0.9
                for fx in np.linspace(-1, 1, 19) for fy in np.linspace(-1, 1, 19)]
        cands.sort(key=lambda c: float(np.linalg.norm(c - prefer)))
        fine.sort(key=lambda c: float(np.linalg.norm(c - prefer)))

        def search(sup):
            # room around the object, as much as the region allows; a tight fit (a bowl in a drawer)
            # needs a finer search
            for margin, grid in ((0.015, cands), (0.008, cands), (0.004, fine), (0.0, fine)):
                for c in grid:
                    if blocked(c, margin, sup) == 0:
                        return c, margin
            return None, None

        self.spot_free = True
        c, margin = search(support)
        if c is not None:
            if np.linalg.norm(c - reg.center[:2]) > 1e-6:
                self._note(f"{goal}: placing at {np.round(c, 3)} (region centre "
                           f"{np.round(reg.center[:2], 3)}, margin {1000 * margin:.0f} mm)")
            return c
        self.spot_free = False
        # it does not fit as it is turned now (a book across a narrow caddy compartment): turn it in
        # the hand about the vertical, first so that its long axis runs along the region's, then
        # in 15-degree steps; place_turn is the yaw (rad) to add to the hand before the carry
        obj_long, _, _ = s.axes()
        reg_long = 0.0 if half[0] >= half[1] else np.pi / 2
        align = _wrap_half_pi(reg_long - np.arctan2(obj_long[1], obj_long[0]))
        turns = [align, _wrap_half_pi(align + np.pi / 2)]
        turns = sorted(turns, key=abs) + sorted(np.radians(np.arange(-90, 91, 15)), key=abs)
        for turn in turns:
            if abs(turn) < 1e-3:
                continue
            R = _rot_z(turn)[:2, :2]
            c, margin = search(((rel @ R.T) @ dirs.T).max(0))
            if c is not None:
                self.place_turn = float(turn)
                self._note(f"{goal}: fits turned {np.degrees(turn):.0f} deg, at {np.round(c, 3)} (region "
                           f"centre {np.round(reg.center[:2], 3)}, margin {1000 * margin:.0f} mm)")
                return c
        if goal.predicate == "on":   # onto a fixture's region: where it was made to hold things (a
            # wine rack's cradle: its bars cover every spot, and the centre line holds the bottle upright
            # where the least covered spot, 1 cm off it, let it topple in 14 of 50 init states)
            self._note(f"{goal}: no open spot in the region; its centre {np.round(prefer, 3)}")
            return prefer
        best = min(cands, key=lambda c: blocked(c, 0.0))
        self._note(f"{goal}: no open spot in the region; least covered {np.round(best, 3)}")
        return best

    # a fixture's top may stand above the BDDL region it carries: LIBERO's flat stove has its cook
    # region at z 0.905 and its burner plate at 0.925 (measured, KITCHEN_SCENE3)
    ON_REGION_REACH = 0.03

    def _region_floor(self, goal: Goal) -> float:
        """The surface the subject goes down onto in a target region: below the region's top for
        `in` (a drawer's bottom, under the drawer above it), the fixture's top up to ON_REGION_REACH
        above the region for `on`, movable objects ignored. Found from the region's centre; the
        region's bottom when nothing is hit."""
        sc = self.scene
        reg = sc.region(goal.target)
        top = reg.center[2] + reg.half_extent_world()[2]
        if goal.predicate == "on":
            floor = sc.surface_z(reg.center[:2], top + self.ON_REGION_REACH,
                                 exclude=tuple(sc.problem.objects_dict), depth=0.5)
        else:
            floor = sc.surface_z(reg.center[:2], top, exclude=(goal.subject,), depth=0.5)
        return 2 * reg.center[2] - top if floor is None else floor

    def _region_map(self, goal: Goal, floor: float, pad: float, step: float = 0.005):
        """Cells (x, y) over the target region grown by `pad`, and whether each is covered from above
        (ray up from just over the floor) or, for `in`, stands higher than the floor (ray down)."""
        sc = self.scene
        key = (self.env.steps, str(goal), round(pad, 3))
        if getattr(self, "_map_key", None) == key:
            return self._map
        reg = sc.region(goal.target)
        half = reg.half_extent_world()[:2] + pad
        xs = np.arange(-half[0], half[0] + 1e-9, step) + reg.center[0]
        ys = np.arange(-half[1], half[1] + 1e-9, step) + reg.center[1]
        cells = np.array([(x, y) for x in xs for y in ys])
        bad = np.zeros(len(cells), bool)
        ex = (goal.subject,)
        for i, q in enumerate(cells):
            if sc.surface_z(q, floor + 0.005, exclude=ex, depth=1.0, up=True) is not None:
                bad[i] = True
            elif goal.predicate == "in":
                under = sc.surface_z(q, floor + 0.08, exclude=ex, depth=0.2)
                bad[i] = under is not None and under > floor + 0.008
        self._map_key, self._map = key, (cells, bad)
        return cells, bad

    def _open_wider(self, goal: Goal):
        """Placing into a drawer that is open but not enough for the object to go down flat: pull
        the drawer out to the end of its joint range first."""
        sc = self.scene
        if goal.predicate != "in" or not sc.is_region(goal.target) or not sc.joints(goal.target):
            return
        self._target_xy(goal)
        if self.spot_free:
            return
        opener = Goal("open", (goal.target,))
        rng = sc.articulation_range(opener)
        for j in sc.joints(goal.target):
            if j.kind != "slide" or rng is None:
                continue
            lim = self._open_end(j, rng)
            if abs(lim - j.qpos) < 0.004:
                continue
            target = lim - np.sign(lim - j.qpos) * 0.001
            self._note(f"{goal}: no room for {goal.subject}; opening {j.name} {j.qpos:.3f} -> {target:.3f}")
            self.phase = f"{goal}: open wider"
            yield from self._push_front_wall(goal, j, target)

    def _push_front_wall(self, goal: Goal, j, target: float):
        """Slide an open drawer further out: the closed fingers go down inside it, just behind its
        front wall (found by rays along the slide axis from the region's centre: where the floor
        rises), and push the wall outward."""
        sc = self.scene
        m = np.sign(target - j.qpos) * j.axis[:2]
        m = m / max(1e-6, np.linalg.norm(m))
        reg = sc.region(goal.target)
        half = reg.half_extent_world()
        floor = sc.surface_z(reg.center[:2], reg.center[2] + half[2], depth=0.5)
        if floor is None:
            return
        wall = None
        for t in np.arange(0.0, 0.3, 0.003):
            z = sc.surface_z(reg.center[:2] + t * m, floor + 0.1, depth=0.3)
            if z is not None and z > floor + 0.02:
                wall = t
                break
        if wall is None:
            self._note(f"{goal}: no front wall found along {np.round(m, 2)}")
            return
        p = reg.center[:2] + (wall - FINGER_B - 0.006) * m
        yaw = _wrap_half_pi(np.arctan2(m[1], m[0]))          # fingers side by side across the push
        z = floor + 0.02 + FINGER_BELOW_EEF
        self._note(f"{goal}: pushing the front wall at {np.round(p, 3)} by {abs(target - j.qpos):.3f}")
        yield from self.transit(np.r_[p, floor + 0.12], yaw, GRIP_CLOSE)
        yield from self.move(np.r_[p, z], GRIP_CLOSE, yaw, tol=0.006, speed=0.6, max_steps=60)
        yield from self.move(np.r_[p + m * (abs(target - j.qpos) + 0.01), z], GRIP_CLOSE, yaw, tol=0.005,
                             speed=0.4, max_steps=40)
        yield from self.move(self.eef + np.r_[0, 0, 0.1], GRIP_CLOSE, None, tol=0.01, max_steps=30)

    def _surface_below(self, xy: np.ndarray, obj: str) -> float:
        z = self.scene.surface_z(xy, 2.0, exclude=(obj,), depth=3.0)
        return 0.0 if z is None else z

    def transit(self, target: np.ndarray, yaw: float | None, grip: float = GRIPPER_OPEN, obj: str | None = None,
                radius: float = 0.10):
        """Go to `target` over whatever lies between: rise to a height at which the hand (and a held
        `obj`) clears the obstacles under the straight path (within `radius` of it), cross, then
        descend to the target."""
        start = self.eef
        below = 0.0 if obj is None else self.eef[2] - self.scene.shape(obj).lo[2]
        clear = self._obstacle_top(start[:2], target[:2], obj or "", radius, end_disc=False)
        safe_z = max(target[2], clear + FINGER_BELOW_EEF + 0.02 + below)
        if start[2] < safe_z - 0.01:
            yield from self.move(np.r_[start[:2], safe_z], grip, None, tol=0.015)
        if np.linalg.norm(self.eef[:2] - target[:2]) > 0.02:
            yield from self.move(np.r_[target[:2], safe_z], grip, yaw, tol=0.01)
        yield from self.move(target, grip, yaw, tol=0.008)

    def _container_top(self, goal: Goal) -> float:
        """Top of the movable object that owns the target region (a basket's rim), else -inf."""
        sc = self.scene
        owner = sc.region(goal.target).parent if sc.is_region(goal.target) else goal.target
        if owner is None or not sc.is_object(owner):
            return -np.inf
        return float(sc.shape(owner).hi[2])

    def _obstacle_top(self, start_xy: np.ndarray, end_xy: np.ndarray, obj: str, radius: float,
                      end_disc: bool = True) -> float:
        """Highest collision surface (robot and `obj` excluded) under the band swept by a footprint of
        `radius` moving from start_xy to end_xy, and in a disc of that radius around end_xy."""
        sc = self.scene
        d = end_xy - start_xy
        L = float(np.linalg.norm(d))
        u = d / L if L > 1e-6 else np.array([1.0, 0.0])
        n = np.array([-u[1], u[0]])
        pts = [start_xy + u * t + n * o for t in np.arange(0.0, L + 1e-9, 0.01)
               for o in (-radius, -radius / 2, 0.0, radius / 2, radius)]
        if end_disc:
            ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
            for r in (radius * 0.5, radius, radius + 0.03, radius + 0.06):
                pts += [end_xy + r * np.r_[np.cos(a), np.sin(a)] for a in ang]
        exclude = (obj,) if obj else ()
        tops = [sc.surface_z(p, 2.0, exclude=exclude, depth=3.0) for p in pts]
        tops = [t for t in tops if t is not None]
        return max(tops) if tops else 0.0


def reset_env(env, init_state: int, reset_seed: int) -> dict:
    """`env.reset(init_state)` with numpy's global RNG seeded for the reset only.

    LIBERO re-samples fixture placements (cabinets, stoves: model body poses, which the flat state
    does not hold) from numpy's global RNG on every reset, so an unseeded reset moves them by up to a
    centimetre or two. Seeding makes an episode a pure function of (init state, reset seed, actions).
    """
    saved = np.random.get_state()
    np.random.seed(reset_seed)
    try:
        return env.reset(init_state)
    finally:
        np.random.set_state(saved)


def run_episode(env, init_state: int, noise: float = 0.0, rng: np.random.Generator | None = None,
                record: bool = True, max_steps: int | None = None):
    """One expert rollout from fixed init state `init_state`.

    Returns (success, steps, demo or None, failure reason or None). `rng` (default: seeded by the
    init state) draws the reset seed (see reset_env, kept in the demo as `expert_reset_seed`) and the
    Gaussian noise of std `noise` added to the xyz/rotation actions that are executed; the recorded
    action is the expert's own (DART, Laskey et al. 2017): the noise pushes the robot off the expert's
    path and the expert's correction is the label, so behaviour cloning sees how to recover.
    """
    from sims.libero.record import Recorder

    rng = rng if rng is not None else np.random.default_rng(init_state)
    reset_seed = int(rng.integers(2**31 - 1))
    expert = Expert(env)
    obs = reset_env(env, init_state, reset_seed)
    expert.reset()
    rec = None
    if record:
        rec = Recorder(env)
        rec.start(obs)
    limit = max_steps or env.max_steps
    success = False
    steps = 0
    for steps in range(1, limit + 1):
        action = expert.act(obs)
        executed = action
        if noise > 0:
            executed = action.copy()
            executed[:6] += rng.normal(0.0, noise, 6)
            executed = np.clip(executed, -1.0, 1.0)
        if rec is not None:
            rec.add(obs, action)       # the label: the expert's action (equal to the executed one without noise)
        obs, success, done = env.step(executed)
        if success:
            break
        if expert.failure is not None:
            break
    reason = None
    if not success:
        reason = expert.failure or f"timeout after {steps} steps in phase {expert.phase}"
    demo = None
    if rec is not None and success:
        demo = rec.demo()
        demo.extra_attrs["expert_reset_seed"] = reset_seed
    return success, steps, demo, reason
