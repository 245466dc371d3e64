"""What a LIBERO task asks for and where things are: goal predicates from the BDDL file, and the
geometry of scene entities (objects, fixtures, region sites) read from the live MuJoCo model.

    scene = Scene(env)                       # env: sims.libero.env.LiberoEnv, after reset()
    scene.goals                              # [Goal('in', 'alphabet_soup_1', 'basket_1_contain_region')]
    box = scene.shape('alphabet_soup_1')     # world-frame points of its collision geoms -> Shape
    box.lo, box.hi, box.center_xy, box.axes  # AABB, footprint centre, horizontal principal axes
    scene.region('basket_1_contain_region')  # Region: centre, half sizes, world rotation, parent
    scene.surface_z(xy, z_from, exclude)     # height of the first collision surface below a point

Everything is privileged simulator state: the scripted expert may use it, a policy never does.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sims.gl import configure_gl

configure_gl()  # before MuJoCo is imported
import mujoco  # noqa: E402

# Sub-goal order for the scripted expert: open things first (a closed drawer blocks `In`), then move
# objects, then close, and switch appliances last.
PREDICATE_ORDER = {"open": 0, "in": 1, "on": 1, "close": 2, "turnon": 3, "turnoff": 3}


@dataclass(frozen=True)
class Goal:
    predicate: str      # lower case: in, on, open, close, turnon, turnoff
    args: tuple[str, ...]

    @property
    def subject(self) -> str:
        return self.args[0]

    @property
    def target(self) -> str | None:
        return self.args[1] if len(self.args) > 1 else None

    def __str__(self) -> str:
        return f"({self.predicate} {' '.join(self.args)})"


def parse_goals(parsed_problem: dict) -> list[Goal]:
    """LIBERO's parsed `goal_state` (a list of [predicate, args...], implicitly AND-ed) -> goals."""
    goals = []
    for g in parsed_problem["goal_state"]:
        if isinstance(g[0], list):  # nested (And ...) groups are flattened
            goals += parse_goals({"goal_state": g})
            continue
        pred = str(g[0]).lower()
        if pred == "and":
            goals += parse_goals({"goal_state": g[1:]})
            continue
        goals.append(Goal(pred, tuple(str(a) for a in g[1:])))
    return goals


def order_goals(goals: list[Goal]) -> list[Goal]:
    return sorted(goals, key=lambda g: PREDICATE_ORDER.get(g.predicate, 9))


@dataclass
class Shape:
    """Collision geometry of one body subtree, world frame, at the moment it was read."""
    points: np.ndarray   # (N, 3) sample points (box corners, mesh vertices, cylinder rims)
    lo: np.ndarray       # (3,) AABB min
    hi: np.ndarray       # (3,) AABB max

    @property
    def center(self) -> np.ndarray:
        return (self.lo + self.hi) / 2

    @property
    def height(self) -> float:
        return float(self.hi[2] - self.lo[2])

    def axes(self) -> tuple[np.ndarray, float, float]:
        """Horizontal principal axes of the footprint: (long axis unit xy, long extent, short extent)."""
        xy = self.points[:, :2] - self.points[:, :2].mean(0)
        if len(xy) < 3 or np.allclose(xy, 0):
            return np.array([1.0, 0.0]), 0.0, 0.0
        _, vecs = np.linalg.eigh(xy.T @ xy)
        long_ax = vecs[:, 1]
        short_ax = vecs[:, 0]
        ext_long = float(np.ptp(xy @ long_ax))
        ext_short = float(np.ptp(xy @ short_ax))
        return long_ax, ext_long, ext_short


@dataclass
class Region:
    name: str
    center: np.ndarray   # (3,) site position
    rot: np.ndarray      # (3, 3) site world rotation
    size: np.ndarray     # (3,) half sizes (site frame)
    parent: str | None   # owning object / fixture name

    def half_extent_world(self) -> np.ndarray:
        return np.abs(self.rot @ self.size)


def _geom_points(m, d, g: int) -> np.ndarray:
    """Sample points on geom g's surface in world frame (enough for AABBs and footprints)."""
    t, size = int(m.geom_type[g]), m.geom_size[g]
    if t == mujoco.mjtGeom.mjGEOM_MESH:
        mid = int(m.geom_dataid[g])
        a, n = int(m.mesh_vertadr[mid]), int(m.mesh_vertnum[mid])
        local = np.array(m.mesh_vert[a:a + n], dtype=np.float64)
    elif t == mujoco.mjtGeom.mjGEOM_BOX:
        local = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * size[:3]
    elif t in (mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_CAPSULE):
        r, h = size[0], size[1] + (size[0] if t == mujoco.mjtGeom.mjGEOM_CAPSULE else 0.0)
        ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
        ring = np.c_[r * np.cos(ang), r * np.sin(ang)]
        local = np.r_[np.c_[ring, np.full(16, -h)], np.c_[ring, np.full(16, h)]]
    elif t in (mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_ELLIPSOID):
        s = size[:3] if t == mujoco.mjtGeom.mjGEOM_ELLIPSOID else np.full(3, size[0])
        local = np.r_[np.diag(s), -np.diag(s)]
    else:  # planes, height fields: not part of movable objects
        return np.zeros((0, 3))
    R = np.array(d.geom_xmat[g]).reshape(3, 3)
    return local @ R.T + np.array(d.geom_xpos[g])


@dataclass
class Joint:
    name: str
    kind: str            # "slide" or "hinge"
    qpos: float
    body: int            # the moving body
    anchor: np.ndarray   # (3,) world
    axis: np.ndarray     # (3,) world unit
    limits: tuple[float, float]


class Scene:
    """Goal predicates and live geometry of a LIBERO scene (one env; re-read after each reset)."""

    def __init__(self, env):
        self.env = env
        self.problem = env._env.env          # LIBERO problem env (BDDLBaseDomain subclass)
        self.goals = parse_goals(self.problem.parsed_problem)
        self._bodies_cache: dict[str, list[int]] = {}
        m = self.m
        self._robot_bodies = {b for b in range(m.nbody)
                              if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "").startswith(
                                  ("robot0_", "gripper0_", "mount0_"))}

    @property
    def m(self):
        return self.env.sim.model._model

    @property
    def d(self):
        return self.env.sim.data._data

    # ---- entities ---------------------------------------------------------------------------
    def is_object(self, name: str) -> bool:
        return name in self.problem.objects_dict

    def is_fixture(self, name: str) -> bool:
        return name in self.problem.fixtures_dict

    def is_region(self, name: str) -> bool:
        return name in self.problem.object_sites_dict

    def entity(self, name: str):
        obj = self.problem.get_object(name)
        if obj is None:
            raise ValueError(f"task {self.env.task.name!r}: no object, fixture or region named {name!r}")
        return obj

    def body_id(self, name: str) -> int:
        return int(self.problem.obj_body_id[name])

    def bodies(self, name: str) -> list[int]:
        """Body ids of an object's / fixture's subtree (root first)."""
        if name not in self._bodies_cache:
            root = self.body_id(name)
            m = self.m
            out = [root]
            for b in range(root + 1, m.nbody):
                p = b
                while p > 0 and p != root:
                    p = int(m.body_parentid[p])
                if p == root:
                    out.append(b)
            self._bodies_cache[name] = out
        return self._bodies_cache[name]

    def collision_geoms(self, name: str, body: int | None = None) -> list[int]:
        m = self.m
        bodies = set(self.bodies(name)) if body is None else {body}
        return [g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in bodies
                and (m.geom_contype[g] or m.geom_conaffinity[g])]

    def shape(self, name: str, body: int | None = None) -> Shape:
        geoms = self.collision_geoms(name, body)
        if not geoms:
            raise ValueError(f"task {self.env.task.name!r}: {name!r} has no collision geoms")
        pts = np.concatenate([_geom_points(self.m, self.d, g) for g in geoms])
        return Shape(pts, pts.min(0), pts.max(0))

    def pos(self, name: str) -> np.ndarray:
        """Body position (what LIBERO's predicates test) of an object/fixture, or a site's position."""
        if self.is_region(name):
            return np.array(self.env.sim.data.get_site_xpos(name))
        return np.array(self.d.xpos[self.body_id(name)])

    def quat(self, name: str) -> np.ndarray:
        """Body orientation, MuJoCo (w, x, y, z)."""
        return np.array(self.d.xquat[self.body_id(name)])

    def region(self, name: str) -> Region:
        site = self.problem.object_sites_dict[name]
        sid = self.env.sim.model.site_name2id(name)
        return Region(name=name, center=np.array(self.d.site_xpos[sid]),
                      rot=np.array(self.d.site_xmat[sid]).reshape(3, 3),
                      size=np.array(self.m.site_size[sid], dtype=np.float64),
                      parent=getattr(site, "parent_name", None))

    def joints(self, name: str) -> list[Joint]:
        """The hinge / slide joints that a goal on `name` (an articulated object, or one of its
        regions such as a drawer) moves, with their live state."""
        ent = self.entity(name)
        m, d = self.m, self.d
        out = []
        for jn in getattr(ent, "joints", None) or []:
            j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, jn)
            if j < 0 or m.jnt_type[j] not in (mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_HINGE):
                continue
            out.append(Joint(name=jn, kind="slide" if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE else "hinge",
                             qpos=float(d.qpos[m.jnt_qposadr[j]]), body=int(m.jnt_bodyid[j]),
                             anchor=np.array(d.xanchor[j]), axis=np.array(d.xaxis[j]),
                             limits=(float(m.jnt_range[j][0]), float(m.jnt_range[j][1]))))
        return out

    def articulation_range(self, goal: Goal) -> tuple[float, float] | None:
        """The qpos interval in which LIBERO counts `goal` (open/close/turnon/turnoff) as true."""
        ent = self.entity(goal.subject)
        owner = ent
        if self.is_region(goal.subject):
            owner = self.entity(self.region(goal.subject).parent)
        props = getattr(owner, "object_properties", {}).get("articulation", {})
        key = {"open": "default_open_ranges", "close": "default_close_ranges",
               "turnon": "default_turnon_ranges", "turnoff": "default_turnoff_ranges"}[goal.predicate]
        r = props.get(key) or []
        return (float(min(r)), float(max(r))) if len(r) == 2 else None

    def body_shape(self, name: str, body: int) -> Shape:
        """Collision geometry of one body of an entity (a drawer, a knob) and its sub-bodies."""
        m = self.m
        sub = [b for b in self.bodies(name) if b == body or self._descends(b, body)]
        geoms = [g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in sub and (m.geom_contype[g] or m.geom_conaffinity[g])]
        if not geoms:
            raise ValueError(f"task {self.env.task.name!r}: body {body} of {name!r} has no collision geoms")
        pts = np.concatenate([_geom_points(m, self.d, g) for g in geoms])
        return Shape(pts, pts.min(0), pts.max(0))

    def _descends(self, b: int, root: int) -> bool:
        while b > 0:
            if b == root:
                return True
            b = int(self.m.body_parentid[b])
        return False

    def holds(self, goal: Goal) -> bool:
        """Whether a goal predicate is true now (LIBERO's own evaluation)."""
        return bool(self.problem._eval_predicate([goal.predicate, *goal.args]))

    # ---- rays -------------------------------------------------------------------------------
    def surface_z(self, xy, z_from: float, exclude: tuple[str, ...] = (), depth: float = 1.0,
                  up: bool = False) -> float | None:
        """z of the first collision surface straight below (xy, z_from) (above it with `up`),
        ignoring the robot and the bodies of `exclude`; None when nothing is hit within `depth`."""
        m, d = self.m, self.d
        sign = 1.0 if up else -1.0
        skip = set(self._robot_bodies)
        for name in exclude:
            skip.update(self.bodies(name))
        z = z_from
        geomid = np.zeros(1, np.int32)
        for _ in range(60):
            dist = mujoco.mj_ray(m, d, np.array([xy[0], xy[1], z], np.float64), np.array([0, 0, sign]),
                                 None, 1, -1, geomid)
            if dist < 0 or abs(z + sign * dist - z_from) > depth:
                return None
            hit = z + sign * dist
            g = int(geomid[0])
            collides = m.geom_contype[g] or m.geom_conaffinity[g]   # visual geoms do not hold things up
            if collides and int(m.geom_bodyid[g]) not in skip:
                return float(hit)
            z = hit + sign * 1e-4
        return None
