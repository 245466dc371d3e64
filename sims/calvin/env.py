"""CALVIN (environment D, mees/calvin_env on PyBullet) behind the interface of `sims.libero.env.LiberoEnv`.

    env = CalvinEnv("open_drawer", view="unseen_left", image_size=200)
    obs = env.reset(seed=3)              # seeded scene of env D in which the task's precondition holds
    obs, success, done = env.step(action)   # action: CALVIN rel_actions (below)
    obs["agentview"], obs["wrist"]       # (H, W, 3) uint8, upright: static camera, gripper camera
    obs["proprio"]                       # (8,) float32 (below)
    obs["state"]                         # (47,) float64, determines the scene (below)
    env.render_state(state)              # the observation of a stored state, no physics step
    CalvinEnv(..., geometry=196)         # also obs["geometry"]: depth + roles per camera (sims/geometry.py)

Cameras: `agentview` is calvin_env's static camera (fov 10 deg, 4.1 m from the table) rendered at
image_size; `wrist` its gripper camera (fov 75 deg) rendered at calvin_env's 84x84 and resized
(bilinear) to image_size. PyBullet returns images upright (row 0 = top): no flip. Renderer: PyBullet's
TinyRenderer (CPU), as calvin_env with use_egl=false.

Tasks: the 8 of the GeoAware-VLA CALVIN protocol (`TASKS`); success is calvin_env's own task oracle
(`calvin_env.envs.tasks.Tasks` configured by CALVIN's `new_playtable_tasks.yaml`) comparing the info at
reset with the current info, as CALVIN's evaluation does. Instructions: CALVIN's validation
annotations (`new_playtable_validation.yaml`, one per task). Episode limit: 360 steps (CALVIN's).

Action (7,), CALVIN's `rel_actions`: xyz delta of the TCP target in world frame, 1.0 = 2 cm
(`max_rel_pos` 0.02, i.e. metres x50); euler-xyz delta of the target orientation, 1.0 = 0.05 rad
(`max_rel_orn`, i.e. radians x20); both clipped to [-1, 1]; gripper +1 = open, -1 = close (the
opposite sign of LIBERO's), thresholded at 0. calvin_env adds the deltas to its *target* pose
(`use_target_pose`), not to the measured one; the target is part of `state`.

Proprio (8,): CALVIN's robot_obs[[0..6, 14]] = TCP position (3), TCP euler xyz (3, as PyBullet
returns it: x is near +-pi and wraps), gripper opening width (1, metres), last gripper action
(1, +-1). Computable from the official dataset's `robot_obs`.

State (47,) float64:
    [0:15]  robot_obs: tcp pos (3), tcp euler (3), gripper width, 7 arm joints, gripper action
    [15:39] scene_obs: slider, drawer, button, switch joints, lightbulb, led (0/1), then
            red, blue, pink block pose (pos 3 + euler 3 each)
    [39:41] the two finger joints (calvin_env resets both to width/2; stored for exact re-rendering)
    [41:47] the controller's target pose (pos 3, euler 3)
`state[:39]` is CALVIN's own robot_obs + scene_obs layout; `render_state` and `reset` also accept
such a 39-vector (fingers then symmetric, target = the TCP pose), e.g. from the official dataset.
Velocities are not part of it: `reset(state)` starts at rest, `render_state(state)` only renders.
The TCP pose in robot_obs (and the gripper camera pose) is forward kinematics of the joint positions;
calvin_env's own robot_obs reads PyBullet's link state, one physics substep (1/240 s) behind the
joints (up to ~3 mm at full speed), which would make a re-rendered state differ from the live one.

Seeded reset: `initial_state(seed)` draws the logical state of every fixture (slider left/right,
drawer open/closed, lightbulb, led), forces the task's precondition, jitters each joint inside its
logical state, and places the three blocks on calvin_env's surfaces (table, inside the slider cabinet
left/right) at least 10 cm apart with a random yaw. The robot starts at calvin_env's initial pose,
gripper open. Every reset first empties the contact manifolds (bodies parked apart, one collision
pass: PyBullet's restoreState keeps the cached contact points of pairs its snapshot has none for), then
restores a snapshot taken after loading (positions, velocities); overlapping pairs are sorted
(deterministicOverlappingPairs), so an episode never depends on the one before it: a seed's episode is
the same, bit for bit, first after construction or later (gymnasium's check_env passes).
Placement `wide` (WIDE_RANGES): the same scene with the task's own door or switch anywhere from which
the oracle's move is still possible (the drawer 0-7 cm open for open_drawer, the slider 0-10 cm from its
end for move_slider_left, ...), so a policy must see where the handle is; `seeded` keeps it within 2 cm
of the end of its travel, where a blind policy can find it from memory.

Views move only the static camera, about the pivot where its optical axis meets the table top:
`original` (calvin_env's `static` camera, bit for bit), `CALVIN_UNSEEN`, the camera-shift levels
(`level1a`..`level5b`: orbit, distance and an in-place pan / tilt) and parametric
`yaw=..,elev=..,dist=..[,fovy=..]` (the `sims.views` orbit). Unlike LIBERO's agentview, CALVIN's
static camera is rolled (32.5 deg); an orbit here turns the whole camera rigidly about the pivot, so the
roll seen in the image stays the original's (views.View.pose would level it).
"""
from __future__ import annotations

import contextlib
import io
import math
import os
import time
import warnings
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from sims.calvin.install import CalvinNotInstalled, CalvinPaths, require
from common.conventions import ACTION_DIM
from sims.protocols import ViewedEnv
from sims.views import CALVIN_UNSEEN, CameraInfo, View, mat_to_quat, resolve_views

TASKS = ("open_drawer", "close_drawer", "turn_on_lightbulb", "turn_off_lightbulb",
         "turn_on_led", "turn_off_led", "move_slider_left", "move_slider_right")
SUITE = "calvin"
FAMILY = "calvin"
MAX_STEPS = 360          # CALVIN's evaluation: 360 steps per subtask, 30 Hz control
IMAGE_SIZE = 200         # BAKU's CALVIN static image size (GeoAware-VLA uses 198)
WRIST_RENDER_SIZE = 84   # calvin_env's gripper camera resolution; resized to image_size
PROPRIO_DIM = 8
ROBOT_OBS_DIM, SCENE_OBS_DIM = 15, 24
STATE_DIM = 47
ROBOT_OBS, SCENE_OBS = slice(0, 15), slice(15, 39)
FINGERS, TARGET = slice(39, 41), slice(41, 47)
PROPRIO_INDEX = (0, 1, 2, 3, 4, 5, 6, 14)
GRIPPER_OPEN, GRIPPER_CLOSE = 1.0, -1.0

# scene_obs indices (calvin_scene_D: doors slide, drawer; button; switch; lights lightbulb, led; 3 blocks)
SLIDER, DRAWER, BUTTON, SWITCH, LIGHTBULB, LED = range(6)
BLOCKS = ("block_red", "block_blue", "block_pink")   # poses at scene_obs[6 + 6 i : 12 + 6 i]

# Seeded fixture states. Joint ranges in env D (global scaling 0.8): slider 0..0.28 (0 = right),
# drawer 0..0.22 (0 = closed), switch 0..0.088 (the lightbulb is on while the switch is above half way),
# button 0..0.02 (each press toggles the led). CALVIN's evaluation uses slider left 0.28, drawer open 0.22,
# switch on 0.088; the seed adds a little jitter inside the same logical state.
FIXTURE_RANGES = {
    "slider_right": (0.0, 0.02), "slider_left": (0.26, 0.28),
    "drawer_closed": (0.0, 0.02), "drawer_open": (0.20, 0.22),
    "switch_off": (0.0, 0.01), "switch_on": (0.078, 0.088),
}
PRECONDITIONS = {     # task -> the logical fixture state reset() forces (the rest is drawn by the seed)
    "open_drawer": ("drawer", "closed"), "close_drawer": ("drawer", "open"),
    "turn_on_lightbulb": ("lightbulb", 0), "turn_off_lightbulb": ("lightbulb", 1),
    "turn_on_led": ("led", 0), "turn_off_led": ("led", 1),
    "move_slider_left": ("slider", "right"), "move_slider_right": ("slider", "left"),
}
# Placement `wide`: the task's own fixture starts anywhere from which the oracle's move is still possible
# (task -> scene_obs index, low, high), so where the handle is must be seen. calvin_env's oracle wants a
# door moved by 0.15 (slider, range 0..0.28) or 0.12 (drawer, 0..0.22); the ranges keep a 3 cm margin.
# The switch's lightbulb flips at half its 0.088 travel. The button has no resting position to vary:
# the led tasks' wide scenes are their seeded ones.
WIDE_RANGES = {
    "move_slider_left": (SLIDER, 0.0, 0.10), "move_slider_right": (SLIDER, 0.18, 0.28),
    "open_drawer": (DRAWER, 0.0, 0.07), "close_drawer": (DRAWER, 0.15, 0.22),
    "turn_on_lightbulb": (SWITCH, 0.0, 0.034), "turn_off_lightbulb": (SWITCH, 0.054, 0.088),
}
# The table link each task acts on: the `target` of the oracle backbone's roles (sims/geometry.py).
TARGET_LINKS = {"open_drawer": "drawer_link", "close_drawer": "drawer_link", "turn_on_lightbulb": "switch_link",
                "turn_off_lightbulb": "switch_link", "turn_on_led": "button_link", "turn_off_led": "button_link",
                "move_slider_left": "slide_link", "move_slider_right": "slide_link"}
TABLE_TOP_Z = 0.44      # env D's table top: where the blocks rest (PyBullet's rays miss its concave mesh)
BLOCK_MIN_DIST = 0.10   # metres between block centres when the seed places them (no initial contacts)

# Unseen static-camera views (orbits about the pivot): sims/views.py's `calvin` family, CALVIN_UNSEEN.


@dataclass(frozen=True)
class CalvinTask:
    """One of the 8 tasks, as `sims.suites.get_task("calvin", ...)` returns it (LIBERO's Task-like)."""
    suite: str
    index: int
    name: str
    language: str
    family: str = FAMILY

    def file_attrs(self, image_size: int | None = None) -> dict:
        """The `data` attributes of this task's demo file (formats/demos.py), LIBERO's keys with CALVIN's values."""
        import json
        env_kwargs = {"scene": "calvin_scene_D", "robot": "panda_longer_finger", "image_size": image_size,
                      "wrist_render_size": WRIST_RENDER_SIZE, "control_freq": 30, "action": "rel_actions",
                      "state": f"{STATE_DIM}-D: robot_obs 15, scene_obs 24, fingers 2, target pose 6 (sims/calvin/env.py)"}
        return {"env_name": "calvin_scene_D",
                "problem_info": json.dumps({"problem_name": f"calvin_{self.name}", "domain_name": "calvin",
                                            "language_instruction": self.language}),
                "bddl_file_name": "", "bddl_file_content": "",
                "env_args": json.dumps({"type": "calvin", "env_name": "calvin_scene_D", "problem_name": self.name,
                                        "env_kwargs": env_kwargs})}


def _check_task(task) -> str:
    if isinstance(task, CalvinTask):
        task = task.name
    if isinstance(task, (int, np.integer)) and 0 <= int(task) < len(TASKS):
        return TASKS[int(task)]
    if isinstance(task, str) and task in TASKS:
        return task
    raise ValueError(f"unknown CALVIN task {task!r}; valid: {', '.join(TASKS)} (or an index 0..{len(TASKS) - 1})")


@lru_cache(maxsize=1)
def _annotations() -> dict[str, str]:
    from omegaconf import OmegaConf
    paths = require()
    ann = OmegaConf.to_container(OmegaConf.load(paths.val_annotations_yaml))
    return {k: (v[0] if isinstance(v, list) else v) for k, v in ann.items()}


def get_task(task: str | int) -> CalvinTask:
    name = _check_task(task)
    return CalvinTask(SUITE, TASKS.index(name), name, _annotations()[name])


def list_tasks() -> list[CalvinTask]:
    return [get_task(t) for t in TASKS]


def suite_tasks(suite: str = SUITE) -> list[CalvinTask]:
    """sims.suites' task list of the `calvin` suite (a one-line ValueError when calvin_env is missing)."""
    if suite != SUITE:
        raise ValueError(f"the CALVIN task list is suite {SUITE!r}'s, got {suite!r}")
    try:
        return list_tasks()
    except CalvinNotInstalled as e:
        raise ValueError(f"suite {SUITE!r}: {e}") from None


# ---- initial scenes (sims.suites' `scenes` hooks of the calvin simulator) ---------------------------
# seeded: the scene of seed k (fixtures' logical states and blocks drawn from k, the task's precondition
# forced, its fixture near the end of its travel); wide: the same scene with the task's own fixture
# anywhere in WIDE_RANGES (initial_state)
PLACEMENTS = ("seeded", "wide")


def check_placement(placement: str) -> str:
    if placement not in PLACEMENTS:
        raise ValueError(f"unknown placement {placement!r} for CALVIN; valid: {', '.join(PLACEMENTS)} (env D's scene "
                         f"drawn from the seed; fixed / sampled are LIBERO's)")
    return placement


def initial_state(env: "CalvinEnv", placement: str, seed: int) -> np.ndarray:
    """CALVIN's 39-D robot_obs + scene_obs of scene `seed` for env's task, to pass to env.reset()."""
    check_placement(placement)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or int(seed) < 0:
        raise ValueError(f"{placement} placement: seed must be an integer >= 0, got {seed!r}")
    state = env.initial_state(int(seed), placement=placement)
    env._set_state(state)   # loaded, as LIBERO's initial_state leaves its scene: object_poses(env) reads it
    return state


def object_poses(env: "CalvinEnv") -> dict[str, list[float]]:
    """name -> world [x, y, z] of the three blocks and the fixtures' joint values, as the simulator holds them now."""
    scene = env.get_state()[SCENE_OBS]
    poses = {b: [round(float(v), 5) for v in scene[6 + 6 * i: 9 + 6 * i]] for i, b in enumerate(BLOCKS)}
    for i, name in enumerate(("slider", "drawer", "button", "switch", "lightbulb", "led")):
        poses[name] = [round(float(scene[i]), 5)]
    return poses


def task_layout(suite: str, task: int) -> tuple[tuple[int, ...], int, tuple[int, ...]]:
    """The privileged object state of the POLICY=state control (sims/libero/privileged.py's task_layout for
    CALVIN): the 24 scene_obs values of the 47-D state, the state length, and where each block's xyz
    starts in that object state. The same for every task; no simulator is built."""
    return tuple(range(SCENE_OBS.start, SCENE_OBS.stop)), STATE_DIM, tuple(6 + 6 * i for i in range(len(BLOCKS)))


def full_state(state39: np.ndarray, target: np.ndarray | None = None) -> np.ndarray:
    """CALVIN's 39-D robot_obs + scene_obs (e.g. the official dataset's) -> this module's 47-D state, as
    `reset` / `render_state` read a 39-vector: both fingers at half the opening width; the controller's
    target = the TCP pose (or `target`, 6 values)."""
    s = np.asarray(state39, dtype=np.float64)
    if s.shape[-1] != ROBOT_OBS_DIM + SCENE_OBS_DIM:
        raise ValueError(f"expected CALVIN's 39-D robot_obs + scene_obs, got shape {s.shape}")
    width = s[..., 6:7] / 2
    tgt = s[..., 0:6] if target is None else np.asarray(target, dtype=np.float64)
    return np.concatenate([s, width, width, tgt], axis=-1)


def calvin_views(spec: str | View | None) -> list[View]:
    """A VIEWS= string for CALVIN -> views (names: original, CALVIN_UNSEEN, sets, parametric)."""
    if isinstance(spec, View):
        return [spec]
    try:
        return resolve_views(spec, FAMILY)
    except ValueError as e:
        valid = ", ".join(["original", *CALVIN_UNSEEN])
        raise ValueError(f"{e} [CALVIN views: {valid}, sets unseen, all, sweep, "
                         "or parametric 'yaw=30,elev=10,dist=0.9,fovy=12']") from None


# ---- calvin_env construction -------------------------------------------------------------------
def _import_calvin():
    """Import calvin_env's modules quietly (gym's banner, hydra's version_base warning)."""
    os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")   # gitpython: no git executable needed
    with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
        warnings.simplefilter("ignore")
        import calvin_env.envs.play_table_env as pte
        from calvin_env.envs.tasks import Tasks
    return pte, Tasks


def _robot_class():
    """calvin_env's Robot with the base cylinder created in its own physics client (upstream creates it
    in client 0, i.e. in another environment's scene when several live in one process)."""
    from calvin_env.robot.robot import Robot
    import pybullet as p

    class CalvinRobot(Robot):
        def add_base_cylinder(self):
            pos = list(self.base_position)
            pos[2] /= 2
            angle = p.getEulerFromQuaternion(self.base_orientation)[2]
            pos[0] -= np.cos(angle) * 0.05
            pos[1] -= np.sin(angle) * 0.05
            cylinder = p.createVisualShape(shapeType=p.GEOM_CYLINDER, rgbaColor=[1, 1, 1, 1], radius=0.13,
                                           length=self.base_position[2], visualFramePosition=pos,
                                           physicsClientId=self.cid)
            p.createMultiBody(baseVisualShapeIndex=cylinder, physicsClientId=self.cid)

    return CalvinRobot


def __getattr__(name: str):   # hydra instantiates `sims.calvin.env._CalvinRobot` (built lazily: needs calvin_env)
    if name == "_CalvinRobot":
        cls = _robot_class()
        globals()[name] = cls
        return cls
    raise AttributeError(name)


def build_config(paths: CalvinPaths, image_size: int):
    """calvin_env's env-D configuration (robot panda_longer_finger, cameras static + gripper), as
    `config_data_collection` composes it, with an absolute data_path and the static camera at image_size."""
    from omegaconf import OmegaConf

    def load(rel):
        cfg = OmegaConf.load(paths.conf / rel)
        cfg.pop("defaults", None)
        return cfg

    robot = OmegaConf.merge(load("robot/panda.yaml"), load("robot/panda_longer_finger.yaml"))
    robot["_target_"] = f"{__name__}._CalvinRobot"
    scene = load("scene/calvin_scene_D.yaml")
    static, gripper = load("cameras/cameras/static.yaml"), load("cameras/cameras/gripper.yaml")
    static.width = static.height = image_size
    cfg = OmegaConf.create({"data_path": str(paths.data), "robot": robot, "scene": scene,
                            "cameras": {"static": static, "gripper": gripper}})
    OmegaConf.resolve(cfg)
    return cfg


def segmentation_ids(seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PyBullet's segmentation mask (uid + (link + 1) << 24, -1 for nothing) -> (body uid or -1, link or -2)."""
    seg = np.asarray(seg, dtype=np.int64)
    return np.where(seg >= 0, seg & ((1 << 24) - 1), -1), np.where(seg >= 0, (seg >> 24) - 1, -2)


@dataclass(frozen=True)
class _StaticDefault:
    view_matrix: tuple        # calvin_env's own (column-major 16-tuple)
    pos: np.ndarray
    R: np.ndarray             # world-from-camera rotation, columns x right, y up, z back (looks along -z)
    fovy: float
    near: float
    far: float
    pivot: np.ndarray

    @property
    def quat(self) -> np.ndarray:
        """MuJoCo's (w, x, y, z) of R (the same axes: x right, y up, looks along -z), as sims/views.py's poses take."""
        return mat_to_quat(self.R)


def _view_matrix(pos: np.ndarray, R: np.ndarray) -> tuple:
    V = np.eye(4)
    V[:3, :3] = R.T
    V[:3, 3] = -R.T @ pos
    return tuple(V.flatten(order="F"))


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    n = np.linalg.norm(axis)
    if n < 1e-12 or angle == 0.0:
        return np.eye(3)
    k = axis / n
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def orbit_pose(view: View, pos0: np.ndarray, R0: np.ndarray, pivot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pos, R) of the camera moved by `view`: the position is `View.pose`'s; the orientation is the
    default one turned by the same orbit (so it looks at the pivot and keeps its roll)."""
    pos, _ = view.pose(pos0, mat_to_quat(R0), pivot)
    v0, v1 = pos0 - pivot, pos - pivot
    if view.offset is None:
        rot = _rotation([0, 0, 1], math.radians(view.yaw))
        vy = rot @ v0
        el0 = math.asin(v0[2] / np.linalg.norm(v0))
        el1 = math.asin(np.clip(v1[2] / np.linalg.norm(v1), -1, 1))
        rot = _rotation(np.cross(vy, [0, 0, 1]), el1 - el0) @ rot
    else:   # translated camera: the smallest rotation that looks at the pivot again
        a, b = v0 / np.linalg.norm(v0), v1 / np.linalg.norm(v1)
        rot = _rotation(np.cross(a, b), math.acos(np.clip(a @ b, -1, 1)))
    R = rot @ R0
    pan, tilt = getattr(view, "pan", 0.0), getattr(view, "tilt", 0.0)
    if pan or tilt:   # in place, about the camera's own up (y) then right (x) axis, as views.View does
        R = R @ _rotation([0, 1, 0], math.radians(pan)) @ _rotation([1, 0, 0], math.radians(tilt))
    return pos, R


class _Kinematics:
    """Forward kinematics of calvin_env's robot in a physics client of its own (robot only, no scene)."""

    def __init__(self, cfg, robot):
        import pybullet as p
        self.p = p
        self.cid = p.connect(p.DIRECT)
        self.uid = p.loadURDF(str(Path(cfg.data_path) / cfg.robot.filename), cfg.robot.base_position,
                              p.getQuaternionFromEuler(cfg.robot.base_orientation), useFixedBase=True,
                              physicsClientId=self.cid)
        self.arm = tuple(robot.arm_joint_ids)
        self.fingers = tuple(robot.gripper_joint_ids)
        self.tcp = robot.tcp_link_id
        links = {p.getJointInfo(self.uid, i, physicsClientId=self.cid)[12].decode(): i
                 for i in range(p.getNumJoints(self.uid, physicsClientId=self.cid))}
        self.cam = links["gripper_cam"]

    def __call__(self, joints, fingers) -> tuple[tuple, tuple, tuple]:
        """(tcp position, tcp xyzw quaternion, (camera link position, quaternion)) for these joints."""
        p, cid = self.p, self.cid
        for j, q in zip(self.arm + self.fingers, [*joints, *fingers]):
            p.resetJointState(self.uid, j, float(q), physicsClientId=cid)
        tcp = p.getLinkState(self.uid, self.tcp, computeForwardKinematics=1, physicsClientId=cid)
        cam = p.getLinkState(self.uid, self.cam, computeForwardKinematics=1, physicsClientId=cid)
        return tcp[0], tcp[1], (cam[0], cam[1])


class CalvinEnv(ViewedEnv):
    """One CALVIN env-D task (sims.protocols.SimEnv): seeded reset, step, oracle success, two cameras,
    movable static camera (`set_view`)."""

    def __init__(self, task: str | int = "open_drawer", view: str | View = "original", image_size: int = IMAGE_SIZE,
                 render: bool = True, max_steps: int | None = MAX_STEPS, settle_steps: int = 0,
                 wrist_render_size: int = WRIST_RENDER_SIZE, hard_reset: bool | None = None, geometry: int = 0,
                 rgb: bool = True):
        if not isinstance(image_size, int) or not 8 <= image_size <= 1024:
            raise ValueError(f"image_size must be an integer in [8, 1024], got {image_size!r}")
        self.task = get_task(task)
        self.suite = SUITE
        self.family = FAMILY
        self.language = self.task.language
        self.image_size = image_size
        self.wrist_render_size = wrist_render_size
        self.render_enabled = render
        self.geometry_size = int(geometry)   # > 0: obs["geometry"] at this size
        self.rgb = rgb
        self.max_steps = max_steps or MAX_STEPS
        self.settle_steps = settle_steps
        self._view = self._as_view(view)
        self.steps = 0
        self.seed: int | None = None
        self.timings = {"sim": 0.0, "render": 0.0}
        self._env = None

        paths = require()
        pte, Tasks = _import_calvin()
        import pybullet as p
        from omegaconf import OmegaConf
        self._p = p
        pte.get_git_commit_hash = _installed_commit   # upstream asks git for the checkout's commit
        self.cfg = build_config(paths, image_size)
        with contextlib.redirect_stdout(io.StringIO()):
            self._env = pte.PlayTableSimEnv(
                robot_cfg=self.cfg.robot, seed=0, use_vr=False, bullet_time_step=240.0, cameras=self.cfg.cameras,
                show_gui=False, scene_cfg=self.cfg.scene, use_scene_info=True, use_egl=False, control_freq=30)
        self.cid = self._env.cid
        # calvin_env asks for deterministic overlapping pairs (sorted before the narrowphase) when it connects,
        # but they are off once it is built (setting them again changes the results; load() calls
        # resetSimulation after that request): unsorted, the contact manifolds and so the solver's rows come in
        # the pair cache's order, which depends on the earlier episodes (~1e-3 after 20 steps)
        p.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=self.cid)
        self.robot, self.scene = self._env.robot, self._env.scene
        self.table_uid = self.scene.fixed_objects[0].uid
        self._oracle = Tasks(OmegaConf.load(paths.tasks_yaml).tasks)
        self._static_cam, self._gripper_cam = self._env.cameras
        self._static_default = self._read_static_default()
        self._apply_view()
        self._clean_state = p.saveState(physicsClientId=self.cid)
        self.robot.reset()                    # calvin_env's initial arm pose, gripper open
        self._robot_obs0 = np.asarray(self.robot.get_observation()[0], dtype=np.float64)
        self._robot_obs0[14] = GRIPPER_OPEN
        self._finger_ids = tuple(self.robot.gripper_joint_ids)
        self._fk = _Kinematics(self.cfg, self.robot)
        self.start_info: dict | None = None
        self.info: dict | None = None

    # ---- views ------------------------------------------------------------------------------
    def _views(self, view: str | View) -> list[View]:
        return calvin_views(view)

    def _camera_built(self) -> bool:
        return self._env is not None

    def _read_static_default(self) -> _StaticDefault:
        cam = self._static_cam
        V = np.array(cam.viewMatrix, dtype=np.float64).reshape(4, 4, order="F")
        R = V[:3, :3].T
        pos = -R @ V[:3, 3]
        d = -R[:, 2]
        table_z = TABLE_TOP_Z
        pivot = pos + (table_z - pos[2]) / d[2] * d
        return _StaticDefault(tuple(cam.viewMatrix), pos, R, float(cam.fov), float(cam.nearval), float(cam.farval),
                              pivot)

    def _apply_view(self) -> None:
        d = self._static_default
        v = self._view
        if v.yaw == 0 and v.elev == 0 and v.dist == 1 and v.offset is None and not (getattr(v, "pan", 0.0)
                                                                                  or getattr(v, "tilt", 0.0)):
            self._static_pose = (d.pos.copy(), d.R.copy())
            self._static_view_matrix = d.view_matrix
        else:
            pos, R = orbit_pose(v, d.pos, d.R, d.pivot)
            self._static_pose = (pos, R)
            self._static_view_matrix = _view_matrix(pos, R)
        self._static_fovy = d.fovy if v.fovy is None else float(v.fovy)
        self._static_proj = self._p.computeProjectionMatrixFOV(fov=self._static_fovy, aspect=1.0,
                                                               nearVal=d.near, farVal=d.far)

    def camera(self, name: str = "agentview") -> CameraInfo:
        """Intrinsics and world-from-camera extrinsics of a camera as it renders now (upright images).
        `agentview` (alias `static`): the static camera; `wrist` (alias `gripper`): the gripper camera."""
        if name in ("agentview", "static"):
            pos, R = self._static_pose
            return CameraInfo("static", self.image_size, self.image_size, self._static_fovy, pos.copy(), mat_to_quat(R))
        if name in ("wrist", "gripper"):
            pos, R = self._gripper_pose()
            return CameraInfo("gripper", self.image_size, self.image_size, float(self._gripper_cam.fov), pos,
                              mat_to_quat(R))
        raise ValueError(f"unknown camera {name!r}; valid: agentview (static), wrist (gripper)")

    @property
    def camera_default(self) -> _StaticDefault:
        return self._static_default

    # ---- rendering --------------------------------------------------------------------------
    def _gripper_pose(self, cam_pose: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
        """World position and world-from-camera rotation (x right, y up, looks along -z) of the gripper
        camera, as calvin_env's GripperCamera places it: looking along its link's y axis, up = -z."""
        pos, orn = cam_pose if cam_pose is not None else self._read()[1]
        rot = np.array(self._p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        f, up = rot[:, 1], -rot[:, 2]
        x = np.cross(f, up)
        x /= np.linalg.norm(x)
        return np.array(pos), np.stack([x, np.cross(-f, x), -f], axis=1)

    def _render_static(self) -> np.ndarray:
        p, s = self._p, self.image_size
        img = p.getCameraImage(s, s, viewMatrix=self._static_view_matrix, projectionMatrix=self._static_proj,
                               flags=p.ER_NO_SEGMENTATION_MASK, renderer=p.ER_TINY_RENDERER, physicsClientId=self.cid)
        return np.ascontiguousarray(np.reshape(img[2], (s, s, 4))[:, :, :3], dtype=np.uint8)

    def _wrist_matrices(self, cam_pose: tuple) -> tuple:
        """calvin_env's GripperCamera view and projection matrices at the camera link pose `cam_pose`."""
        p, cam = self._p, self._gripper_cam
        pos, orn = cam_pose
        rot = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        view = p.computeViewMatrix(pos, np.array(pos) + rot[:, 1], -rot[:, 2])
        return view, p.computeProjectionMatrixFOV(fov=cam.fov, aspect=cam.aspect, nearVal=cam.nearval, farVal=cam.farval)

    def _render_wrist(self, cam_pose: tuple) -> np.ndarray:
        # calvin_env's GripperCamera.render (its view and projection), without depth and segmentation
        p = self._p
        view, proj = self._wrist_matrices(cam_pose)
        s = self.wrist_render_size
        img = p.getCameraImage(s, s, viewMatrix=view, projectionMatrix=proj, flags=p.ER_NO_SEGMENTATION_MASK,
                               renderer=p.ER_TINY_RENDERER, physicsClientId=self.cid)
        rgb = np.reshape(img[2], (s, s, 4))[:, :, :3]
        if s != self.image_size:
            import cv2
            rgb = cv2.resize(rgb, (self.image_size, self.image_size), interpolation=cv2.INTER_LINEAR)
        return np.ascontiguousarray(rgb, dtype=np.uint8)

    # ---- state ------------------------------------------------------------------------------
    def get_state(self) -> np.ndarray:
        return self._read()[0]

    def _read(self) -> tuple[np.ndarray, tuple]:
        """(state, gripper camera link pose). The TCP and camera poses come from forward kinematics of
        the joint positions (a robot-only shadow client): PyBullet's getLinkState after a step reports
        link poses one physics substep (1/240 s, up to ~3 mm) behind the joints, and forcing forward
        kinematics in the simulation itself would change its later physics."""
        p, uid = self._p, self.robot.robot_uid
        robot_obs, _ = self.robot.get_observation()
        fingers = [p.getJointState(uid, j, physicsClientId=self.cid)[0] for j in self._finger_ids]
        tcp_pos, tcp_orn, cam_pose = self._fk(robot_obs[7:14], fingers)
        robot_obs[0:3] = tcp_pos
        robot_obs[3:6] = p.getEulerFromQuaternion(tcp_orn)
        scene_obs = self.scene.get_obs()
        target = np.r_[self.robot.target_pos, self.robot.target_orn]
        return np.concatenate([robot_obs, scene_obs, fingers, target]).astype(np.float64), cam_pose

    def _set_state(self, state: np.ndarray) -> None:
        """Put the simulator in `state` (47-D, or CALVIN's 39-D robot_obs + scene_obs), no physics step."""
        state = np.asarray(state, dtype=np.float64)
        if state.shape not in ((STATE_DIM,), (ROBOT_OBS_DIM + SCENE_OBS_DIM,)):
            raise ValueError(f"state must have shape ({STATE_DIM},) or (39,), got {state.shape}")
        p = self._p
        robot_obs, scene_obs = state[ROBOT_OBS], state[SCENE_OBS]
        self.scene.reset(scene_obs)
        self.robot.reset(robot_obs)
        self.robot.gripper_action = 1 if robot_obs[14] >= 0 else -1
        if state.shape[0] == STATE_DIM:
            for j, q in zip(self._finger_ids, state[FINGERS]):
                p.resetJointState(self.robot.robot_uid, j, q, physicsClientId=self.cid)
            self.robot.target_pos = state[TARGET][:3].copy()
            self.robot.target_orn = state[TARGET][3:].copy()
        self.robot.control_gripper(self.robot.gripper_action)
        for button in self.scene.buttons:   # a press is an edge: the joint as set is the new reference
            button.prev_is_pressed = button._is_pressed

    # ---- episode ----------------------------------------------------------------------------
    def initial_state(self, seed: int, task: str | None = None, placement: str = "seeded") -> np.ndarray:
        """CALVIN's 39-D robot_obs + scene_obs for `seed`: the task's (default: this env's) precondition
        holds; the other fixtures' logical states and the blocks (surface, position, yaw) are drawn
        from the seed, the same for every task. The robot starts at calvin_env's initial pose.
        placement `wide`: the same scene, then the task's own fixture redrawn over WIDE_RANGES."""
        check_placement(placement)
        name = self.task.name if task is None else _check_task(task)
        rng = np.random.default_rng(int(seed))
        scene = np.zeros(SCENE_OBS_DIM)
        logical = {"slider": rng.choice(["left", "right"]), "drawer": rng.choice(["open", "closed"]),
                   "lightbulb": int(rng.integers(2)), "led": int(rng.integers(2))}
        key, value = PRECONDITIONS[name]
        logical[key] = value
        scene[SLIDER] = rng.uniform(*FIXTURE_RANGES[f"slider_{logical['slider']}"])
        scene[DRAWER] = rng.uniform(*FIXTURE_RANGES[f"drawer_{logical['drawer']}"])
        scene[SWITCH] = rng.uniform(*FIXTURE_RANGES["switch_on" if logical["lightbulb"] else "switch_off"])
        scene[LIGHTBULB], scene[LED] = logical["lightbulb"], logical["led"]
        surfaces = {k: np.asarray(v, dtype=np.float64) for k, v in self.cfg.scene.surfaces.items()}
        names = sorted(surfaces)
        for _ in range(1000):
            placed = []
            for _b in BLOCKS:
                lo, hi = surfaces[names[int(rng.integers(len(names)))]]
                placed.append(rng.uniform(lo, hi))
            if all(np.linalg.norm(a[:2] - b[:2]) >= BLOCK_MIN_DIST
                   for i, a in enumerate(placed) for b in placed[i + 1:]):
                break
        for i, pos in enumerate(placed):
            scene[6 + 6 * i: 9 + 6 * i] = pos
            scene[11 + 6 * i] = rng.uniform(-np.pi, np.pi)
        if placement == "wide" and name in WIDE_RANGES:
            index, lo, hi = WIDE_RANGES[name]
            scene[index] = rng.uniform(lo, hi)
        return np.concatenate([self._robot_obs0, scene])

    def reset(self, seed: int | np.ndarray = 0, settle_steps: int | None = None) -> dict:
        """Seeded initial scene (int) or a given state (47-D or CALVIN's 39-D), then settle steps."""
        p = self._p
        if isinstance(seed, (int, np.integer)):
            self.seed = int(seed)
            state = self.initial_state(self.seed)
        else:
            self.seed = None
            state = np.asarray(seed, dtype=np.float64)
        # back to the snapshot taken after loading, without the contacts of an earlier episode (_drop_contacts)
        self._drop_contacts()
        p.restoreState(self._clean_state, physicsClientId=self.cid)
        self._set_state(state)
        p.stepSimulation(physicsClientId=self.cid)      # as calvin_env's reset does
        for _ in range(self.settle_steps if settle_steps is None else settle_steps):
            self._physics_step(np.array([0, 0, 0, 0, 0, 0, GRIPPER_OPEN]))
        self.steps = 0
        self.start_info = self._env.get_info()
        self.info = self.start_info
        return self._observe()

    def _drop_contacts(self) -> None:
        """Empty the contact manifolds of the robot and the blocks before restoreState. The snapshot (taken
        before any step) holds no contact points, and restoreState rewrites only the manifolds its snapshot
        has: the others keep the points cached at the end of the last episode, with their accumulated
        impulses. Where a seed puts a block back where it lay (the same seed twice in a row), those points
        are still valid and warm-start the solver: the blocks moved by up to 6e-3 more or less in the first
        step than in the first episode (gymnasium's check_env failed). Parked far apart above the scene for
        one collision pass, the bodies lose those points (beyond the breaking threshold); restoreState then
        puts every body back (positions, velocities)."""
        p, cid = self._p, self.cid
        for i, uid in enumerate((self.robot.robot_uid, *(o.uid for o in self.scene.movable_objects))):
            p.resetBasePositionAndOrientation(uid, [0.0, 0.0, 100.0 + 10.0 * i], [0, 0, 0, 1], physicsClientId=cid)
        p.performCollisionDetection(physicsClientId=cid)

    def _physics_step(self, action: np.ndarray) -> None:
        self.robot.apply_action(action)
        for _ in range(self._env.action_repeat):
            self._p.stepSimulation(physicsClientId=self.cid)
        self.scene.step()

    def step(self, action: np.ndarray) -> tuple[dict, bool, bool]:
        """Apply one 7-D rel action. Returns (obs, success, done); done = success or step limit reached."""
        if self.start_info is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},), got {action.shape}")
        a = np.clip(action, -1.0, 1.0)
        a[6] = GRIPPER_OPEN if action[6] >= 0 else GRIPPER_CLOSE
        t0 = time.perf_counter()
        self._physics_step(a)
        self.steps += 1
        self.info = self._env.get_info()
        success = self.check_success()
        t1 = time.perf_counter()
        obs = self._observe()
        self.timings["sim"] += t1 - t0
        self.timings["render"] += time.perf_counter() - t1
        return obs, success, success or self.steps >= self.max_steps

    def check_success(self) -> bool:
        """calvin_env's oracle: the task happened between reset and now."""
        if self.start_info is None:
            return False
        info = self.info if self.info is not None else self._env.get_info()
        return self.task.name in self._oracle.get_task_info_for_set(self.start_info, info, {self.task.name})

    def render_camera(self, state: np.ndarray, camera: str = "agentview") -> np.ndarray:
        """One camera's upright image of a stored state, no physics step (LiberoEnv.render_camera's
        interface: `make render` re-renders demos with it)."""
        self._set_state(state)
        if camera in ("agentview", "static"):
            return self._render_static()
        if camera in ("wrist", "gripper"):
            return self._render_wrist(self._read()[1])
        raise ValueError(f"unknown camera {camera!r}; valid: agentview (static), wrist (gripper)")

    def render_state(self, state: np.ndarray) -> dict:
        """Observation for a stored state, no physics step (re-rendering a demo at another view)."""
        self._set_state(state)
        return self._observe()

    def _observe(self) -> dict:
        state, cam_pose = self._read()
        obs = {"proprio": state[list(PROPRIO_INDEX)].astype(np.float32), "state": state}
        if self.render_enabled and self.rgb:
            obs["agentview"] = self._render_static()
            obs["wrist"] = self._render_wrist(cam_pose)
        if self.geometry_size:
            obs["geometry"] = self._geometry(self.geometry_size, cam_pose, state[:3])
        return obs

    # ---- geometry (sims/geometry.py) -----------------------------------------------------------
    def render_geometry(self, state: np.ndarray, size: int) -> list:
        """Geometry of both cameras (static, gripper) for a stored state, no physics step."""
        self._set_state(state)
        now, cam_pose = self._read()
        return self._geometry(size, cam_pose, now[:3])

    def _roles(self, seg: np.ndarray) -> np.ndarray:
        """PyBullet's segmentation (uid + (link + 1) << 24, -1 for nothing) -> role codes."""
        from sims.geometry import ROLE_CODE
        uid, link = segmentation_ids(seg)
        roles = np.zeros(seg.shape, dtype=np.uint8)
        roles[uid == self.robot.robot_uid] = ROLE_CODE["robot"]
        for o in self.scene.movable_objects:
            roles[uid == o.uid] = ROLE_CODE["other"]
        target = TARGET_LINKS[self.task.name]
        links = self._env.get_info()["scene_info"]["fixed_objects"]["table"]["links"]
        roles[(uid == self.table_uid) & (link == links[target])] = ROLE_CODE["target"]
        return roles

    def _geometry(self, size: int, cam_pose: tuple, hand: np.ndarray) -> list:
        """Depth (metres) and roles of the static and gripper cameras at `size` px (`camera_images`);
        `hand`: the TCP position (state[:3])."""
        from sims.geometry import Geometry
        return [Geometry(depth, self._roles(seg), info, hand=np.array(hand, dtype=np.float64))
                for _, depth, seg, info in self.camera_images(size, cam_pose)]

    def camera_images(self, size: int, cam_pose: tuple | None = None, cameras=("agentview", "wrist")) -> list:
        """[(rgb, depth in metres, PyBullet's segmentation (uid + (link + 1) << 24, -1 for nothing), CameraInfo)]
        of `cameras` (the static camera at the current view, the gripper camera at `cam_pose`, default: now) at
        `size` px, one TinyRenderer call each (PyBullet's images are upright: no flip)."""
        import dataclasses
        from sims.geometry import finish_depth, gl_depth_to_metric
        p, flags = self._p, self._p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX
        d, cam = self._static_default, self._gripper_cam
        cam_pose = self._read()[1] if cam_pose is None else cam_pose
        out = []
        for name in cameras:
            if name == "agentview":
                view, proj, near, far = self._static_view_matrix, self._static_proj, d.near, d.far
                info = self.camera("agentview")
            elif name == "wrist":
                (view, proj), near, far = self._wrist_matrices(cam_pose), cam.nearval, cam.farval
                wrist_pos, wrist_R = self._gripper_pose(cam_pose)
                info = CameraInfo("gripper", size, size, float(cam.fov), wrist_pos, mat_to_quat(wrist_R))
            else:
                raise ValueError(f"unknown camera {name!r}; valid: agentview, wrist")
            img = p.getCameraImage(size, size, viewMatrix=view, projectionMatrix=proj, flags=flags,
                                   renderer=p.ER_TINY_RENDERER, physicsClientId=self.cid)
            rgb = np.ascontiguousarray(np.reshape(img[2], (size, size, 4))[:, :, :3], dtype=np.uint8)
            z = np.reshape(img[3], (size, size))
            out.append((rgb, finish_depth(gl_depth_to_metric(z, near, far)), np.reshape(img[4], (size, size)),
                        dataclasses.replace(info, width=size, height=size)))
        return out

    # privileged scene facts (the scripted expert, tests)
    def link_pose(self, link: str) -> tuple[np.ndarray, np.ndarray]:
        """World pose (URDF link frame: position, xyzw quaternion) of a table link, e.g. 'drawer_link'."""
        links = self.start_info["scene_info"]["fixed_objects"]["table"]["links"] if self.start_info else None
        if links is None:
            links = self._env.get_info()["scene_info"]["fixed_objects"]["table"]["links"]
        ls = self._p.getLinkState(self.table_uid, links[link], physicsClientId=self.cid)
        return np.array(ls[4]), np.array(ls[5])

    def close(self) -> None:
        env, self._env = self._env, None
        if env is None:
            return
        env.close = lambda: None   # its __del__ would disconnect again (maybe another env's client by then),
        env.p._client = -1         # and so would its BulletClient's: client ids are reused
        for cid in (self.cid, self._fk.cid if getattr(self, "_fk", None) else None):
            if cid is None:
                continue
            try:
                self._p.disconnect(physicsClientId=cid)
            except Exception:  # noqa: BLE001 - already gone
                pass

    def __del__(self):
        with contextlib.suppress(Exception):
            self.close()

    def __enter__(self) -> "CalvinEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def make_env(suite: str, task: str | int, **kwargs) -> CalvinEnv:
    """`sims.pool`'s constructor convention (suite, task, **options) for CALVIN."""
    if suite != SUITE:
        raise ValueError(f"make_env builds the {SUITE!r} suite, got {suite!r}")
    return CalvinEnv(task, **kwargs)


def _installed_commit(_path=None) -> str:
    import json
    try:
        stamp = require().root / "INSTALL.json"
        return json.loads(stamp.read_text()).get("upstream_commit", "unknown")
    except (OSError, ValueError, CalvinNotInstalled):
        return "unknown"
