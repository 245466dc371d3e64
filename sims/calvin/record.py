"""Record a CALVIN rollout (sims/calvin/env.py) as a `Demo` in the official LIBERO layout, with CALVIN's
values (see `calvin_demo`)."""
from __future__ import annotations

import numpy as np

from formats.demos import Demo
from sims.calvin.env import PROPRIO_INDEX, ROBOT_OBS
from sims.record import StepRows


def calvin_demo(actions, states, agentview, wrist, init_state=None) -> Demo:
    """A CALVIN trajectory as a `Demo` (the fields' CALVIN meaning, sims/calvin/env.py's state layout):

        actions         rel_actions (T, 7): xyz x 2 cm, euler x 0.05 rad, gripper +1 open / -1 close
        states          (T, 47) float64 (render_state re-renders them)
        ee_states       TCP position + TCP euler xyz (T, 6)      = proprio[:6]
        gripper_states  opening width (m), last gripper action   = proprio[6:8]
        joint_states    the 7 arm joints (T, 7)
        robot_states    CALVIN's 15-D robot_obs (T, 15)
    so `Demo.proprio` is the environment's 8-D CALVIN proprio, exactly what a live policy sees."""
    states = np.asarray(states, np.float64)
    proprio = states[:, list(PROPRIO_INDEX)].astype(np.float32).astype(np.float64)   # as obs["proprio"] holds it
    return Demo(actions=np.asarray(actions, np.float64), states=states, agentview=np.asarray(agentview, np.uint8),
                wrist=np.asarray(wrist, np.uint8), ee_states=proprio[:, :6], gripper_states=proprio[:, 6:8],
                joint_states=states[:, 7:14].copy(), robot_states=states[:, ROBOT_OBS].copy(),
                init_state=np.array(states[0] if init_state is None else init_state, np.float64))


class CalvinRecorder(StepRows):
    """A CALVIN rollout (sims.calvin.env.CalvinEnv), same interface as `Recorder`. Without rendering
    (render=False: the expert's own checks) the demo's images are empty, (T, 0, 0, 3)."""

    def __init__(self, env):
        super().__init__(("actions", "states", "agentview", "wrist"))
        self.env = env
        self.init_state: np.ndarray | None = None

    def start(self, obs: dict) -> None:
        self.init_state = np.array(obs["state"])
        self._clear()

    def add(self, obs: dict, action: np.ndarray) -> None:
        r = self._rows
        r["actions"].append(np.asarray(action, np.float64))
        r["states"].append(obs["state"])
        empty = np.zeros((0, 0, 3), np.uint8)
        r["agentview"].append(obs.get("agentview", empty))
        r["wrist"].append(obs.get("wrist", empty))

    def demo(self) -> Demo:
        a = self._stacked()
        return calvin_demo(a["actions"], a["states"], a["agentview"], a["wrist"], self.init_state)
