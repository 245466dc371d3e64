"""The LIBERO expert's skills for articulated objects: open and close drawers and doors (slide, pull
the handle, swing a hinged door), turn knobs and switches (twist)."""
from __future__ import annotations

import numpy as np

from common.conventions import GRIPPER_OPEN
from sims.libero.bddl_goals import Goal
from sims.libero.expert.motion import (FINGER_BELOW_EEF, GRIP_CLOSE, PALM_A, PUSH_LEAN, Motion, _axis_angle_to_mat,
                                       _wrap_half_pi)
from sims.protocols import ExpertFailure


class Articulated(Motion):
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
