"""Camera viewpoints: a registry of named views and parametric orbits of the agentview camera.

A view moves only the `agentview` camera (the wrist camera is attached to the gripper). Every view
is defined relative to the scene's default agentview pose:

* The **pivot** is the point where the default camera's optical axis meets the horizontal work
  surface (the plane z = workspace height of the scene: table top, or the floor).
* An **orbit** view turns the camera about the vertical through the pivot by `yaw` degrees
  (positive = counter-clockwise seen from above), raises its elevation above the pivot by `elev`
  degrees, scales its distance to the pivot by `dist`, and looks at the pivot again (no roll).
  `fovy` (degrees) optionally replaces the field of view. `pan` and `tilt` (degrees) then turn the
  camera in place about its own vertical and horizontal axes (positive: to the left, upwards), so the
  pivot leaves the image centre (LIBERO-plus's in-place yaw and pitch).
* An **offset** view (the Adapt3R presets) translates the camera by a world-frame vector, then looks
  at the pivot.
* `original` leaves the default pose untouched, bit for bit.

Names: `original`; per scene family the three unseen views `unseen_left`, `unseen_right`,
`unseen_high`; the Adapt3R presets `adapt3r_small`, `adapt3r_medium`, `adapt3r_large`; and parametric
views written `yaw=30,elev=10,dist=0.9[,fovy=50,pan=5,tilt=-5]`. View sets: `unseen`, `adapt3r`, `all`
(original + unseen), `named` (every named view), `sweep` (yaw -45..45 and elevation -10..+30 deg),
`levels` (camera-shift levels 1-5, two views each: `level1a` .. `level5b`; `level3` is one level).

Camera-shift levels follow LIBERO-plus's parameterisation of agentview perturbations (azimuth orbit up
to +-75 deg, elevation 0 or +15 deg, distance x1 to x2, in-place yaw and pitch up to 10 deg), every
factor growing with the level L: view `a` orbits left by 15L deg at the original elevation, moves
out to x(1 + 0.25(L-1)) and pans 2L deg; view `b` orbits right by 15L deg, 15 deg higher, at the same
distance, and pans -2L and tilts 2L deg (see `level_views`).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np

from sims.gl import configure_gl

PARAM_KEYS = ("yaw", "elev", "dist", "fovy", "pan", "tilt")


@dataclass(frozen=True)
class View:
    name: str
    yaw: float = 0.0
    elev: float = 0.0
    dist: float = 1.0
    fovy: float | None = None
    offset: tuple[float, float, float] | None = None
    pan: float = 0.0      # in-place turn about the camera's vertical axis after looking at the pivot (deg)
    tilt: float = 0.0     # in-place turn about the camera's horizontal axis (deg, positive: up)

    @property
    def is_original(self) -> bool:
        return (self.yaw == 0.0 and self.elev == 0.0 and self.dist == 1.0 and self.fovy is None
                and self.offset is None and self.pan == 0.0 and self.tilt == 0.0)

    def pose(self, default_pos: np.ndarray, default_quat: np.ndarray, pivot: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        """New (pos, quat wxyz) of the camera given its default pose and the pivot."""
        default_pos = np.asarray(default_pos, dtype=np.float64)
        if self.offset is None and self.yaw == 0 and self.elev == 0 and self.dist == 1:  # position untouched
            quat = np.asarray(default_quat, dtype=np.float64).copy()
            return default_pos.copy(), (quat if self.pan == 0 and self.tilt == 0 else self._turn(quat))
        if self.offset is not None:
            pos = default_pos + np.asarray(self.offset, dtype=np.float64)
        else:
            v = default_pos - pivot
            r = float(np.linalg.norm(v))
            az = math.atan2(v[1], v[0]) + math.radians(self.yaw)
            el = math.asin(v[2] / r) + math.radians(self.elev)
            if not -math.pi / 2 < el < math.pi / 2:
                raise ValueError(f"view {self.name!r}: elevation {math.degrees(el):.1f} deg is outside (-90, 90)")
            r *= self.dist
            pos = pivot + r * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        quat = look_at_quat(pos, pivot)
        return pos, (quat if self.pan == 0 and self.tilt == 0 else self._turn(quat))

    def _turn(self, quat: np.ndarray) -> np.ndarray:
        """`quat` turned in place: pan about the camera's +y (up) axis, then tilt about its +x axis."""
        a, b = math.radians(self.pan), math.radians(self.tilt)
        pan = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
        tilt = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
        return mat_to_quat(quat_to_mat(quat) @ pan @ tilt)


def look_at_quat(pos: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """MuJoCo camera quaternion (w, x, y, z) looking from `pos` at `target`, no roll.

    MuJoCo cameras look along their -z axis with +y up and +x to the right.
    """
    f = np.asarray(target, dtype=np.float64) - np.asarray(pos, dtype=np.float64)
    f /= np.linalg.norm(f)
    x = np.cross(f, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("camera looks straight up or down: look-at orientation undefined")
    x /= np.linalg.norm(x)
    z = -f
    y = np.cross(z, x)
    return mat_to_quat(np.stack([x, y, z], axis=1))


def mat_to_quat(R: np.ndarray) -> np.ndarray:
    configure_gl()
    import mujoco
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return q


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    configure_gl()
    import mujoco
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(q, dtype=np.float64))
    return R.reshape(3, 3)


def optical_axis_pivot(pos: np.ndarray, quat: np.ndarray, plane_z: float) -> np.ndarray:
    """Point where the camera's optical axis (-z of its frame) meets the plane z = plane_z."""
    d = -quat_to_mat(quat)[:, 2]
    if d[2] >= -1e-6:
        raise ValueError("camera does not look down at the work surface: no pivot")
    t = (plane_z - pos[2]) / d[2]
    return np.asarray(pos, dtype=np.float64) + t * d


@dataclass(frozen=True)
class CameraInfo:
    """Pinhole model of a rendered camera, for *upright* images (row 0 = top).

    `K` is the 3x3 intrinsic matrix; `world_from_camera` a 4x4 pose in the OpenCV camera convention
    (x right, y down, z forward), so that a world point X projects to `K @ inv(world_from_camera) @ X`.
    `pos`/`quat` are MuJoCo's (camera looks along -z, y up; quat w, x, y, z).
    """
    name: str
    width: int
    height: int
    fovy: float
    pos: np.ndarray = field(repr=False)
    quat: np.ndarray = field(repr=False)

    @property
    def K(self) -> np.ndarray:
        f = 0.5 * self.height / math.tan(math.radians(self.fovy) / 2)
        return np.array([[f, 0, self.width / 2], [0, f, self.height / 2], [0, 0, 1.0]])

    @property
    def world_from_camera(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = quat_to_mat(self.quat) @ np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = self.pos
        return T

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """World points `[N, 3]` -> pixel coordinates `[N, 2]` (u = column, v = row) of upright images."""
        T = np.linalg.inv(self.world_from_camera)
        pc = (T[:3, :3] @ np.asarray(points_world, dtype=np.float64).T).T + T[:3, 3]
        uv = (self.K @ pc.T).T
        return uv[:, :2] / uv[:, 2:3]


# ---- registry -----------------------------------------------------------------------------------
# Unseen views, per scene family. All LIBERO agentview cameras look down 32-39 deg from 0.9-1.3 m,
# so one set of orbits fits most families; where a scene needs other numbers it overrides them.
_UNSEEN_BASE = {
    "unseen_left": dict(yaw=30.0),
    "unseen_right": dict(yaw=-30.0, elev=10.0),
    "unseen_high": dict(elev=20.0, dist=1.1),
}
FAMILY_UNSEEN: dict[str, dict[str, dict]] = {
    fam: dict(_UNSEEN_BASE) for fam in ("floor", "kitchen", "living_room", "study", "coffee_table")
}
# Tabletop (spatial, goal): the wooden cabinet at the front left hides most of the table from the
# low right orbit; a steeper, smaller turn keeps the workspace visible.
FAMILY_UNSEEN["tabletop"] = {**_UNSEEN_BASE, "unseen_right": dict(yaw=-25.0, elev=20.0)}
# CALVIN env D (sims/calvin/env.py), family "calvin": its static camera looks down 30 deg from 4.2 m with a
# 10 deg field of view, so the table fills the image; the side orbits step back a little (dist > 1) to
# keep the whole table, the slider cabinet, the lightbulb and the drawer in the picture.
CALVIN_UNSEEN = {
    "unseen_left": dict(yaw=30.0, dist=1.15),
    "unseen_right": dict(yaw=-30.0, dist=1.15),
    "unseen_high": dict(elev=20.0, dist=1.1),
    "unseen_low": dict(elev=-15.0, dist=1.1),
}
FAMILY_UNSEEN["calvin"] = dict(CALVIN_UNSEEN)
# Adapt3R (Wilcox et al. 2025) agentview presets: world-frame translations, then look at the scene.
ADAPT3R = {
    "adapt3r_small": (0.0, 0.3, -0.1),
    "adapt3r_medium": (-0.2, 0.7, -0.2),
    "adapt3r_large": (-1.2, 1.0, -0.2),
}
SWEEP_YAW = tuple(range(-45, 46, 15))
SWEEP_ELEV = tuple(range(-10, 31, 10))
LEVELS = (1, 2, 3, 4, 5)
LEVEL_VARIANTS = ("a", "b")


def level_view(level: int, variant: str) -> View:
    """Camera-shift level `level` (1-5), variant a or b (module docstring: LIBERO-plus's factors)."""
    if level not in LEVELS or variant not in LEVEL_VARIANTS:
        raise ValueError(f"unknown level view level{level}{variant}; valid: level1a..level{LEVELS[-1]}b")
    L = float(level)
    if variant == "a":
        return View(f"level{level}a", yaw=15.0 * L, dist=1.0 + 0.25 * (L - 1), pan=2.0 * L)
    return View(f"level{level}b", yaw=-15.0 * L, elev=15.0, pan=-2.0 * L, tilt=2.0 * L)


def level_views(level: int | None = None) -> list[View]:
    """Both views of one level, or of every level (the `levels` set)."""
    return [level_view(L, v) for L in ([level] if level is not None else LEVELS) for v in LEVEL_VARIANTS]


def view_level(name: str) -> int | None:
    """The camera-shift level of a view name (0 for original, None for a view outside the levels)."""
    if name == "original":
        return 0
    m = re.fullmatch(r"level([1-9])[a-z]", name)
    return int(m.group(1)) if m else None


def unseen_names(family: str | None = None) -> list[str]:
    return list(FAMILY_UNSEEN.get(family or "tabletop", _UNSEEN_BASE))


def named_views(family: str | None = None) -> list[str]:
    return ["original", *unseen_names(family), *ADAPT3R]


def sweep_views() -> list[View]:
    views = [View(f"yaw={y}", yaw=float(y)) for y in SWEEP_YAW]
    views += [View(f"elev={e}", elev=float(e)) for e in SWEEP_ELEV if e != 0]
    return views


SETS = ("unseen", "adapt3r", "all", "named", "sweep", "levels")


def get_view(name: str, family: str | None = None) -> View:
    """One view by name or parametric spec (`yaw=30,elev=10`)."""
    name = str(name).strip()
    if "=" in name:
        return _parametric(name)
    if name == "original":
        return View("original")
    table = FAMILY_UNSEEN.get(family or "tabletop", _UNSEEN_BASE)
    if name in table:
        return View(name, **table[name])
    if name in ADAPT3R:
        return View(name, offset=ADAPT3R[name])
    m = re.fullmatch(r"level([0-9]+)([a-z])", name)
    if m:
        return level_view(int(m.group(1)), m.group(2))
    raise ValueError(f"unknown view {name!r}; valid: {', '.join(named_views(family))}, "
                     f"level1a..level5b, sets {', '.join(SETS)}, or parametric 'yaw=30,elev=10,dist=0.9,fovy=50,pan=5,tilt=-5'")


def _parametric(spec: str) -> View:
    params: dict[str, float] = {}
    for part in spec.split(","):
        key, _, value = part.partition("=")
        key = key.strip()
        if key not in PARAM_KEYS:
            raise ValueError(f"view {spec!r}: unknown parameter {key!r}; valid: {', '.join(PARAM_KEYS)}")
        try:
            params[key] = float(value)
        except ValueError:
            raise ValueError(f"view {spec!r}: {key}={value!r} is not a number") from None
    if "dist" in params and params["dist"] <= 0:
        raise ValueError(f"view {spec!r}: dist must be > 0 (a multiple of the default distance)")
    if "fovy" in params and not 1.0 <= params["fovy"] <= 170.0:
        raise ValueError(f"view {spec!r}: fovy must be in [1, 170] degrees")
    return View(spec.replace(" ", ""), **params)


def resolve_views(spec: str | None, family: str | None = None) -> list[View]:
    """A VIEWS= string -> list of views.

    Items are separated by ',' (or ';'); a parametric view's `key=value` parts stay together until a
    key repeats or a named item follows: `original,yaw=30,elev=10,yaw=-30` is three views.
    """
    if spec is None or not str(spec).strip():
        spec = "original"
    items: list[str] = []
    group: list[str] = []
    for token in [t.strip() for t in str(spec).replace(";", ",").split(",") if t.strip()]:
        if "=" in token:
            key = token.split("=", 1)[0].strip()
            if any(g.split("=", 1)[0].strip() == key for g in group):
                items.append(",".join(group))
                group = []
            group.append(token)
            continue
        if group:
            items.append(",".join(group))
            group = []
        items.append(token)
    if group:
        items.append(",".join(group))

    views: list[View] = []
    for item in items:
        if item == "unseen":
            views += [get_view(n, family) for n in unseen_names(family)]
        elif item == "adapt3r":
            views += [get_view(n, family) for n in ADAPT3R]
        elif item == "all":
            views += [get_view(n, family) for n in ["original", *unseen_names(family)]]
        elif item == "named":
            views += [get_view(n, family) for n in named_views(family)]
        elif item == "sweep":
            views += sweep_views()
        elif item == "levels":
            views += level_views()
        elif re.fullmatch(r"level[0-9]+", item):
            level = int(item[5:])
            if level not in LEVELS:
                raise ValueError(f"unknown camera-shift level {item!r}; valid: level1..level{LEVELS[-1]} or levels")
            views += level_views(level)
        else:
            views.append(get_view(item, family))
    seen, unique = set(), []
    for v in views:
        if v.name not in seen:
            seen.add(v.name)
            unique.append(v)
    return unique
