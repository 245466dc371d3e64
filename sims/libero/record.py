"""Record a LIBERO rollout (sims/libero/env.py) as a `Demo` in the official layout (obs t is seen before action t)."""
from __future__ import annotations

import numpy as np

from formats.demos import Demo
from sims.record import StepRows


class Recorder(StepRows):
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
