"""Record an environment rollout as a `Demo` in the official layout (obs t is seen before action t).

`Recorder` records a LIBERO rollout (sims/env.py); `CalvinRecorder` a CALVIN one (sims/calvin.py), into
the same layout with CALVIN's values (see its docstring).
"""
from __future__ import annotations

import numpy as np

from .demos import Demo


class _Rows:
    """Per-step rows of a rollout, stacked into arrays at the end (the part both recorders share)."""

    def __init__(self, keys: tuple[str, ...]):
        self._rows: dict[str, list] = {k: [] for k in keys}

    def _clear(self) -> None:
        for v in self._rows.values():
            v.clear()

    def __len__(self) -> int:
        return len(self._rows["actions"])

    def _stacked(self) -> dict[str, np.ndarray]:
        if not len(self):
            raise ValueError("no steps recorded")
        return {k: np.stack(v) for k, v in self._rows.items()}


class Recorder(_Rows):
    """    rec = Recorder(env); obs = env.reset(i); rec.start(obs)
    loop:  rec.add(obs, action); obs, success, done = env.step(action)
           demo = rec.demo()
    """

    def __init__(self, env):
        if not env.render_enabled:
            raise ValueError("Recorder needs an environment with rendering on (render=True)")
        super().__init__(("actions", "states", "agentview", "wrist", "ee_states", "gripper_states", "joint_states",
                          "robot_states"))
        self.env = env
        self.model_file = ""
        self.init_state: np.ndarray | None = None

    def start(self, obs: dict) -> None:
        """Call right after reset: remembers the model XML and the initial state."""
        self.model_file = self.env.sim.model.get_xml()
        self.init_state = np.array(obs["state"])
        self._clear()

    def add(self, obs: dict, action: np.ndarray) -> None:
        raw = self.env.raw_obs
        r = self._rows
        r["actions"].append(np.asarray(action, np.float64))
        r["states"].append(obs["state"])
        r["agentview"].append(obs["agentview"])
        r["wrist"].append(obs["wrist"])
        r["ee_states"].append(obs["proprio"][:6].astype(np.float64))
        r["gripper_states"].append(np.asarray(raw["robot0_gripper_qpos"], np.float64))
        r["joint_states"].append(np.asarray(raw["robot0_joint_pos"], np.float64))
        r["robot_states"].append(np.concatenate([raw["robot0_gripper_qpos"], raw["robot0_eef_pos"],
                                                 raw["robot0_eef_quat"]]).astype(np.float64))

    def demo(self) -> Demo:
        a = self._stacked()
        return Demo(actions=a["actions"], states=a["states"], agentview=a["agentview"], wrist=a["wrist"],
                    ee_states=a["ee_states"], gripper_states=a["gripper_states"], joint_states=a["joint_states"],
                    robot_states=a["robot_states"], model_file=self.model_file, init_state=self.init_state)


def calvin_demo(actions, states, agentview, wrist, init_state=None) -> Demo:
    """A CALVIN trajectory as a `Demo` (the fields' CALVIN meaning, sims/calvin.py's state layout):

        actions         rel_actions (T, 7): xyz x 2 cm, euler x 0.05 rad, gripper +1 open / -1 close
        states          (T, 47) float64 (render_state re-renders them)
        ee_states       TCP position + TCP euler xyz (T, 6)      = proprio[:6]
        gripper_states  opening width (m), last gripper action   = proprio[6:8]
        joint_states    the 7 arm joints (T, 7)
        robot_states    CALVIN's 15-D robot_obs (T, 15)
    so `Demo.proprio` is the environment's 8-D CALVIN proprio, exactly what a live policy sees."""
    from .calvin import PROPRIO_INDEX, ROBOT_OBS
    states = np.asarray(states, np.float64)
    proprio = states[:, list(PROPRIO_INDEX)].astype(np.float32).astype(np.float64)   # as obs["proprio"] holds it
    return Demo(actions=np.asarray(actions, np.float64), states=states, agentview=np.asarray(agentview, np.uint8),
                wrist=np.asarray(wrist, np.uint8), ee_states=proprio[:, :6], gripper_states=proprio[:, 6:8],
                joint_states=states[:, 7:14].copy(), robot_states=states[:, ROBOT_OBS].copy(),
                init_state=np.array(states[0] if init_state is None else init_state, np.float64))


class CalvinRecorder(_Rows):
    """A CALVIN rollout (sims.calvin.CalvinEnv), same interface as `Recorder`. Without rendering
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
