"""Initial object layouts for a LIBERO task: the benchmark's fixed states, LIBERO's sampler, or wider.

    state = initial_state(env, "wide", seed=1000)       # flat MuJoCo state
    obs = env.reset(init_state=state)                    # hard reset + set_init_state + settle steps
    # or, in one call, also reproducing the fixture poses the layout was drawn against:
    obs, p = reset(env, "wide", seed=1000)
    demo.extra_attrs.update(p.attrs())                   # placement, seed, half width, poses

Why: LIBERO-Object's 50 fixed init states barely differ (the target object sits at the same (x, y)
in all 50, the others move <= 1 cm), so a policy that ignores its camera can pass them. The modes:

* `fixed`: `task.init_states()[seed]`, seed 0..49 (the benchmark protocol), returned unchanged.
* `sampled`: LIBERO's own reset (`BDDLBaseDomain._reset_internal`: the BDDL region samplers of
  `placement_initializer`, then the conditional samplers for objects on sites / on other objects)
  with numpy's global RNG seeded by `seed`. x, y and orientation are LIBERO's draw; only z is
  replaced (see below). A draw whose collision geometry overlaps (LIBERO-Spatial task 0 puts the
  bowl 0.5-5 mm into the plate's rim in about half of the seeds) is drawn again by copies of the
  same LIBERO region samplers, continuing the RNG stream. LIBERO-Object's target does not move at all here:
  its 5 cm region minus its 2.5 cm `horizontal_radius` on each side leaves one point.
* `wide`: the same reset, then every movable object that LIBERO places in a floor / table region is
  drawn again by a copy of its own region sampler (same class, same rotation rule, same 5000-try
  rejection loop) whose region is widened to centre +- `half_width`, clipped to the workspace: the
  bounding box of the task's BDDL regions on the floor / table (the area LIBERO lays the scene out
  in; LIBERO-Object: x -0.225..0.175, y -0.265..0.27 m), with the whole footprint on the table top
  where there is one. The target container widens with the rest when it is a movable object (LIBERO-Object's basket,
  LIBERO-Spatial's plate). Fixtures (cabinet, stove, rack) keep LIBERO's regions: their pose is a
  model parameter (`model.body_pos`), not part of the flat state, so `env.reset(init_state=state)`
  could not reproduce a widened one. Objects LIBERO places on / in another movable object (a bowl
  on the cookie box) move with it.

Facts this relies on (measured on the installed LIBERO, see tests/test_placement.py):
* LIBERO's samplers draw from numpy's global RNG (`np.random.uniform`, `np.random.randint`);
  seeding it around the reset makes a layout a pure function of (task, placement, seed). The
  caller's RNG state is restored afterwards.
* The samplers' collision test compares circles of `MujocoObject.horizontal_radius`, which is a
  fixed 2-4.5 cm in LIBERO's XMLs (the basket's is 2.5 cm, its real footprint radius 11 cm). The
  widened draws therefore use the radius measured from each object's collision geometry, plus
  `CLEARANCE`; every layout is then checked for interpenetration with MuJoCo's own contacts and
  drawn again (continuing the same RNG stream, so still deterministic) when it fails.
* LIBERO's z rule (`z_offset - bottom_offset`) is off by centimetres: LIBERO-Object's fixed states
  start a milk carton 3.5 cm inside the floor and the basket 4 cm above it, LIBERO-Spatial's start
  every object 6-10 cm above the table or cabinet (the settle steps drop them or pop them out).
  Here every movable object is set with its lowest collision point `REST_GAP` above its support
  (see _rest_on_supports), so after `env.reset(init_state=state)` and its settle steps it is at
  rest where it was placed.
* Fixture poses are drawn by the reset too (from numpy's RNG) but live in the model, not in the
  state. `reset()` below seeds `env.reset` with the same seed, which reproduces the fixture poses
  the layout was drawn against; `env.reset(init_state=state)` alone puts fixtures anywhere in
  their (2 cm) LIBERO regions, as it does for the fixed states.
"""
from __future__ import annotations

import copy
import json
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING
from unittest import mock

import numpy as np

from sims.libero.privileged import ROBOT_PREFIXES

if TYPE_CHECKING:
    from sims.libero.bddl_goals import Scene

# mujoco, robosuite and sims.libero.bddl_goals are imported inside the functions: importing mujoco fixes its
# GL backend, which LiberoEnv chooses (sims.gl.configure_gl) when the first env is built.

PLACEMENTS = ("fixed", "sampled", "wide")

DEFAULT_HALF_WIDTH = 0.10   # m: wide regions are centre +- this (body position), before clipping
CLEARANCE = 0.01            # m: minimum gap between the footprint circles of two objects (wide draws)
REST_GAP = 0.002            # m: an object starts this far above its support and drops onto it
PENETRATION_TOL = 0.0005    # m: a contact deeper than this between two bodies is an overlap (a 2.4 mm
                            #    bowl/plate overlap launched the bowl at 1 m/s in the settle steps)
MAX_DRAWS = 50              # layouts tried per seed before giving up (each continues the RNG stream)
MAX_LIBERO_RESETS = 50      # LIBERO's own reset is retried on RandomizationError, as ControlEnv does
SEED_LIMIT = 2 ** 32        # numpy's legacy seeding accepts 0 .. 2**32 - 1


class PlacementError(RuntimeError):
    """No valid layout for (task, placement, seed) within MAX_DRAWS draws."""


# ---- public API ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Placement:
    """One drawn layout: the state to reset to and what a demo should record about it."""
    placement: str
    seed: int
    half_width: float | None                 # wide only
    state: np.ndarray                        # flat MuJoCo state for env.reset(init_state=state)
    draws: int                               # layouts drawn until a valid one (1 = the first)
    poses: dict[str, list[float]] = field(default_factory=dict)   # object_poses() of the layout

    def attrs(self) -> dict:
        """HDF5-attribute-safe record (str / int / float) of how the episode was initialised."""
        return {"placement": self.placement, "placement_seed": int(self.seed),
                "placement_half_width": float(self.half_width or 0.0),
                "placement_poses": json.dumps({k: [round(v, 5) for v in p] for k, p in self.poses.items()})}


def check_placement(placement: str) -> str:
    if placement not in PLACEMENTS:
        raise ValueError(f"unknown placement {placement!r}; valid: {', '.join(PLACEMENTS)}")
    return placement


def initial_state(env, placement: str, seed: int, *, half_width: float = DEFAULT_HALF_WIDTH) -> np.ndarray:
    """Flat MuJoCo state of layout `seed` in mode `placement`, to pass to env.reset(init_state=...).

    Deterministic in (task, placement, seed, half_width). For sampled / wide the env is left reset by
    LIBERO with that layout loaded (no settle steps, camera view not applied): call env.reset next.
    Raises ValueError for an unknown placement or an out-of-range seed, PlacementError when no valid
    layout is found.
    """
    return sample_placement(env, placement, seed, half_width=half_width).state


def sample_placement(env, placement: str, seed: int, *, half_width: float = DEFAULT_HALF_WIDTH) -> Placement:
    """Like initial_state, with the record of the draw (see Placement)."""
    check_placement(placement)
    if placement == "fixed":
        n = len(env.init_states)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) < n:
            raise ValueError(f"fixed placement: seed {seed!r} out of range for task {env.task.name!r}; "
                             f"valid: 0..{n - 1}")
        state = np.array(env.init_states[int(seed)], dtype=np.float64)
        return Placement("fixed", int(seed), None, state, 1, _poses_of_state(env, state))
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) < SEED_LIMIT:
        raise ValueError(f"{placement} placement: seed must be an integer in 0..{SEED_LIMIT - 1}, got {seed!r}")
    if placement == "wide" and not (isinstance(half_width, (int, float)) and 0 < half_width <= 1.0):
        raise ValueError(f"half_width must be in (0, 1] m, got {half_width!r}")
    from robosuite.utils.errors import RandomizationError
    seed = int(seed)
    last = ""
    with _numpy_seeded(seed), _pdb_disarmed():
        _libero_reset(env)
        layout = _Layout.read(env)
        ranges = _wide_ranges(layout, half_width) if placement == "wide" else None
        for draw in range(1, MAX_DRAWS + 1):
            try:
                if placement == "wide" or draw > 1:   # sampled: LIBERO's draw is the first one
                    _redraw(layout, ranges)
            except RandomizationError as e:
                last = f"sampler: {e}"
                continue
            _rest_on_supports(layout)
            overlaps = _overlaps(layout)
            if not overlaps:
                return Placement(placement, seed, half_width if placement == "wide" else None,
                                 env.sim_state(), draw, object_poses(env))
            last = "overlapping: " + ", ".join(f"{a}/{b} {1000 * d:.1f} mm" for a, b, d in overlaps[:4])
    raise PlacementError(f"task {env.task.name!r}, placement {placement!r}, seed {seed}: no valid layout in "
                         f"{MAX_DRAWS} draws (last: {last})")


def reset(env, placement: str, seed: int, *, half_width: float = DEFAULT_HALF_WIDTH) -> tuple[dict, Placement]:
    """Draw the layout and reset the env to it (settle steps included): (obs, Placement).

    env.reset runs with numpy's RNG seeded by `seed` (sims.libero.expert.reset_env), which re-draws the
    fixture poses the layout was placed against (they are not in the flat state).
    """
    from sims.libero.expert import reset_env
    p = sample_placement(env, placement, seed, half_width=half_width)
    obs = reset_env(env, p.seed if placement == "fixed" else p.state, p.seed)
    return obs, p


def object_poses(env) -> dict[str, list[float]]:
    """name -> world [x, y, z] (body position) of every movable object and every fixture of the task,
    as the simulator holds them now."""
    inner = env._env.env
    d = env.sim.data
    return {name: [float(v) for v in d.body_xpos[inner.obj_body_id[name]]]
            for name in list(inner.objects_dict) + list(inner.fixtures_dict)}


def check_at_rest(env, poses: dict[str, list[float]], *, max_shift: float = 0.005,
                  max_speed: float = 0.02) -> list[str]:
    """Problems (empty = none) with the movable objects now: moved more than max_shift (m) from
    `poses` (e.g. Placement.poses, before the settle steps), or moving faster than max_speed (m/s)."""
    inner = env._env.env
    now = object_poses(env)
    out = []
    for name, obj in inner.objects_dict.items():
        shift = float(np.linalg.norm(np.subtract(now[name], poses[name])))
        speed = float(np.linalg.norm(env.sim.data.get_joint_qvel(obj.joints[-1])[:3]))
        if shift > max_shift:
            out.append(f"{name} moved {1000 * shift:.1f} mm (z {1000 * (now[name][2] - poses[name][2]):+.1f} mm)")
        if speed > max_speed:
            out.append(f"{name} moves at {speed:.3f} m/s")
    return out


@dataclass(frozen=True)
class Workspace:
    """Where object centres may go, world frame: the bounding box of the task's BDDL regions on the
    floor / table (the area LIBERO lays this scene out in), and the top of that support."""
    regions: tuple[tuple[float, float], tuple[float, float]]   # ((x_lo, x_hi), (y_lo, y_hi))
    top: tuple[tuple[float, float], tuple[float, float]]       # support geom's xy extent (+-inf: plane)
    support: str                                               # support geom name
    support_z: float                                           # its top surface height

    def centre_bounds(self, radius: float) -> tuple[tuple[float, float], tuple[float, float]]:
        """Bounds for the centre of an object of footprint `radius`: inside the regions' box, and
        the whole footprint on the support top."""
        return tuple((max(r[0], t[0] + radius), min(r[1], t[1] - radius))
                     for r, t in zip(self.regions, self.top))


def workspace(env) -> Workspace:
    return _Layout.read(env).workspace


def wide_regions(env, half_width: float = DEFAULT_HALF_WIDTH) -> dict[str, tuple[list, list]]:
    """object -> (x_ranges, y_ranges), world frame, of the widened regions `wide` draws from."""
    layout = _Layout.read(env)
    ref = layout.reference_xy
    return {name: ([[lo + ref[0], hi + ref[0]] for lo, hi in xr], [[lo + ref[1], hi + ref[1]] for lo, hi in yr])
            for name, (xr, yr) in _wide_ranges(layout, half_width).items()}


# ---- the scene as the samplers see it --------------------------------------------------------------
class _Footprint:
    """What LIBERO's samplers read from a MujocoObject (name, horizontal_radius, bottom/top offsets,
    optional init_quat), with the radius and offsets measured from the collision geometry."""

    def __init__(self, name: str, radius: float, bottom: float, top: float, init_quat=None):
        self.name = name
        self.horizontal_radius = radius
        self.bottom_offset = np.array([0.0, 0.0, bottom])
        self.top_offset = np.array([0.0, 0.0, top])
        if init_quat is not None:
            self.init_quat = init_quat


@dataclass
class _Layout:
    """Who LIBERO places how, read from the env right after its reset."""
    env: object
    scene: "Scene"
    samplers: dict           # object -> its LIBERO region sampler (floor / table), LIBERO's order
    carried: dict            # object -> the movable object LIBERO places it on / in
    start: dict              # object -> (pos, quat) as LIBERO placed it
    workspace: Workspace
    reference_xy: np.ndarray  # the region samplers' reference_pos (BDDL ranges are relative to it)

    @classmethod
    def read(cls, env) -> "_Layout":
        from sims.libero.bddl_goals import Scene
        inner = env._env.env
        scene = Scene(env)
        objects = inner.objects_dict
        samplers = {}
        for s in inner.placement_initializer.samplers.values():
            names = [o.name for o in s.mujoco_objects]
            if all(n in objects for n in names) and len(names) == 1:
                samplers[names[0]] = s
        carried = {}
        for comp in (inner.conditional_placement_initializer, inner.conditional_placement_on_objects_initializer):
            for key, s in comp.samplers.items():
                ref = (comp.sample_args[key] or {}).get("reference")
                if ref in objects:
                    for o in s.mujoco_objects:
                        carried[o.name] = ref
        d = env.sim.data
        start = {n: (np.array(d.body_xpos[inner.obj_body_id[n]]), np.array(d.body_xquat[inner.obj_body_id[n]]))
                 for n in objects}
        ref = np.array(next(iter(samplers.values())).reference_pos if samplers else inner.workspace_offset,
                       dtype=np.float64)[:2]
        return cls(env, scene, samplers, carried, start, _read_workspace(env, scene, ref), ref)

    # geometry, measured now (world frame)
    def footprint(self, name: str, centred: bool = False, pad: float = 0.0) -> tuple[np.ndarray, _Footprint]:
        """(xy the circle is centred on, proxy): radius about the body origin (or about the AABB centre
        with `centred`, for obstacles that stay), z offsets relative to the body position."""
        s = self.scene.shape(name)
        pos = self.scene.pos(name)
        c = (s.lo[:2] + s.hi[:2]) / 2 if centred else pos[:2]
        r = float(np.linalg.norm(s.points[:, :2] - c, axis=1).max())
        obj = self.env._env.env.get_object(name)
        return c, _Footprint(name, r + pad, float(s.lo[2] - pos[2]), float(s.hi[2] - pos[2]),
                             getattr(obj, "init_quat", None))

    def movers(self) -> list[str]:
        """Objects placed on the floor / table by a region sampler, then those carried on them
        (each after the one it sits on)."""
        out = list(self.samplers)
        pending = dict(self.carried)
        while pending:
            ready = [n for n, ref in pending.items() if ref in out]
            if not ready:   # carried by something that stays (placed on a fixture site): stays too
                break
            for n in ready:
                out.append(n)
                pending.pop(n)
        return out


def _read_workspace(env, scene: "Scene", ref_xy: np.ndarray) -> Workspace:
    import mujoco
    inner = env._env.env
    boxes = []
    for reg in inner.parsed_problem["regions"].values():
        if reg.get("ranges") and reg["target"] not in inner.objects_dict and reg["target"] not in inner.fixtures_dict:
            for x0, y0, x1, y1 in reg["ranges"]:
                boxes.append((x0 + ref_xy[0], y0 + ref_xy[1], x1 + ref_xy[0], y1 + ref_xy[1]))
    b = np.array(boxes)
    regions = ((float(b[:, 0].min()), float(b[:, 2].max())), (float(b[:, 1].min()), float(b[:, 3].max())))
    centre = np.array([np.mean(regions[0]), np.mean(regions[1])])
    g = _support_geom(env, scene, centre)
    m, d = env.sim.model, env.sim.data
    size, pos = np.array(m.geom_size[g]), np.array(d.geom_xpos[g])
    R = np.array(d.geom_xmat[g]).reshape(3, 3)
    if int(m.geom_type[g]) == mujoco.mjtGeom.mjGEOM_PLANE:
        half = np.where(size[:2] > 0, size[:2], np.inf)    # plane size 0 = infinite
        top = ((pos[0] - half[0], pos[0] + half[0]), (pos[1] - half[1], pos[1] + half[1]))
        top_z = float(pos[2])
    else:                                                  # box: world AABB of the geom
        ext = np.abs(R) @ size[:3]
        top = ((pos[0] - ext[0], pos[0] + ext[0]), (pos[1] - ext[1], pos[1] + ext[1]))
        top_z = float(pos[2] + ext[2])
    top = tuple((float(a), float(b)) for a, b in top)
    return Workspace(regions, top, m.geom_id2name(g) or f"geom{g}", top_z)


def _support_geom(env, scene: "Scene", xy: np.ndarray) -> int:
    """The colliding arena geom (not robot, object or fixture) first hit straight down at xy."""
    import mujoco
    inner = env._env.env
    skip = set(scene._robot_bodies)
    for name in list(inner.objects_dict) + list(inner.fixtures_dict):
        skip.update(scene.bodies(name))
    m, d = scene.m, scene.d
    z = 5.0
    geomid = np.zeros(1, np.int32)
    for _ in range(100):
        dist = mujoco.mj_ray(m, d, np.array([xy[0], xy[1], z]), np.array([0.0, 0.0, -1.0]), None, 1, -1, geomid)
        if dist < 0:
            break
        g = int(geomid[0])
        if (m.geom_contype[g] or m.geom_conaffinity[g]) and int(m.geom_bodyid[g]) not in skip:
            return g
        z -= dist + 1e-4
    raise RuntimeError(f"task {env.task.name!r}: no floor / table under {np.round(xy, 3)}")


# ---- drawing -------------------------------------------------------------------------------------
def _wide_ranges(layout: _Layout, half_width: float) -> dict[str, tuple[list, list]]:
    """object -> (x_ranges, y_ranges) in its sampler's frame: each LIBERO range's centre +- half_width,
    clipped so that the object's centre stays in the workspace and its footprint on the support."""
    ref = layout.reference_xy
    out = {}
    for name, s in layout.samplers.items():
        _, fp = layout.footprint(name)
        bounds = layout.workspace.centre_bounds(fp.horizontal_radius)
        axes = []
        for ranges, (lo_w, hi_w), r0 in ((s.x_ranges, bounds[0], ref[0]), (s.y_ranges, bounds[1], ref[1])):
            widened = []
            for lo, hi in ranges:
                c = (lo + hi) / 2
                a, b = max(c - half_width, lo_w - r0), min(c + half_width, hi_w - r0)
                if a > b:                                  # centre outside the workspace: its nearest point
                    a = b = float(np.clip(c, lo_w - r0, hi_w - r0))
                widened.append([float(a), float(b)])
            axes.append(widened)
        out[name] = (axes[0], axes[1])
    return out


def _redraw(layout: _Layout, ranges: dict[str, tuple[list, list]] | None) -> None:
    """Place every region-sampled object again, in LIBERO's order, with a copy of its LIBERO sampler,
    avoiding what stays (fixtures, objects on fixtures) and what was placed before it; then move
    carried objects with what carries them. Writes the free-joint qpos (z is set afterwards by
    _rest_on_supports).

    ranges=None (a `sampled` redraw): the samplers exactly as LIBERO built them (its regions, its
    horizontal_radius). Otherwise (`wide`): the given ranges for the object's centre, and the radii
    measured from the collision geometry plus CLEARANCE / 2 each."""
    inner = layout.env._env.env
    movers = set(layout.movers())
    measured = ranges is not None
    placed = {}
    for name in list(inner.fixtures_dict) + [n for n in inner.objects_dict if n not in movers]:
        pos = layout.scene.pos(name)
        if measured:
            try:
                c, fp = layout.footprint(name, centred=True, pad=CLEARANCE / 2)
            except ValueError:                             # no collision geometry: nothing to avoid
                continue
            placed[name] = ((c[0], c[1], float(pos[2])), None, fp)
        else:
            placed[name] = (tuple(pos), None, inner.get_object(name))
    for name, sampler in layout.samplers.items():
        s = copy.copy(sampler)                             # the original stays as LIBERO built it
        if measured:
            s.mujoco_objects = [layout.footprint(name, pad=CLEARANCE / 2)[1]]
            s.x_ranges, s.y_ranges = [list(r) for r in ranges[name][0]], [list(r) for r in ranges[name][1]]
            s.num_ranges = len(s.x_ranges)
            s.ensure_object_boundary_in_range = False      # the ranges are for the centre already
            s.ensure_valid_placement = True
        placed = s.sample(fixtures=placed, reference=None, on_top=True)
    sim = layout.env.sim
    moved = {}
    for name in layout.samplers:
        pos, quat, _ = placed[name]
        _set_free_pose(inner, sim, name, np.array(pos), np.array(quat))
        moved[name] = np.array(pos[:2]) - layout.start[name][0][:2]
    for name in layout.movers()[len(layout.samplers):]:    # carried: same xy shift as the carrier
        moved[name] = moved[layout.carried[name]]
        pos, quat = layout.start[name]
        _set_free_pose(inner, sim, name, pos + np.r_[moved[name], 0.0], quat)
    sim.forward()


def _set_free_pose(inner, sim, name: str, pos: np.ndarray, quat: np.ndarray) -> None:
    sim.data.set_joint_qpos(inner.objects_dict[name].joints[-1], np.concatenate([pos, quat]))


def _rest_on_supports(layout: _Layout) -> None:
    """Set each movable object's z so its lowest collision point is REST_GAP above its support:
    * placed on the floor / table: the workspace's support top;
    * carried (on / in another movable object): the top of the carrier's AABB (a cookie box, a
      ramekin); carriers come first in movers(), so what they carry follows them;
    * placed on a fixture's site (cabinet top, drawer, stove): the highest fixture / arena surface
      that vertical rays find under its footprint, below its lowest point (LIBERO places these 8-10 cm
      above their support, in its fixed states too). Left as LIBERO placed it when no ray hits."""
    inner = layout.env._env.env
    sim = layout.env.sim
    sc = layout.scene
    movers = layout.movers()
    for name in movers + [n for n in inner.objects_dict if n not in movers]:
        sim.forward()
        carrier = layout.carried.get(name)
        if name in layout.samplers:
            support = layout.workspace.support_z
        elif name in movers:
            support = float(sc.shape(carrier).hi[2])
        else:
            support = _fixture_surface_below(layout, name)
            if support is None:
                continue
        dz = support + REST_GAP - float(sc.shape(name).lo[2])
        j = inner.objects_dict[name].joints[-1]
        q = np.array(sim.data.get_joint_qpos(j))
        q[2] += dz
        sim.data.set_joint_qpos(j, q)
    sim.forward()


def _fixture_surface_below(layout: _Layout, name: str, tol: float = 0.005) -> float | None:
    """Highest point, at most `tol` above the object's lowest point, where vertical rays cast down
    through its footprint hit a colliding geom of a fixture or of the arena (each geom is ray-cast on
    its own, so coincident visual geoms cannot hide it). None when nothing is hit."""
    import mujoco
    inner = layout.env._env.env
    sc = layout.scene
    m, d = sc.m, sc.d
    skip = set(sc._robot_bodies)
    for other in inner.objects_dict:
        skip.update(sc.bodies(other))
    s = sc.shape(name)
    z0 = float(s.hi[2]) + 0.005
    pick = np.linspace(0, len(s.points) - 1, min(len(s.points), 32)).astype(int)
    xys = np.r_[sc.pos(name)[None, :2], s.points[pick, :2]]
    lo_xy, hi_xy = xys.min(0), xys.max(0)
    plane = mujoco.mjtGeom.mjGEOM_PLANE

    def near(g: int) -> bool:      # bounding sphere overlaps the footprint's box (planes: always)
        c, r = d.geom_xpos[g][:2], m.geom_rbound[g]
        return int(m.geom_type[g]) == plane or bool(np.all(c + r >= lo_xy) and np.all(c - r <= hi_xy))

    geoms = [g for g in range(m.ngeom) if (m.geom_contype[g] or m.geom_conaffinity[g])
             and int(m.geom_bodyid[g]) not in skip and near(g)]
    down = np.array([0.0, 0.0, -1.0])
    best = None
    for xy in xys:
        p = np.array([xy[0], xy[1], z0])
        for g in geoms:
            kind = int(m.geom_type[g])
            if kind == mujoco.mjtGeom.mjGEOM_MESH:
                dist = mujoco.mj_rayMesh(m, d, g, p, down)
            elif kind == plane:    # the floor: horizontal
                dist = z0 - float(d.geom_xpos[g][2])
            else:
                dist = mujoco.mju_rayGeom(d.geom_xpos[g], d.geom_xmat[g], m.geom_size[g], p, down, kind)
            if dist >= 0 and z0 - dist <= s.lo[2] + tol:
                best = z0 - dist if best is None else max(best, z0 - dist)
    return best


def _overlaps(layout: _Layout) -> list[tuple[str, str, float]]:
    """(a, b, depth) for each MuJoCo contact deeper than PENETRATION_TOL between two different
    bodies (objects, fixtures, the robot, the arena) when one of them is a movable object."""
    inner = layout.env._env.env
    m, d = layout.scene.m, layout.scene.d
    owner = {}
    for name in list(inner.objects_dict) + list(inner.fixtures_dict):
        for b in layout.scene.bodies(name):
            owner[b] = name
    out = []
    for i in range(d.ncon):
        c = d.contact[i]
        if c.dist >= -PENETRATION_TOL:
            continue
        a, b = (_owner_name(m, owner, int(m.geom_bodyid[g])) for g in (c.geom1, c.geom2))
        if a != b and (a in inner.objects_dict or b in inner.objects_dict):
            out.append((a, b, -float(c.dist)))
    return out


def _owner_name(m, owner: dict, body: int) -> str:
    import mujoco
    if body in owner:
        return owner[body]
    name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, body) or ""
    return "robot" if name.startswith(ROBOT_PREFIXES) else "arena"


# ---- LIBERO's reset, deterministic ---------------------------------------------------------------
def _libero_reset(env) -> None:
    """LIBERO's own reset (ControlEnv.reset: the inner env's reset, retried on RandomizationError,
    here bounded), always without rebuilding the model: a hard reset recompiles the scene XML (about
    5 s for a LIBERO-Object scene on this machine) and draws the same layout as a soft one from the
    same RNG state, given the fixtures are first put back at their XML poses (a soft reset computes
    site positions from the previous episode's fixture poses before re-drawing them, which would make
    the layout depend on history). tests/test_placement.py checks both facts."""
    from robosuite.utils.errors import RandomizationError
    inner = env._env.env
    _restore_xml_fixture_poses(inner)
    hard, inner.hard_reset = inner.hard_reset, False
    try:
        for _ in range(MAX_LIBERO_RESETS):
            try:
                inner.reset()
                return
            except RandomizationError:
                continue
    finally:
        inner.hard_reset = hard
    raise PlacementError(f"task {env.task.name!r}: LIBERO's reset failed {MAX_LIBERO_RESETS} times")


def _restore_xml_fixture_poses(inner) -> None:
    from robosuite.utils.mjcf_utils import string_to_array
    m = inner.sim.model
    for fixture in inner.fixtures_dict.values():
        el = inner.model.worldbody.find(f".//body[@name='{fixture.root_body}']")
        if el is None:
            continue
        bid = m.body_name2id(fixture.root_body)
        m.body_pos[bid] = string_to_array(el.get("pos", "0 0 0"))
        m.body_quat[bid] = string_to_array(el.get("quat", "1 0 0 0"))


def _poses_of_state(env, state: np.ndarray) -> dict[str, list[float]]:
    """object_poses for a flat state, the current sim state restored afterwards."""
    sim = env.sim
    saved = sim.get_state().flatten()
    sim.set_state_from_flattened(np.asarray(state, np.float64))
    sim.forward()
    try:
        return object_poses(env)
    finally:
        sim.set_state_from_flattened(saved)
        sim.forward()


@contextmanager
def _numpy_seeded(seed: int):
    """numpy's global RNG (what LIBERO's samplers draw from) seeded for the block, then restored."""
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(saved)


@contextmanager
def _pdb_disarmed():
    """LIBERO's SiteRegionRandomSampler calls pdb.set_trace() before raising RandomizationError when
    it cannot place an object; make that a no-op so the error reaches the retry loop (a batch job or
    a test would otherwise hang on the debugger prompt)."""
    with mock.patch("pdb.set_trace", lambda *a, **k: None):
        yield


__all__ = ["PLACEMENTS", "DEFAULT_HALF_WIDTH", "Placement", "PlacementError", "Workspace", "check_at_rest",
           "check_placement", "initial_state", "object_poses", "reset", "sample_placement", "wide_regions",
           "workspace"]
