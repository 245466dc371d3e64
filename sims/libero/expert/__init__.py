"""A scripted expert for LIBERO driven by the task's BDDL goal, using privileged simulator state. The package
by skill: `motion` (robot state, motion primitives, constants), `articulated` (drawers, doors, knobs),
`pick_place` (grasps, pushes, carry and release); `Expert` mixes them and plans the goals.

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

import numpy as np

from sims.libero.bddl_goals import Goal, Scene, order_goals
from sims.libero.expert.articulated import Articulated
from sims.libero.expert.motion import Motion
from sims.libero.expert.pick_place import PickPlace
from sims.protocols import ExpertFailure, PlanExpert, expert_rollout  # noqa: F401 - ExpertFailure: part of this module's interface


class Expert(Articulated, PickPlace, Motion, PlanExpert):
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
    success, steps, reason = expert_rollout(env, expert, obs, rec, noise, rng, max_steps or env.max_steps)
    demo = None
    if rec is not None and success:
        demo = rec.demo()
        demo.extra_attrs["expert_reset_seed"] = reset_seed
    return success, steps, demo, reason
