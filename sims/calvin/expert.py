"""A scripted expert for the 8 CALVIN env-D tasks of `sims.calvin.env`, from privileged PyBullet state.

    env = CalvinEnv("open_drawer", render=False)
    ok, steps, demo, reason = run_episode(env, seed=3)      # demo: a formats.demos.Demo with record=True

    expert = CalvinExpert(env); obs = env.reset(3); expert.reset()
    while not done: obs, success, done = env.step(expert.act(obs))

    python -m sims.calvin.expert [--tasks open_drawer,turn_on_led] [--episodes 50] [--json out.json]

Every skill is a generator yielding one CALVIN rel action (7,) per step, closed loop: each step it
re-reads the fixture's joint (so its handle's current world position) and the robot. Fixture features
(handles, switch bar, button top) are points of env D's table collision shapes (`calvin_table_D`,
scale 0.8, probed once with ray tests) in the table frame with the fixture's joint at 0; the current
position is that point moved along the joint's world axis by the current joint value, so nothing
depends on the seed. Motions servo calvin_env's own target pose (`use_target_pose`: a rel action moves the
target by 2 cm / 0.05 rad at 1.0), and a waypoint is reached when the measured TCP is within a
tolerance of it.

Skills:
* open_drawer: turn the hand 90 deg (fingers close along y), lower the open fingers either side of the
  handle (the rear one into the 5 cm gap between the handle's collision block and the drawer's
  front), close, pull toward the robot. The grasp point along the bar is the one where the turned
  hand, which reaches over the table's front edge, keeps clear of the blocks.
* close_drawer: closed fingers in front of the handle, push it back.
* move_slider_left/right: open fingers either side of the door's handle (its lower end), close, move
  the door along x.
* turn_on/off_lightbulb: hand tilted (the switch is at the edge of the arm's reach with the hand
  vertical); closed fingers flush with the switch bar's front and below it / on its top, pushed up /
  down its slot.
* turn_on/off_led: closed fingers above the button, press until the led toggles, lift.

Measured coverage (seeds 0..49, no noise): 50/50 on each of the 8 tasks; mean steps 26 (led) to 81
(open_drawer).
"""
from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from sims.calvin.env import GRIPPER_CLOSE, GRIPPER_OPEN, TASKS, CalvinEnv
from common.files import write_json
from sims.protocols import ExpertFailure, PlanExpert, expert_rollout

# ---- env D fixture geometry (table frame = world; joint at 0) ---------------------------------------
# Collision shapes of calvin_table_D (global scaling 0.8), probed with PyBullet ray tests; they differ
# from the visual meshes (e.g. the drawer's collision front is 5 cm behind its visual front, and the
# convex hull of its handle fills the handle's visual gap).
DRAWER_HANDLE_X = 0.18                 # handle block centre (x 0.059..0.301)
DRAWER_HANDLE_Y = (-0.2625, -0.236)    # its front / back face; the drawer's front is at -0.182
DRAWER_HANDLE_Z = (0.340, 0.381)
DRAWER_GRASP_X = (0.105, 0.255)        # grasp range on the bar, clear of its legs
SLIDE_HANDLE_X = 0.040                 # door handle (x 0.018..0.062) on the door that leans back 30 deg
SLIDE_HANDLE_FRONT = (-0.034, 0.51)    # its most protruding point (y, z); bottom end at z 0.488
SWITCH_BAR_X = 0.30                    # switch bar (x 0.24..0.36) on legs in front of the slanted panel
SWITCH_BAR_FRONT_Y = 0.003             # bar front face, z 0.510..0.545; top z 0.547 at y 0.007..0.027
SWITCH_BAR_Z = (0.510, 0.547)
SWITCH_BAR_TOP_Y = 0.017
BUTTON_TOP = np.array([-0.120, -0.120, 0.485])    # button top centre (radius 3.5 cm, travel 2 cm)

# Gripper geometry (panda_longer_finger), relative to calvin_env's TCP.
TIP_BELOW_TCP = 0.019     # finger tips' bottom
TIP_Y = (-0.014, 0.009)   # closed finger tips' extent along y at the default yaw (fingers close along x)
PALM_ABOVE_TIPS = 0.083   # the hand's underside above the finger tips' bottom
PALM_REACH = 0.115        # the hand reaches this far from the TCP along the closing axis
PALM_HALF_WIDTH = 0.048   # and this far across it
SAFE_Z = 0.60             # TCP height for moves above the table, fixtures and blocks
SWITCH_TILT = (-0.3, -0.3)   # roll, pitch offsets (rad) of the hand at the switch: out of reach when vertical

STALL = 0.0008            # TCP moved less than this over 3 steps: it is as close as it gets
POS_STEP, ORN_STEP = 0.02, 0.05   # metres / radians per unit action (calvin_env's max_rel_pos, max_rel_orn)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class CalvinExpert(PlanExpert):
    """Closed-loop scripted policy for one CalvinEnv. Call `reset()` after every `env.reset()`."""

    def __init__(self, env: CalvinEnv):
        self.env = env
        self.phase = "idle"
        self.failure: str | None = None
        self._plan = None

    # ---- public interface -------------------------------------------------------------------
    def reset(self) -> None:
        e = self.env
        self.robot = e.robot
        self.orn0 = np.array(e.robot.target_orn, dtype=np.float64)   # hold roll/pitch; yaw per skill
        self.scene0 = e.get_state()[15:39].copy()
        self.phase = "start"
        self.failure = None
        self.log: list[tuple[int, str]] = []
        self.t = 0
        self._plan = getattr(self, "_" + e.task.name)()

    def act(self, obs: dict | None = None) -> np.ndarray:
        """Next action (7,): xyz / euler deltas in [-1, 1], gripper +1 open / -1 close (sims.protocols.PlanExpert)."""
        if self._plan is None:
            self.reset()
        self.t += 1
        return super().act(obs)

    # ---- robot and scene --------------------------------------------------------------------
    @property
    def tcp(self) -> np.ndarray:
        return self.env.get_state()[0:3]

    def joint(self, index: int) -> float:
        return float(self.env.get_state()[15 + index])

    def _set_phase(self, name: str) -> None:
        self.phase = name
        self.log.append((self.t, name))

    def _hold(self, grip: float | None = None) -> np.ndarray:
        g = self.robot.gripper_action if grip is None else grip
        return np.array([0, 0, 0, 0, 0, 0, g], dtype=np.float64)

    def _servo(self, goal: np.ndarray, grip: float, yaw: float | None, speed: float, tilt=(0.0, 0.0)) -> np.ndarray:
        target = np.asarray(self.robot.target_pos, dtype=np.float64)
        d = (np.asarray(goal, dtype=np.float64) - target) / POS_STEP
        n = np.abs(d).max()
        if n > speed:
            d *= speed / n
        orn = np.asarray(self.robot.target_orn, dtype=np.float64)
        want = self.orn0 + np.array([tilt[0], tilt[1], 0.0])
        if yaw is not None:
            want[2] = yaw
        err = np.array([_wrap(w - o) for w, o in zip(want, orn)]) / ORN_STEP
        rot = np.clip(err, -1.0, 1.0)
        return np.r_[d, rot, grip]

    def move(self, goal, grip: float, yaw: float | None = None, tol: float = 0.006, speed: float = 1.0,
             max_steps: int = 80, until=None, tilt=(0.0, 0.0)):
        """Servo the target to `goal` (with yaw), until the TCP is within `tol` (or `until()` holds)."""
        goal = np.asarray(goal, dtype=np.float64)
        trail: list[np.ndarray] = []
        for _ in range(max_steps):
            if until is not None and until():
                return
            want = self.orn0 + np.array([tilt[0], tilt[1], 0.0])
            if yaw is not None:
                want[2] = yaw
            settled = (np.abs([_wrap(w - o) for w, o in zip(want, self.robot.target_orn)]).max() < 1e-3
                       and np.abs(self.robot.target_pos - goal).max() < 1e-9)
            tcp = self.tcp
            trail.append(tcp)
            err = np.linalg.norm(tcp - goal)
            if settled and (err < tol or (err < 3 * tol and len(trail) > 3
                                          and np.linalg.norm(trail[-1] - trail[-4]) < STALL)):
                return   # there, or as close as the arm gets (IK error near the edge of its reach)
            yield self._servo(goal, grip, yaw, speed, tilt)
        if until is not None and until():
            return
        if np.linalg.norm(self.tcp - goal) > 3 * tol:
            raise ExpertFailure(f"{self.phase}: TCP {np.round(self.tcp, 3)} did not reach {np.round(goal, 3)}")

    def wait(self, steps: int, grip: float):
        for _ in range(steps):
            yield self._hold(grip)

    def _axis(self, link: str, index: int) -> np.ndarray:
        """World direction in which the fixture's feature moves per unit of its joint."""
        if not hasattr(self, "_axes"):
            self._axes = {}
        if link not in self._axes:
            e = self.env
            p = e._p
            links = e.start_info["scene_info"]["fixed_objects"]["table"]["links"]
            info = p.getJointInfo(e.table_uid, links[link], physicsClientId=e.cid)
            _, orn = e.link_pose(link)
            R = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
            self._axes[link] = R @ np.asarray(info[13], dtype=np.float64)
        return self._axes[link]

    def _feature(self, point0: np.ndarray, link: str, index: int) -> np.ndarray:
        return np.asarray(point0, dtype=np.float64) + self.joint(index) * self._axis(link, index)

    def _safe_z(self) -> float:
        return max(SAFE_Z, float(self.tcp[2]))

    def _above(self, xy, grip, yaw=None, speed=1.0, z=None, tilt=(0.0, 0.0)):
        """Rise to the safe height (or `z`) where we are, then travel over to `xy` at that height."""
        self._set_phase("rise")
        z = self._safe_z() if z is None else z
        yield from self.move([*self.tcp[:2], z], grip, None, tol=0.02, speed=speed)
        self._set_phase("travel")
        yield from self.move([xy[0], xy[1], z], grip, yaw, tol=0.01, speed=speed, max_steps=100, tilt=tilt)

    def _touching(self, link: str) -> bool:
        """The robot touches this table link (contact points of the last physics step)."""
        e = self.env
        index = e.start_info["scene_info"]["fixed_objects"]["table"]["links"][link]
        return len(e._p.getContactPoints(bodyA=e.robot.robot_uid, bodyB=e.table_uid, linkIndexB=index,
                                         physicsClientId=e.cid)) > 0

    def _tips(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounding box of the finger tips (links 10, 12 of panda_longer_finger), relative to the TCP."""
        e = self.env
        boxes = [e._p.getAABB(e.robot.robot_uid, link, physicsClientId=e.cid) for link in (10, 12)]
        lo = np.min([b[0] for b in boxes], axis=0)
        hi = np.max([b[1] for b in boxes], axis=0)
        # getAABB reads PyBullet's link poses (a physics substep behind the joints): use its TCP too
        tcp = np.array(e._p.getLinkState(e.robot.robot_uid, e.robot.tcp_link_id, physicsClientId=e.cid)[0])
        return lo - tcp, hi - tcp

    # ---- skills -----------------------------------------------------------------------------
    def _open_drawer(self):
        from sims.calvin.env import DRAWER
        yaw = _wrap(self.orn0[2] - math.pi / 2)       # fingers close along y, across the handle block
        start = self.scene0[DRAWER]
        mid_y = (DRAWER_HANDLE_Y[0] + DRAWER_HANDLE_Y[1]) / 2
        handle = lambda: self._feature([DRAWER_HANDLE_X, mid_y, 0.0], "drawer_link", DRAWER)  # noqa: E731
        y = handle()[1]
        x = self._clear_x(DRAWER_GRASP_X, y + PALM_REACH, DRAWER_HANDLE_Z[0] + 0.010 + PALM_ABOVE_TIPS)
        yield from self._above([x, y], GRIPPER_OPEN, yaw)
        self._set_phase("over handle")
        yield from self.move([x, y, 0.46], GRIPPER_OPEN, yaw, tol=0.004, speed=0.6)
        self._set_phase("lower around handle")
        z = DRAWER_HANDLE_Z[0] + 0.010 + TIP_BELOW_TCP
        yield from self.move([x, handle()[1], z], GRIPPER_OPEN, yaw, tol=0.004, speed=0.5)
        self._set_phase("grasp handle")
        yield from self.wait(6, GRIPPER_CLOSE)
        self._set_phase("pull")
        yield from self.move([x, handle()[1] - 0.20, z], GRIPPER_CLOSE, yaw, tol=0.01, speed=0.5, max_steps=60,
                             until=lambda: self.joint(DRAWER) > start + 0.17)
        self._set_phase("release")
        yield from self.wait(5, GRIPPER_OPEN)
        yield from self.move([*self.tcp[:2], 0.50], GRIPPER_OPEN, yaw, tol=0.02)

    def _clear_x(self, xs: tuple[float, float], y_reach: float, palm_z: float) -> float:
        """A grasp x in `xs` where the turned hand (its palm reaching `y_reach` over the table, its
        underside at `palm_z`) keeps clear of the blocks: the candidate farthest from any block in the way."""
        e = self.env
        cands = np.linspace(xs[0], xs[1], 17)
        cands = cands[np.argsort(np.abs(cands - np.mean(xs)), kind="stable")]   # centre first on ties
        boxes = [e._p.getAABB(obj.uid, physicsClientId=e.cid) for obj in e.scene.movable_objects]
        boxes = [(lo, hi) for lo, hi in boxes if lo[1] < y_reach and hi[2] > palm_z]
        if not boxes:
            return float(cands[0])
        gap = [min(max(lo[0] - x, x - hi[0]) for lo, hi in boxes) - PALM_HALF_WIDTH for x in cands]
        return float(cands[int(np.argmax(np.round(gap, 3)))])

    def _close_drawer(self):
        from sims.calvin.env import DRAWER
        start = self.scene0[DRAWER]
        front = lambda: self._feature(  # noqa: E731
            [DRAWER_HANDLE_X, DRAWER_HANDLE_Y[0], 0.0], "drawer_link", DRAWER)[1]
        x = DRAWER_HANDLE_X
        y = front() - TIP_Y[1] - 0.02
        z = (DRAWER_HANDLE_Z[0] + DRAWER_HANDLE_Z[1]) / 2 - 0.005 + TIP_BELOW_TCP
        yield from self._above([x, y], GRIPPER_CLOSE, None)
        self._set_phase("lower in front of handle")
        yield from self.move([x, y, z], GRIPPER_CLOSE, None, tol=0.005, speed=0.8)
        self._set_phase("push")
        y_end = DRAWER_HANDLE_Y[0] - TIP_Y[1] - 0.005
        yield from self.move([x, y_end, z], GRIPPER_CLOSE, None, tol=0.01, speed=0.6, max_steps=80,
                             until=lambda: self.joint(DRAWER) < start - 0.16)
        self._set_phase("retreat")
        yield from self.move([x, self.tcp[1] - 0.05, z], GRIPPER_CLOSE, None, tol=0.01)

    def _slide(self, direction: float):
        from sims.calvin.env import SLIDER
        start = self.scene0[SLIDER]
        handle_x = lambda: self._feature([SLIDE_HANDLE_X, 0, 0], "slide_link", SLIDER)[0]  # noqa: E731
        y = SLIDE_HANDLE_FRONT[0] + 0.024 - (TIP_Y[0] + TIP_Y[1]) / 2   # fingers across the handle's front 2.3 cm
        z = SLIDE_HANDLE_FRONT[1] - 0.015 + TIP_BELOW_TCP
        yield from self._above([handle_x(), y], GRIPPER_OPEN, None)
        self._set_phase("lower around handle")
        yield from self.move([handle_x(), y, z], GRIPPER_OPEN, None, tol=0.004, speed=0.5)
        self._set_phase("grasp handle")
        yield from self.wait(6, GRIPPER_CLOSE)
        self._set_phase("slide")
        sign = 1.0 if direction > 0 else -1.0   # +1: the door's joint grows (it moves left, -x)
        goal = [handle_x() - sign * 0.21, y, z]
        yield from self.move(goal, GRIPPER_CLOSE, None, tol=0.01, speed=0.5, max_steps=80,
                             until=lambda: sign * (self.joint(SLIDER) - start) > 0.19)
        self._set_phase("release")
        yield from self.wait(5, GRIPPER_OPEN)
        yield from self.move([*self.tcp[:2], SAFE_Z], GRIPPER_OPEN, None, tol=0.02)

    def _move_slider_left(self):
        yield from self._slide(+1)

    def _move_slider_right(self):
        yield from self._slide(-1)

    def _switch(self, up: bool):
        from sims.calvin.env import LIGHTBULB, SWITCH
        d = self._axis("switch_link", SWITCH)          # the bar's slot direction (up and back, 60 deg)
        bar = lambda: self._feature(  # noqa: E731
            [SWITCH_BAR_X, SWITCH_BAR_FRONT_Y, SWITCH_BAR_Z[0]], "switch_link", SWITCH)
        b = bar()
        top = b + np.array([0, SWITCH_BAR_TOP_Y - SWITCH_BAR_FRONT_Y, SWITCH_BAR_Z[1] - SWITCH_BAR_Z[0]])
        tilt = SWITCH_TILT
        yield from self._above([b[0], b[1] - 0.04], GRIPPER_CLOSE, None, z=SAFE_Z, tilt=tilt)
        lo, hi = self._tips()
        if up:   # fingers flush with the bar's front face, tips 2 cm below its bottom; push along the slot
            tcp = np.array([b[0] - (lo[0] + hi[0]) / 2, b[1] + 0.001 - hi[1], b[2] - 0.020 - lo[2]])
            self._set_phase("over switch")
            yield from self.move([*tcp[:2], SAFE_Z], GRIPPER_CLOSE, None, tol=0.006, speed=0.6, tilt=tilt)
        else:    # tips on the bar's top: level with it in front, forward over it, then down onto it
            tcp = np.array([top[0] - (lo[0] + hi[0]) / 2, top[1] - (lo[1] + hi[1]) / 2, top[2] + 0.008 - lo[2]])
            self._set_phase("level with switch")
            yield from self.move([tcp[0], b[1] - 0.04, tcp[2] + 0.012], GRIPPER_CLOSE, None, tol=0.008, speed=0.6,
                                 tilt=tilt, max_steps=40)
            self._set_phase("over switch")
            yield from self.move([*tcp[:2], tcp[2] + 0.012], GRIPPER_CLOSE, None, tol=0.008, speed=0.5, tilt=tilt,
                                 max_steps=40)
        self._set_phase("lower to switch")
        yield from self.move(tcp, GRIPPER_CLOSE, None, tol=0.005, speed=0.5, tilt=tilt, max_steps=30,
                             until=None if up else (lambda: self._touching("switch_link")))
        tcp = self.robot.target_pos.copy()
        self._set_phase("push switch " + ("up" if up else "down"))
        goal = tcp + (0.085 if up else -0.09) * d
        want = 1 if up else 0
        yield from self.move(goal, GRIPPER_CLOSE, None, tol=0.006, speed=0.4, max_steps=60, tilt=tilt,
                             until=lambda: int(round(self.joint(LIGHTBULB))) == want
                             and abs(self.joint(SWITCH) - (0.088 if up else 0.0)) < 0.03)
        self._set_phase("retreat")
        back = np.array([0, -0.04, 0.0]) if up else np.array([0, -0.03, 0.03])
        yield from self.move(self.tcp + back, GRIPPER_CLOSE, None, tol=0.01, tilt=tilt)

    def _turn_on_lightbulb(self):
        yield from self._switch(up=True)

    def _turn_off_lightbulb(self):
        yield from self._switch(up=False)

    def _press_button(self):
        from sims.calvin.env import LED
        start = int(round(self.scene0[LED]))
        top = BUTTON_TOP
        cy = -(TIP_Y[0] + TIP_Y[1]) / 2
        yield from self._above([top[0], top[1] + cy], GRIPPER_CLOSE, None)
        self._set_phase("over button")
        yield from self.move([top[0], top[1] + cy, top[2] + 0.03 + TIP_BELOW_TCP], GRIPPER_CLOSE, None,
                             tol=0.005, speed=0.8)
        self._set_phase("press")
        yield from self.move([top[0], top[1] + cy, top[2] - 0.016 + TIP_BELOW_TCP], GRIPPER_CLOSE, None,
                             tol=0.003, speed=0.3, max_steps=40,
                             until=lambda: int(round(self.joint(LED))) != start)
        self._set_phase("lift")
        yield from self.move([top[0], top[1] + cy, top[2] + 0.05 + TIP_BELOW_TCP], GRIPPER_CLOSE, None,
                             tol=0.01, speed=0.6)

    def _turn_on_led(self):
        yield from self._press_button()

    def _turn_off_led(self):
        yield from self._press_button()


def run_episode(env: CalvinEnv, seed, noise: float = 0.0, rng: np.random.Generator | None = None,
                record: bool = False, max_steps: int | None = None):
    """One expert rollout from `env.reset(seed)` (a seed, or a state: sims.calvin.env.initial_state).
    Returns (success, steps, Demo or None, reason) like sims.libero.expert.run_episode.

    `noise`: std of Gaussian noise added to the executed xyz/euler actions (the recorded label stays
    the expert's, DART-style). `record`: keep the rollout as a `formats.demos.Demo` (sims.calvin.record.calvin_demo:
    actions, 47-D states, both cameras, CALVIN proprio), returned when the episode succeeds.
    """
    from sims.calvin.record import CalvinRecorder
    if rng is None:
        rng = np.random.default_rng(int(seed) if isinstance(seed, (int, np.integer)) else 0)
    obs = env.reset(seed)
    expert = CalvinExpert(env)
    expert.reset()
    rec = None
    if record:
        rec = CalvinRecorder(env)
        rec.start(obs)
    success, steps, reason = expert_rollout(env, expert, obs, rec, noise, rng, max_steps or env.max_steps)
    demo = rec.demo() if rec is not None and success else None
    return success, steps, demo, reason


def coverage(tasks=TASKS, episodes: int = 50, first_seed: int = 0, verbose: bool = False) -> list[dict]:
    """Expert success per task over seeds first_seed..first_seed+episodes-1 (no rendering)."""
    rows = []
    for task in tasks:
        with CalvinEnv(task, render=False) as env:
            ok, steps, secs, reasons = 0, [], [], {}
            for seed in range(first_seed, first_seed + episodes):
                t0 = time.perf_counter()
                success, n, _, reason = run_episode(env, seed)
                secs.append(time.perf_counter() - t0)
                if success:
                    ok += 1
                    steps.append(n)
                else:
                    reasons[seed] = reason
                    if verbose:
                        print(f"  {task} seed {seed}: {reason}", file=sys.stderr)
            rows.append({"task": task, "success": ok, "episodes": episodes,
                         "mean_steps": float(np.mean(steps)) if steps else None,
                         "seconds_per_episode": float(np.mean(secs)), "failures": reasons})
            if verbose:
                r = rows[-1]
                print(f"{task}: {ok}/{episodes}, mean steps {r['mean_steps']}, "
                      f"{r['seconds_per_episode']:.2f} s/episode",
                      file=sys.stderr)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sims.calvin.expert", description="CALVIN expert coverage")
    ap.add_argument("--tasks", default=",".join(TASKS))
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="write the rows here")
    args = ap.parse_args(argv)
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    rows = coverage(tasks, args.episodes, args.first_seed, verbose=True)
    print("| task | success | mean steps | s/episode |\n|---|---|---|---|")
    for r in rows:
        ms = f"{r['mean_steps']:.1f}" if r["mean_steps"] is not None else "-"
        print(f"| {r['task']} | {r['success']}/{r['episodes']} | {ms} | {r['seconds_per_episode']:.2f} |")
    if args.json:
        write_json(args.json, rows, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
