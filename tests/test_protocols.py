"""Both simulators implement the one environment and expert interface (sims/protocols.py), and the code
they share there behaves as each simulator's own copy did."""
from __future__ import annotations

import inspect

import numpy as np
import pytest

from sims.calvin.env import CalvinEnv
from sims.calvin.expert import CalvinExpert
from sims.libero.env import LiberoEnv
from sims.libero.expert import Expert
from sims.protocols import Expert as ExpertProtocol
from sims.protocols import ExpertFailure, PlanExpert, SimEnv, ViewedEnv
from sims.views import View, resolve_views


def _members(proto) -> list[str]:
    return sorted(n for n in proto.__dict__ if not n.startswith("_") and n not in ("failure",))


@pytest.mark.parametrize("cls", [LiberoEnv, CalvinEnv])
def test_environments_implement_the_protocol(cls):
    assert issubclass(cls, ViewedEnv)
    members = _members(SimEnv)
    assert len(members) == 9, members
    for name in members:
        assert hasattr(cls, name), f"{cls.__name__} lacks {name}"
        want = getattr(SimEnv, name)
        if callable(want) and not isinstance(want, property):
            need = [p for p in inspect.signature(want).parameters.values() if p.default is inspect.Parameter.empty]
            have = inspect.signature(getattr(cls, name)).parameters
            assert len([p for p in have.values() if p.default is inspect.Parameter.empty]) <= len(need), name
            assert len(have) >= len(need), name


@pytest.mark.parametrize("cls", [Expert, CalvinExpert])
def test_experts_share_the_plan_stepping(cls):
    assert issubclass(cls, PlanExpert)
    assert "act" not in Expert.__dict__
    for name in _members(ExpertProtocol):
        assert hasattr(cls, name)


class _Env(ViewedEnv):
    def __init__(self):
        self.applied = []
        self.built = False
        self._view = self._as_view("original")

    def _views(self, view):
        return [view] if isinstance(view, View) else resolve_views(view, "libero")

    def _camera_built(self):
        return self.built

    def _apply_view(self):
        self.applied.append(self._view.name)


def test_viewed_env_applies_a_view_once_the_camera_exists():
    e = _Env()
    e.set_view("unseen_left")
    assert e.view.name == "unseen_left" and e.applied == []   # no camera yet: remembered only
    e.built = True
    e.set_view("unseen_right")
    assert e.applied == ["unseen_right"]
    with pytest.raises(ValueError, match="expected one view, got [2-9]"):
        e.set_view("original,unseen_left")
    assert e.view.name == "unseen_right"


class _Plan(PlanExpert):
    def __init__(self, plan):
        self.make = plan

    def reset(self):
        self.phase = "start"
        self.failure = None
        self._plan = self.make()

    def _hold(self):
        return np.r_[np.zeros(6), -1.0]


def test_plan_expert_steps_clips_and_holds_after_a_failure():
    def plan():
        yield np.full(7, 3.0)
        raise ExpertFailure("grasp missed")
    ex = _Plan(plan)
    assert ex.act().tolist() == [1.0] * 7          # reset on first use, clipped to [-1, 1]
    assert ex.act().tolist() == [0, 0, 0, 0, 0, 0, -1.0] and ex.failure == "grasp missed"
    assert ex.act().tolist() == [0, 0, 0, 0, 0, 0, -1.0]


def test_plan_expert_turns_a_bug_into_a_failure():
    def plan():
        ex.phase = "carry"
        yield np.zeros(7)
        raise KeyError("rim")
    ex = _Plan(plan)
    ex.act()
    ex.act()
    assert ex.failure == "expert error in carry: KeyError: 'rim'"


def test_the_calvin_installer_finds_the_repository_root():
    """sims/calvin/install.py looks for shared/third_party beside or inside the repository: its ROOT must be
    the repository (a move of the file once left it at sims/, and every CALVIN test skipped silently)."""
    from sims.calvin.install import ROOT
    assert (ROOT / "pyproject.toml").is_file() and (ROOT / "sims" / "calvin" / "install.py").is_file()
