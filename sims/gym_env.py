"""The project's simulators as gymnasium environments: any camera view, any placement, one id per suite.

    import gymnasium
    env = gymnasium.make("geoaware/LIBERO-Object-v0", task=0, view="unseen_left", placement="wide")
    obs, info = env.reset(seed=100000)          # the same seed: the same first observation, pixel for pixel
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Ids: `geoaware/LIBERO-Spatial-v0`, `-Object-v0`, `-Goal-v0`, `-Long-v0`, `-90-v0`, `geoaware/CALVIN-D-v0`,
registered when this module is imported. gymnasium 1.x (LIBERO needs >= 1.0) no longer loads plugin
entry points, so `import gymnasium` alone cannot register them: `import sims.gym_env` first, or name the
module in the id, `gymnasium.make("sims.gym_env:geoaware/LIBERO-Object-v0", ...)`, which imports it.

Options: `task` an index or a name of the suite; `view` any named or parametric view (`original`,
`unseen_left`, `yaw=30,elev=10`, ...: sims/views.py); `placement` LIBERO `fixed` (the seed picks one of
LIBERO's 50 init states, seed % 50), `sampled` or `wide` (the seed draws the scene, sims/libero/placement.py);
CALVIN `seeded` or `wide`; `image_size` the render size (LIBERO 128, CALVIN 200); `max_steps` the
episode limit (the suite's).

Observations (a Dict space): `agentview` and `wrist` (H, W, 3) uint8, upright (the policy's orientation;
LIBERO's own `agentview_image` is upside down, LeRobot's `observation.images.image` rotated 180 degrees:
common/conventions.py); `proprio` (8,) float32 (LIBERO: eef position, axis-angle, gripper qpos = LeRobot's
`observation.state`; CALVIN: sims/calvin/env.py); `state` the flat simulator state (privileged: only the
state control reads it); `instruction` the task's language instruction. Action: (7,) in [-1, 1] (LIBERO:
OSC deltas + gripper, -1 open; CALVIN: rel_actions, +1 open). Reward 1 on success; `terminated` on
success, `truncated` at the step limit. `info`: success, seed, placement, instruction, task.

Each reset goes through `sims.pool.start_episode`, the function `make eval`'s workers use, so an episode
here starts exactly where the same seed's evaluation episode starts.
"""
from __future__ import annotations

import string

import numpy as np

from common.conventions import ACTION_DIM

SUITE_IDS = {"spatial": "LIBERO-Spatial", "object": "LIBERO-Object", "goal": "LIBERO-Goal", "long": "LIBERO-Long",
             "90": "LIBERO-90", "calvin": "CALVIN-D"}
NAMESPACE = "geoaware"
VERSION = "v0"


def env_id(suite: str) -> str:
    return f"{NAMESPACE}/{SUITE_IDS[suite]}-{VERSION}"


def _gym():
    try:
        import gymnasium
    except ImportError:
        raise ImportError("the gymnasium environments need the `gymnasium` package (make setup installs it)") from None
    return gymnasium


class GeoAwareEnv(_gym().Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, suite: str = "object", task: int | str = 0, view: str = "original", placement: str | None = None,
                 image_size: int | None = None, max_steps: int | None = None, render_mode: str | None = "rgb_array"):
        gym = _gym()
        from sims.suites import check_placement, default_placement, get_suite, get_task, simulator
        self.suite = get_suite(suite).name
        sim = simulator(self.suite)
        self.placement = default_placement(self.suite, placement)
        check_placement(self.suite, self.placement)
        self.task = get_task(self.suite, task)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r}: valid: rgb_array (or None)")
        self.render_mode = render_mode
        size = sim.render_size if image_size is None else int(image_size)
        from sims.suites import make_env
        self._env = make_env(self.suite, self.task.index, image_size=size, max_steps=max_steps)
        self._env.set_view(view)   # refuses an unknown view in one line, listing the valid ones
        self.view = self._env.view
        self.max_steps = self._env.max_steps
        self.instruction = self.task.language
        self._seed = None
        self._obs = None
        state_dim = len(self._initial_state_size())
        image = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)
        self.observation_space = gym.spaces.Dict({
            "agentview": image, "wrist": image,
            "proprio": gym.spaces.Box(-np.inf, np.inf, (8,), np.float32),
            "state": gym.spaces.Box(-np.inf, np.inf, (state_dim,), np.float64),
            "instruction": gym.spaces.Text(max_length=512, min_length=1, charset=string.printable),
        })
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)

    def _initial_state_size(self) -> np.ndarray:
        from sims.pool import start_episode
        obs = start_episode(self._env, self.view, 0, self.placement)   # builds the scene once
        return obs["state"]

    def _observation(self, obs: dict) -> dict:
        return {"agentview": obs["agentview"], "wrist": obs["wrist"], "proprio": np.asarray(obs["proprio"], np.float32),
                "state": np.asarray(obs["state"], np.float64), "instruction": self.instruction}

    def _info(self, success: bool) -> dict:
        return {"success": bool(success), "seed": self._seed, "placement": self.placement,
                "instruction": self.instruction, "task": self.task.name}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """A new episode from placement seed `seed` (default: the next one after the last, from 0)."""
        super().reset(seed=seed)
        from sims.pool import start_episode
        if seed is None:
            seed = 0 if self._seed is None else self._seed + 1
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        self._seed = int(seed)
        init = self._seed % len(self._env.init_states) if self.placement == "fixed" else self._seed
        self._obs = start_episode(self._env, self.view, init, self.placement)
        return self._observation(self._obs), self._info(False)

    def step(self, action):
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        obs, success, done = self._env.step(np.asarray(action, dtype=np.float64))
        self._obs = obs
        return self._observation(obs), float(success), bool(success), bool(done and not success), self._info(success)

    def render(self):
        return None if self._obs is None else self._obs["agentview"].copy()

    def close(self):
        if getattr(self, "_env", None) is not None:
            self._env.close()
            self._env = None


def register_envs() -> None:
    """The `gymnasium.envs` entry point: one id per suite (keyword arguments pass through to GeoAwareEnv;
    the environment truncates at its own step limit)."""
    gym = _gym()
    for suite in SUITE_IDS:
        if env_id(suite) not in gym.registry:
            gym.register(env_id(suite), entry_point="sims.gym_env:GeoAwareEnv", kwargs={"suite": suite})


register_envs()
