"""The LIBERO environment as every stage sees it: reset to a fixed init state, step, success, views.

    env = LiberoEnv("object", task=0, view="unseen_left", image_size=128)
    obs = env.reset(init_state=3)        # settle steps included
    obs, success, done = env.step(action)
    obs["agentview"], obs["wrist"]       # (H, W, 3) uint8, upright
    obs["proprio"]                       # (8,) float32: eef pos, eef axis-angle, gripper qpos
    obs["state"]                         # flat MuJoCo state (what the HDF5 `states` hold)
    LiberoEnv(..., geometry=126)         # also obs["geometry"]: depth + roles per view (sims/geometry.py)
    LiberoEnv(..., rgb=False)            # no RGB images (a policy that reads only geometry)

The view survives every reset: LIBERO's default `hard_reset=True` rebuilds the MuJoCo model on
`reset()`, so the wrapper re-applies the camera pose after each one. The compile is cached: the scene
XML of a task is the same at every hard reset and in every env of that task, so a process compiles it
once (2.2 s for a LIBERO-Object scene) and each hard reset, and each later env of the task, copies the
compiled model (0.2 s: a second env of a task is built and reset in 1.6 s instead of 4.0); a reset
keeps the render context, whose GL copies of the scene's textures and meshes are the same for that XML
(1-2 s to upload again under Mesa); tests/test_env.py checks that an episode is the same bit for bit
either way.
"""
from __future__ import annotations

import copy
import logging
import time
import types
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from common.conventions import ACTION_DIM, CAMERA_NAMES, MOVABLE_CAMERA, SETTLE_ACTION, VIEW_ORDER, proprio_from_parts, upright
from sims.gl import configure_gl
from sims.protocols import ViewedEnv
from sims.suites import Task, get_suite, get_task
from sims.views import CameraInfo, View, mat_to_quat, optical_axis_pivot, resolve_views

DEFAULT_SETTLE_STEPS = 10  # zero-motion, gripper-open steps after set_init_state (OpenVLA convention)


COMPILED_KEEP = 2          # scenes whose compiled model a process keeps (an eval worker moves between tasks)
_COMPILED: OrderedDict = OrderedDict()   # processed scene XML -> the model compiled from it, never stepped


def compiled_model(xml: str):
    """A fresh copy of the MuJoCo model compiled from `xml`, compiling only the first time (the copy is the
    episode's: it moves cameras and fixtures in it; the kept one stays as compiled)."""
    import mujoco
    model = _COMPILED.pop(xml, None)
    if model is None:
        model = mujoco.MjModel.from_xml_string(xml)
    _COMPILED[xml] = model
    while len(_COMPILED) > COMPILED_KEEP:
        _COMPILED.popitem(last=False)
    return copy.deepcopy(model)


def scene_xml(inner, xml_string: str | None = None) -> str:
    """The XML robosuite compiles the scene from (its model's, through the env's XML processor)."""
    xml = xml_string if xml_string else inner.model.get_xml()
    return inner._xml_processor(xml) if inner._xml_processor is not None else xml


def _initialize_sim_cached(inner, xml_string: str | None = None) -> None:
    """robosuite's MujocoEnv._initialize_sim (the model from the XML, one forward, the control timing), with
    the compile from compiled_model, and the render context of the sim it replaces when that sim came from
    the same XML (`LiberoEnv.reset` hands it over as `_kept_context`)."""
    from robosuite.utils.binding_utils import MjSim
    xml = scene_xml(inner, xml_string)
    inner.sim = MjSim(compiled_model(xml))
    kept = inner.__dict__.pop("_kept_context", None)
    if kept is not None and kept[0] == xml:
        adopt_render_context(inner.sim, kept[1])
    del kept       # not adopted: freed here, while it is the current GL context (LiberoEnv.reset)
    inner._sim_xml = xml
    inner.sim.forward()
    inner.initialize_time(inner.control_freq)


@contextmanager
def _compile_cached():
    """robosuite's MujocoEnv._initialize_sim replaced by _initialize_sim_cached while a LiberoEnv builds its
    robosuite env (the constructor compiles the scene before an instance exists to patch); restored after, so
    a bare robosuite env elsewhere in the process compiles as robosuite does."""
    from robosuite.environments.base import MujocoEnv
    original = MujocoEnv.__dict__["_initialize_sim"]
    MujocoEnv._initialize_sim = _initialize_sim_cached
    try:
        yield
    finally:
        MujocoEnv._initialize_sim = original


def _free_in_own_gl_context() -> None:
    """robosuite's MjRenderContext.__del__ frees its MjrContext's GL objects (textures, meshes, buffers) in
    whichever GL context is current: a context dropped while another env's is current (a garbage-collected
    env, a bare robosuite env beside this one) deletes that env's scene from the GPU, for every frame it
    renders after (it keeps its context across hard resets). Made current first, it frees its own."""
    from robosuite.utils.binding_utils import MjRenderContext
    if getattr(MjRenderContext.__del__, "_own_context", False):
        return
    robosuite_del = MjRenderContext.__del__

    def __del__(self):
        try:
            self.gl_ctx.make_current()
        except Exception:      # a destructor: at interpreter exit (EGL unloaded) or an already freed context
            pass
        robosuite_del(self)
    __del__._own_context = True
    MjRenderContext.__del__ = __del__


def adopt_render_context(sim, ctx) -> None:
    """Give `sim` the offscreen render context of a sim compiled from the same XML. An MjrContext holds the
    model's assets on the GL side (textures, meshes, skins, fonts: 1-2 s to upload a LIBERO scene under
    Mesa, at every hard reset), identical for two models of one XML; what moves per episode (cameras, bodies,
    geoms) reaches the renderer through the scene that mjv_updateScene fills from the model passed at render
    time, which is now this sim's."""
    ctx.sim, ctx.model, ctx.data = sim, sim.model, sim.data
    sim.add_render_context(ctx)


class _DropMacroWarning(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "macro" not in record.getMessage()


logging.getLogger("robosuite_logs").addFilter(_DropMacroWarning())


@dataclass(frozen=True)
class CameraDefault:
    pos: np.ndarray
    quat: np.ndarray
    fovy: float
    pivot: np.ndarray


ROBOT_ROOTS = ("robot", "mount", "gripper")    # root bodies of the arm, its mount and the gripper


def geom_roots(model) -> list[str]:
    """The name of every geom's root body (the object or robot it belongs to) in a MuJoCo model."""
    import mujoco
    return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.body_rootid[model.geom_bodyid[g]])) or ""
            for g in range(model.ngeom)]


class LiberoEnv(ViewedEnv):
    """One LIBERO task (sims.protocols.SimEnv); `set_view` moves the agentview camera."""

    def __init__(self, suite: str, task: int | str | Task, view: str | View = "original",
                 image_size: int = 128, render: bool = True, settle_steps: int = DEFAULT_SETTLE_STEPS,
                 max_steps: int | None = None, hard_reset: bool = True, geometry: int = 0, rgb: bool = True):
        configure_gl()
        if not isinstance(image_size, int) or not 8 <= image_size <= 1024:
            raise ValueError(f"image_size must be an integer in [8, 1024], got {image_size!r}")
        self.suite = get_suite(suite)
        self.task = task if isinstance(task, Task) else get_task(self.suite.name, task)
        self.family = self.task.family
        self.image_size = image_size
        self.render_enabled = render
        self.geometry_size = int(geometry)   # > 0: obs["geometry"] at this size (needs render=True)
        self.rgb = rgb
        if self.geometry_size and not render:
            raise ValueError("geometry rendering needs render=True (a GL context)")
        self._roles: tuple | None = None     # (model, geom role codes): rebuilt with the model
        self.settle_steps = settle_steps
        self.max_steps = max_steps or self.suite.max_steps
        self._view = self._as_view(view)
        self._init_states: np.ndarray | None = None
        self._camera_default: CameraDefault | None = None
        self.steps = 0
        self.raw_obs: dict = {}
        self.timings = {"sim": 0.0, "render": 0.0}  # seconds spent in physics / observation+rendering

        # Camera observables stay off: the wrapper renders each camera itself from the current state
        # (see _observe), so an image is a pure function of (state, view) and re-rendering a stored
        # state reproduces it exactly.
        from libero.libero.envs.env_wrapper import ControlEnv
        with _compile_cached():   # the constructor's compile too: a scene built before in this process is copied
            self._env = ControlEnv(bddl_file_name=str(self.task.bddl_file), camera_names=list(CAMERA_NAMES),
                                   camera_heights=image_size, camera_widths=image_size, hard_reset=hard_reset,
                                   use_camera_obs=False, has_renderer=False, has_offscreen_renderer=render)
        self._env.env._initialize_sim = types.MethodType(_initialize_sim_cached, self._env.env)   # hard resets
        _free_in_own_gl_context()

    # ---- views ------------------------------------------------------------------------------
    def _views(self, view: str | View) -> list[View]:
        return [view] if isinstance(view, View) else resolve_views(view, self.family)

    def _camera_built(self) -> bool:
        return self._camera_default is not None

    @property
    def sim(self):
        return self._env.sim

    @property
    def objects_of_interest(self) -> tuple[str, ...]:
        """The BDDL problem's `obj_of_interest` (object names, e.g. the target and its container)."""
        return tuple(self._env.env.obj_of_interest)

    def _camera_id(self) -> int:
        return self.sim.model.camera_name2id(MOVABLE_CAMERA)

    def _apply_view(self) -> None:
        model = self.sim.model
        cid = self._camera_id()
        if self._camera_default is None:  # read once: later reads could see a moved camera
            pos = np.array(model.cam_pos[cid], dtype=np.float64)
            quat = np.array(model.cam_quat[cid], dtype=np.float64)
            plane_z = float(np.asarray(self._env.env.workspace_offset)[2])
            self._camera_default = CameraDefault(pos, quat, float(model.cam_fovy[cid]),
                                                 optical_axis_pivot(pos, quat, plane_z))
        d = self._camera_default
        pos, quat = self._view.pose(d.pos, d.quat, d.pivot)
        model.cam_pos[cid] = pos
        model.cam_quat[cid] = quat
        model.cam_fovy[cid] = d.fovy if self._view.fovy is None else self._view.fovy
        self.sim.forward()

    @property
    def camera_default(self) -> CameraDefault | None:
        """The agentview camera's default pose (pos, quat, fovy) and view pivot; None before the first reset."""
        return self._camera_default

    def camera(self, name: str = MOVABLE_CAMERA) -> CameraInfo:
        """Intrinsics and world-from-camera extrinsics of a camera as it renders now."""
        if self._camera_default is None:
            raise RuntimeError("call reset() before camera(): the scene is built on the first reset")
        model, data = self.sim.model, self.sim.data
        cid = model.camera_name2id(name)
        return CameraInfo(name=name, width=self.image_size, height=self.image_size,
                          fovy=float(model.cam_fovy[cid]), pos=np.array(data.cam_xpos[cid]),
                          quat=mat_to_quat(np.array(data.cam_xmat[cid]).reshape(3, 3)))

    # ---- episode ----------------------------------------------------------------------------
    @property
    def init_states(self) -> np.ndarray:
        if self._init_states is None:
            self._init_states = self.task.init_states()
        return self._init_states

    def reset(self, init_state: int | np.ndarray = 0, settle_steps: int | None = None) -> dict:
        """Reset the scene, load fixed init state `i` (or a given flat state), run the settle steps."""
        if isinstance(init_state, (int, np.integer)):
            n = len(self.init_states)
            if not 0 <= int(init_state) < n:
                raise ValueError(f"init state {init_state} out of range for task {self.task.name!r}; valid: 0..{n - 1}")
            state = self.init_states[int(init_state)]
        else:
            state = np.asarray(init_state, dtype=np.float64)
        self._make_current()
        inner = self._env.env
        ctx = getattr(self.sim, "_render_context_offscreen", None)
        if ctx is not None and getattr(inner, "_sim_xml", None) and inner.hard_reset:
            inner._kept_context = (inner._sim_xml, ctx)     # see _initialize_sim_cached
        # no reference may outlive the reset: a context robosuite frees after it made a new one current
        # frees the new one's textures and meshes (it frees GL objects in whichever context is current)
        del ctx
        try:
            self._env.reset()
        finally:
            inner.__dict__.pop("_kept_context", None)
        self._forget_gripper_command()
        self._apply_view()
        self._env.set_init_state(state)
        self.sim.data.qacc_warmstart[:] = 0.0   # the solver's warm start, also kept by a soft reset
        for _ in range(self.settle_steps if settle_steps is None else settle_steps):
            self._env.step(SETTLE_ACTION)
        self.steps = 0
        return self._observe()

    def _forget_gripper_command(self) -> None:
        """robosuite's grippers integrate their command (`current_action += speed * sign(action)`) and a
        soft reset (`hard_reset=False`, the pool workers') keeps it: the next episode's settle steps
        would start with the previous episode's grip (a closed gripper after a failed try measured
        0.002-0.03 rad of joint difference at the start and another trajectory). Zeroed as in a fresh
        model, an episode is a pure function of (state, reset seed, actions) whatever ran before."""
        for robot in self._env.env.robots:
            grippers = robot.gripper.values() if isinstance(robot.gripper, dict) else [robot.gripper]
            for g in grippers:
                g.current_action = np.zeros(g.dof)

    def step(self, action: np.ndarray) -> tuple[dict, bool, bool]:
        """Apply one 7-D action. Returns (obs, success, done); done = success or step limit reached."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},), got {action.shape}")
        t0 = time.perf_counter()
        self._env.step(action)
        self.steps += 1
        success = bool(self._env.check_success())
        t1 = time.perf_counter()
        obs = self._observe()
        self.timings["sim"] += t1 - t0
        self.timings["render"] += time.perf_counter() - t1
        return obs, success, success or self.steps >= self.max_steps

    def render_state(self, state: np.ndarray) -> dict:
        """Observation for a stored flat simulator state, no physics step: re-rendering a demo."""
        self.sim.set_state_from_flattened(np.asarray(state, dtype=np.float64))
        return self._observe()

    def render_camera(self, state: np.ndarray, camera: str = MOVABLE_CAMERA) -> np.ndarray:
        """Upright image of one camera for a stored flat simulator state (no physics step)."""
        if not self.render_enabled:
            raise RuntimeError("render_camera needs an environment created with render=True")
        self.sim.set_state_from_flattened(np.asarray(state, dtype=np.float64))
        self.sim.forward()
        return self._render(camera)

    def _make_current(self) -> None:
        # robosuite neither makes its GL context current before rendering nor before freeing it (hard
        # reset, close). With several envs in one process it would draw into, or free the buffers of,
        # another env's context. Every GL use here goes through this first.
        ctx = getattr(self.sim, "_render_context_offscreen", None) if self._env is not None else None
        if ctx is not None:
            ctx.gl_ctx.make_current()

    def _render(self, camera: str) -> np.ndarray:
        self._make_current()
        return upright(self.sim.render(camera_name=camera, width=self.image_size, height=self.image_size))

    def sim_state(self) -> np.ndarray:
        return self._env.get_sim_state()

    def _observe(self) -> dict:
        # robosuite computes observations inside its substep loop, one integration step behind the
        # state it ends on; recomputing kinematics first makes images and proprio match `state`.
        self.sim.forward()
        raw = self._env.env._get_observations(force_update=True)
        self.raw_obs = raw
        obs = {"proprio": proprio_from_parts(raw["robot0_eef_pos"], raw["robot0_eef_quat"], raw["robot0_gripper_qpos"]),
               "state": self._env.get_sim_state()}
        if self.render_enabled and self.rgb:
            for cam, short in zip(CAMERA_NAMES, VIEW_ORDER):
                obs[short] = self._render(cam)
        if self.geometry_size:
            obs["geometry"] = self._geometry(self.geometry_size)
        return obs

    # ---- geometry (sims/geometry.py) -----------------------------------------------------------
    def render_geometry(self, state: np.ndarray, size: int) -> list:
        """Geometry of both views (VIEW_ORDER) for a stored flat state, no physics step."""
        if not self.render_enabled:
            raise RuntimeError("render_geometry needs an environment created with render=True")
        self.sim.set_state_from_flattened(np.asarray(state, dtype=np.float64))
        self.sim.forward()
        return self._geometry(size)

    def _geom_roles(self) -> np.ndarray:
        """Role code of every geom of the current model (a hard reset builds a new model)."""
        from sims.geometry import ROLE_CODE, interest_roles
        m = self.sim.model._model
        if self._roles is not None and self._roles[0] is m:
            return self._roles[1]
        inner = self._env.env
        objects = {o.root_body for o in inner.objects_dict.values()}
        owners = {**{k: o.root_body for k, o in inner.objects_dict.items()},
                  **{k: o.root_body for k, o in inner.fixtures_dict.items()}}
        interest = {owners[k]: code for k, code in interest_roles(self.objects_of_interest, owners).items()}
        roles = np.zeros(m.ngeom, dtype=np.uint8)
        for g, root in enumerate(geom_roots(m)):
            if root in interest:
                roles[g] = interest[root]
            elif root.startswith(ROBOT_ROOTS):
                roles[g] = ROLE_CODE["robot"]
            elif root in objects:
                roles[g] = ROLE_CODE["other"]
        self._roles = (m, roles)
        return roles

    def _geometry(self, size: int, cameras: tuple[str, ...] = CAMERA_NAMES, geoms: bool = False) -> list:
        """Depth (metres) and roles of `cameras` (default both) at `size` px, one segmentation pass each (its
        depth buffer is the scene's: segmentation only changes the colours); `geoms`: keep the geom ids too."""
        import dataclasses

        import mujoco
        from sims.geometry import Geometry, finish_depth, gl_depth_to_metric
        model = self.sim.model
        extent = float(model._model.stat.extent)
        near, far = model._model.vis.map.znear * extent, model._model.vis.map.zfar * extent
        roles_of = self._geom_roles()
        robot = self._env.env.robots[0]
        hand = np.array(self.sim.data.site_xpos[robot.eef_site_id], dtype=np.float64)   # = proprio's eef position
        self._make_current()
        out = []
        for cam in cameras:
            seg, z = self.sim.render(width=size, height=size, camera_name=cam, depth=True, segmentation=True)
            seg, z = upright(seg), upright(z[..., None])[..., 0]     # upright, as every image
            kind, ids = seg[..., 0], seg[..., 1]
            roles = np.where(kind == int(mujoco.mjtObj.mjOBJ_GEOM), roles_of[np.clip(ids, 0, None)], 0).astype(np.uint8)
            info = dataclasses.replace(self.camera(cam), width=size, height=size)
            ids = np.where(kind == int(mujoco.mjtObj.mjOBJ_GEOM), ids, -1).astype(np.int32) if geoms else None
            out.append(Geometry(finish_depth(gl_depth_to_metric(z, near, far)), np.ascontiguousarray(roles), info,
                                None if ids is None else np.ascontiguousarray(ids), hand))
        return out

    def close(self) -> None:
        if getattr(self, "_env", None) is None:
            return
        self._make_current()
        env, self._env = self._env, None
        env.close()

    def __enter__(self) -> "LiberoEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

