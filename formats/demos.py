"""Demo files in the official LIBERO (robomimic-style) HDF5 layout: read, write, re-rendered views.

Layout (one file per task, `<task_name>_demo.hdf5`)::

    data                        attrs: env_name, problem_info (JSON, language_instruction),
                                       macros_image_convention, bddl_file_name, bddl_file_content,
                                       env_args (JSON), num_demos, total
    data/demo_<i>/              attrs: num_samples, model_file (XML), init_state
        actions (T, 7)  states (T, S)  robot_states (T, 9)  rewards (T,)  dones (T,)
        obs/agentview_rgb (T, H, W, 3) uint8   obs/eye_in_hand_rgb (T, H, W, 3) uint8
        obs/gripper_states (T, 2)  obs/joint_states (T, 7)  obs/ee_states (T, 6)
        obs/ee_pos (T, 3)  obs/ee_ori (T, 3)

Images are stored in the file's `macros_image_convention` ("opengl" = upside down, as LIBERO ships
them); `Demo` always holds them upright (`common.conventions.upright`).

Re-rendered views live next to the demo files, one file per (view, task):
`<demo dir>/views/<view name>/<task_name>_demo.hdf5` with `data/demo_<i>/obs/agentview_rgb` only
(the wrist camera does not move with a view).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from common.conventions import HDF5_IMAGE_KEY, IMAGE_CONVENTION, MOVABLE_CAMERA, upright
from common.files import atomic_path

DEMO_SUFFIX = "_demo.hdf5"


@dataclass
class Demo:
    """One trajectory. Images upright, `[T, H, W, 3]` uint8; T = number of steps."""
    actions: np.ndarray
    states: np.ndarray
    agentview: np.ndarray
    wrist: np.ndarray
    ee_states: np.ndarray
    gripper_states: np.ndarray
    joint_states: np.ndarray | None = None
    robot_states: np.ndarray | None = None
    rewards: np.ndarray | None = None
    dones: np.ndarray | None = None
    model_file: str = ""
    init_state: np.ndarray | None = None
    extra_attrs: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def proprio(self) -> np.ndarray:
        """8-D proprio per step: ee_states (pos + axis-angle) ++ gripper_states."""
        return np.concatenate([self.ee_states, self.gripper_states], axis=-1).astype(np.float32)


def demo_path(folder: str | Path, task_name: str) -> Path:
    return Path(folder) / f"{task_name}{DEMO_SUFFIX}"


def trajectory_digest(path: str | Path) -> str:
    """16 hex digits of sha256 over every demo's key, actions and simulator states, in key order: two demo
    files with the same digest hold the same trajectories (frames are left out: they follow from the states)."""
    h = hashlib.sha256()
    with DemoFile(path) as f:
        for key in f.keys:
            d = f.demo(key, images=False)
            h.update(key.encode())
            h.update(np.ascontiguousarray(d.actions, np.float64).tobytes())
            h.update(np.ascontiguousarray(d.states, np.float64).tobytes())
    return h.hexdigest()[:16]


def view_path(demo_file: str | Path, view_name: str) -> Path:
    demo_file = Path(demo_file)
    return demo_file.parent / "views" / view_name / demo_file.name


def view_frames(demo_file: str | Path, view_name: str, key: str) -> np.ndarray:
    """The agentview frames [T, H, W, 3] uint8 (upright) of demo `key` re-rendered at `view_name` (make render)."""
    path = view_path(demo_file, view_name)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no re-rendered view {view_name!r} of {Path(demo_file).name} "
                                f"(make render VIEWS={view_name} writes it)")
    f = _open(path)
    try:
        d = f["data"] if "data" in f else None
        name = f"{key}/obs/{HDF5_IMAGE_KEY[MOVABLE_CAMERA]}"   # the camera make render moves
        if d is None or name not in d:
            raise ValueError(f"{path}: missing key 'data/{name}' (a view file of another demo file?)")
        return upright(d[name][()], _str(d.attrs.get("macros_image_convention", IMAGE_CONVENTION)))
    finally:
        f.close()


def list_demo_files(folder: str | Path) -> list[Path]:
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"demo folder {folder} does not exist")
    files = sorted(folder.glob(f"*{DEMO_SUFFIX}"))
    if not files:
        raise FileNotFoundError(f"demo folder {folder} holds no *{DEMO_SUFFIX} files")
    return files


def _open(path: Path) -> h5py.File:
    if not path.is_file():
        raise FileNotFoundError(f"demo file {path} does not exist")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise ValueError(f"{path}: not a readable HDF5 file (truncated or corrupt?): {e}") from None


class DemoFile:
    """Read access to one `<task>_demo.hdf5` (official or written by this project)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._f = _open(self.path)
        if "data" not in self._f:
            self.close()
            raise ValueError(f"{self.path}: missing key 'data' (not a LIBERO demo file)")
        self._data = self._f["data"]
        attrs = self._data.attrs
        try:
            self.problem_info = json.loads(_str(attrs["problem_info"]))
        except KeyError:
            self.close()
            raise ValueError(f"{self.path}: missing attribute 'data.problem_info'") from None
        self.language = "".join(self.problem_info.get("language_instruction", "")).strip('"')
        self.env_args = json.loads(_str(attrs["env_args"])) if "env_args" in attrs else {}
        self.bddl_file_name = _str(attrs.get("bddl_file_name", ""))
        self.image_convention = _str(attrs.get("macros_image_convention", IMAGE_CONVENTION))
        self.keys = sorted((k for k in self._data.keys() if k.startswith("demo_")), key=lambda k: int(k[5:]))
        if not self.keys:
            self.close()
            raise ValueError(f"{self.path}: 'data' holds no demo_<i> groups")

    @property
    def task_name(self) -> str:
        return self.path.name[: -len(DEMO_SUFFIX)] if self.path.name.endswith(DEMO_SUFFIX) else self.path.stem

    def __len__(self) -> int:
        return len(self.keys)

    def length(self, key: str) -> int:
        return int(self._group(key)["actions"].shape[0])

    def frame_shape(self, key: str, view: str = "agentview") -> tuple[int, ...]:
        """(H, W, 3) of the stored frames of `view` in demo `key` (without reading them)."""
        name = "obs/" + HDF5_IMAGE_KEY[view]
        g = self._group(key)
        if name not in g:
            raise ValueError(f"{self.path}: missing key '{g.name.lstrip('/')}/{name}'")
        return tuple(int(x) for x in g[name].shape[1:])

    def attrs(self, key: str) -> dict:
        """The demo group's HDF5 attributes (e.g. the expert's try, seed and noise)."""
        return dict(self._group(key).attrs)

    def _group(self, key: str | int) -> h5py.Group:
        key = f"demo_{key}" if isinstance(key, (int, np.integer)) else key
        if key not in self._data:
            raise ValueError(f"{self.path}: missing key 'data/{key}'; this file has {self.keys[0]}..{self.keys[-1]}")
        return self._data[key]

    def _read(self, g: h5py.Group, name: str, T: int | None, required: bool = True):
        if name not in g:
            if required:
                raise ValueError(f"{self.path}: missing key '{g.name.lstrip('/')}/{name}'")
            return None
        try:
            arr = g[name][()]
        except OSError as e:
            raise ValueError(f"{self.path}: key '{g.name.lstrip('/')}/{name}' cannot be read (truncated file?): {e}") from None
        if T is not None and arr.shape[0] != T:
            raise ValueError(f"{self.path}: '{g.name.lstrip('/')}/{name}' has {arr.shape[0]} steps, actions have {T}")
        return arr

    def states(self, key: str | int) -> np.ndarray:
        return self._read(self._group(key), "states", None)

    def demo(self, key: str | int, images: bool = True) -> Demo:
        g = self._group(key)
        actions = self._read(g, "actions", None)
        T = actions.shape[0]
        r = lambda name, req=True: self._read(g, name, T, req)  # noqa: E731
        shape0 = np.zeros((T, 0, 0, 3), np.uint8)
        return Demo(
            actions=actions,
            states=r("states"),
            agentview=upright(r("obs/" + HDF5_IMAGE_KEY["agentview"]), self.image_convention) if images else shape0,
            wrist=upright(r("obs/" + HDF5_IMAGE_KEY["wrist"]), self.image_convention) if images else shape0,
            ee_states=r("obs/ee_states"),
            gripper_states=r("obs/gripper_states"),
            joint_states=r("obs/joint_states", False),
            robot_states=r("robot_states", False),
            rewards=r("rewards", False),
            dones=r("dones", False),
            model_file=_str(g.attrs.get("model_file", "")),
            init_state=np.asarray(g.attrs["init_state"]) if "init_state" in g.attrs else None,
        )

    def close(self) -> None:
        f, self._f = getattr(self, "_f", None), None
        if f is not None:
            f.close()

    def __enter__(self) -> "DemoFile":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _str(v) -> str:
    return v.decode("utf-8") if isinstance(v, bytes) else str(v)


class _Aborted(Exception):
    """Handed to the atomic_path block of an aborted AtomicH5: remove the temp file, rename nothing."""


class AtomicH5:
    """An HDF5 file written through `common.files.atomic_path` (under its temp name), renamed into place
    only by `commit()`; `abort()` removes it."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._target = atomic_path(self.path)
        self.tmp = self._target.__enter__()
        try:
            self.f = h5py.File(self.tmp, "w")
        except BaseException as e:
            self._target.__exit__(type(e), e, e.__traceback__)
            raise

    def commit(self) -> Path:
        self.f.flush()
        self.f.close()
        self._target.__exit__(None, None, None)   # the rename
        return self.path

    def abort(self) -> None:
        try:
            self.f.close()
        finally:
            err = _Aborted()
            self._target.__exit__(_Aborted, err, None)

    def __enter__(self) -> "AtomicH5":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


class DemoWriter(AtomicH5):
    """Write demos of one task in the official layout; the file appears only when complete.

        with DemoWriter(path, task, env_args) as w:
            w.add(demo)
    """

    def __init__(self, path: str | Path, task, env_args: dict | None = None, image_size: int | None = None):
        super().__init__(path)
        self.n = 0
        self.total = 0
        data = self.f.create_group("data")
        attrs = task.file_attrs(image_size)   # LIBERO's Task or CALVIN's CalvinTask (sims/suites.py)
        if env_args:
            attrs["env_args"] = json.dumps(env_args)
        data.attrs["env_name"] = attrs.pop("env_name")
        data.attrs["problem_info"] = attrs.pop("problem_info")
        data.attrs["macros_image_convention"] = IMAGE_CONVENTION
        for k, v in attrs.items():
            data.attrs[k] = v

    def add(self, demo: Demo) -> str:
        T = len(demo)
        for name in ("states", "agentview", "wrist", "ee_states", "gripper_states"):
            if len(getattr(demo, name)) != T:
                raise ValueError(f"demo field {name!r} has {len(getattr(demo, name))} steps, actions have {T}")
        key = f"demo_{self.n}"
        g = self.f["data"].create_group(key)
        g.create_dataset("actions", data=np.asarray(demo.actions, np.float64))
        g.create_dataset("states", data=np.asarray(demo.states, np.float64))
        ee = np.asarray(demo.ee_states, np.float64)
        grip = np.asarray(demo.gripper_states, np.float64)
        robot_states = demo.robot_states if demo.robot_states is not None else np.zeros((T, 9))
        g.create_dataset("robot_states", data=np.asarray(robot_states, np.float64))
        rewards = demo.rewards if demo.rewards is not None else np.r_[np.zeros(T - 1), 1.0].astype(np.uint8)
        dones = demo.dones if demo.dones is not None else np.r_[np.zeros(T - 1), 1.0].astype(np.uint8)
        g.create_dataset("rewards", data=rewards)
        g.create_dataset("dones", data=dones)
        o = g.create_group("obs")
        o.create_dataset(HDF5_IMAGE_KEY["agentview"], data=upright(np.asarray(demo.agentview, np.uint8)))
        o.create_dataset(HDF5_IMAGE_KEY["wrist"], data=upright(np.asarray(demo.wrist, np.uint8)))
        o.create_dataset("gripper_states", data=grip)
        o.create_dataset("joint_states", data=np.asarray(demo.joint_states if demo.joint_states is not None
                                                         else np.zeros((T, 7)), np.float64))
        o.create_dataset("ee_states", data=ee)
        o.create_dataset("ee_pos", data=ee[:, :3])
        o.create_dataset("ee_ori", data=ee[:, 3:])
        g.attrs["num_samples"] = T
        g.attrs["model_file"] = demo.model_file
        if demo.init_state is not None:
            g.attrs["init_state"] = np.asarray(demo.init_state, np.float64)
        for k, v in demo.extra_attrs.items():
            g.attrs[k] = v
        self.n += 1
        self.total += T
        return key

    def commit(self) -> Path:
        self.f["data"].attrs["num_demos"] = self.n
        self.f["data"].attrs["total"] = self.total
        return super().commit()
