"""The LIBERO expert's pick-and-place skills: grasps from the object's collision geometry, rim grasps,
pushes, roofed openings entered sideways, carry, lower and release."""
from __future__ import annotations

import numpy as np

from common.conventions import GRIPPER_OPEN
from sims.libero.bddl_goals import Goal
from sims.libero.expert.motion import (FINGER_A, FINGER_B, FINGER_BELOW_EEF, GRIP_CLOSE, MAX_OPENING, PALM_A, PALM_ABOVE_EEF, PALM_B,
                                       PUSH_PRESS, Grasp, Motion, _rot_z, _wrap_half_pi)
from sims.protocols import ExpertFailure


class PickPlace(Motion):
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
