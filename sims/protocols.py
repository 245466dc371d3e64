"""The one environment interface and the one scripted-expert interface, which every simulator implements
(LIBERO: sims/libero/env.py `LiberoEnv`, sims/libero/expert/ `Expert`; CALVIN: sims/calvin/env.py
`CalvinEnv`, sims/calvin/expert.py `CalvinExpert`), and the code they share.

A new simulator is a subpackage whose environment implements `SimEnv` (its class may extend `ViewedEnv`
for the camera-view handling), whose expert implements `Expert` (extending `PlanExpert`), and one
`Simulator(...)` line in sims/suites.py naming them. tests/test_protocols.py checks both simulators
against these protocols.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from sims.views import View


@runtime_checkable
class SimEnv(Protocol):
    """What the stages use of an environment. Observations are dicts: `agentview`, `wrist` (uint8, upright),
    `proprio` (8,), `state` (the flat simulator state that `render_state` re-renders)."""

    @property
    def view(self) -> View: ...
    def set_view(self, view: str | View) -> None: ...
    def camera(self, name: str = ...): ...                       # CameraInfo: K, world_from_camera
    def reset(self, init_state=..., settle_steps: int | None = None) -> dict: ...
    def step(self, action: np.ndarray) -> tuple[dict, bool, bool]: ...   # (obs, success, done)
    def render_state(self, state: np.ndarray) -> dict: ...
    def render_camera(self, state: np.ndarray, camera: str = ...) -> np.ndarray: ...
    def render_geometry(self, state: np.ndarray, size: int) -> list: ...  # per camera: sims.geometry.Geometry
    def close(self) -> None: ...


@runtime_checkable
class Expert(Protocol):
    """A closed-loop scripted policy for one environment: `reset()` after every `env.reset()`, then
    `act(obs)` each step; `failure` says why it gave up (None while it has not)."""
    failure: str | None

    def reset(self) -> None: ...
    def act(self, obs: dict | None = None) -> np.ndarray: ...


class ExpertFailure(Exception):
    """The expert gave up on a sub-goal (the message says which and why)."""


class ViewedEnv:
    """Camera-view handling both environments share: `view`, `set_view` and the one-view check. A subclass
    says how a VIEWS= string resolves in its simulator (`_views`), whether its camera exists yet
    (`_camera_built`) and how a view is applied to it (`_apply_view`)."""
    _view: View

    def _views(self, view: str | View) -> list[View]:
        raise NotImplementedError

    def _camera_built(self) -> bool:
        raise NotImplementedError

    def _apply_view(self) -> None:
        raise NotImplementedError

    def _as_view(self, view: str | View) -> View:
        views = self._views(view)
        if len(views) != 1:
            raise ValueError(f"expected one view, got {len(views)} from {view!r}")
        return views[0]

    @property
    def view(self) -> View:
        return self._view

    def set_view(self, view: str | View) -> None:
        """Move the movable camera; takes effect now and survives every later reset."""
        self._view = self._as_view(view)
        if self._camera_built():
            self._apply_view()


class PlanExpert:
    """The stepping both scripted experts share: `reset()` builds `self._plan`, a generator of actions;
    `act` takes its next action, and after the plan ends or fails holds still (`_hold`). A bug in one plan
    (any exception) ends that plan as a failure instead of a long generation run."""
    phase: str = "idle"
    failure: str | None = None
    _plan = None

    def reset(self) -> None:
        raise NotImplementedError

    def _hold(self) -> np.ndarray:
        raise NotImplementedError

    def act(self, obs: dict | None = None) -> np.ndarray:
        """Next action (7,) in [-1, 1]. After the plan ends (or fails) it holds still."""
        if self._plan is None:
            self.reset()
        try:
            action = next(self._plan)
        except StopIteration:
            self._plan = iter(())
            action = self._hold()
        except ExpertFailure as e:
            self.failure = str(e)
            self._plan = iter(())
            action = self._hold()
        except Exception as e:  # noqa: BLE001 - a bug in one plan must not kill a long generation run
            self.failure = f"expert error in {self.phase}: {type(e).__name__}: {e}"
            self._plan = iter(())
            action = self._hold()
        return np.clip(np.asarray(action, np.float64), -1.0, 1.0)


def expert_rollout(env: SimEnv, expert: Expert, obs: dict, recorder=None, noise: float = 0.0,
                   rng: np.random.Generator | None = None, limit: int = 0) -> tuple[bool, int, str | None]:
    """The scripted-expert episode loop both simulators' `run_episode` run, from the first observation `obs`
    (the env reset, the expert reset): at most `limit` steps of `expert.act`, each executed with Gaussian
    noise of std `noise` on the six arm dimensions (clipped to [-1, 1]) while `recorder.add` keeps the
    expert's own action as the label (DART, Laskey et al. 2017: the noise pushes the robot off the expert's
    path and the correction is the label); it stops on success or the expert's failure.
    Returns (success, steps, failure reason or None)."""
    success, steps = False, 0
    for steps in range(1, limit + 1):
        action = expert.act(obs)
        executed = action
        if noise > 0:
            executed = action.copy()
            executed[:6] = np.clip(executed[:6] + rng.normal(0.0, noise, 6), -1.0, 1.0)
        if recorder is not None:
            recorder.add(obs, action)       # the label: the expert's action (the executed one without noise)
        obs, success, done = env.step(executed)
        if success or expert.failure is not None:
            break
    reason = None if success else (expert.failure or f"timeout after {steps} steps in phase {expert.phase}")
    return success, steps, reason
