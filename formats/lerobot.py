"""LeRobot v3.0 datasets without the `lerobot` package: read them (video or images in the table), write
them, convert them to and from the project's LIBERO HDF5 layout, and fetch the official LIBERO files.

The v3.0 layout (huggingface/lerobot, `src/lerobot/datasets/utils.py`; docs/datasets.md has the details)::

    meta/info.json                              codebase_version "v3.0", fps, features {key: dtype, shape},
                                                data_path / video_path templates, totals
    meta/stats.json                             per feature min / max / mean / std / count (/ quantiles)
    meta/tasks.parquet                          pandas index `task` (the instruction), column task_index
    meta/episodes/chunk-XXX/file-XXX.parquet    one row per episode: episode_index, tasks, length,
                                                dataset_from_index / dataset_to_index, data/chunk_index,
                                                data/file_index, videos/<key>/{chunk_index, file_index,
                                                from_timestamp, to_timestamp}, stats/...
    data/chunk-XXX/file-XXX.parquet             one row per frame, many episodes per file: observation.state,
                                                action, timestamp, frame_index, episode_index, index,
                                                task_index, and image columns ({bytes, path} PNG) when the
                                                images are stored in the table
    videos/<key>/chunk-XXX/file-XXX.mp4         many episodes per file, one after the other (AV1 by default);
                                                an episode's frame at `timestamp` t is the file's frame at
                                                from_timestamp + t

LeRobot's LIBERO conversions (`lerobot/libero`: AV1 video; `HuggingFaceVLA/libero`: PNG in the table) name
the cameras `observation.images.image` (agentview) and `observation.images.image2` (wrist), 256 x 256,
hold the 8-D `observation.state` (eef position, axis-angle, gripper qpos: our proprio) and the 7-D
`action`, and store LIBERO's raw renders rotated 180 degrees (`common.conventions.rot180`).

Imported demo files carry `data.attrs["source"] = "lerobot:<dataset>"`. LeRobot datasets hold no
simulator states: the `states` dataset of an imported demo is NaN (the width of the task's MuJoCo state,
so readers that check it work unchanged) and `make render` refuses such files (`no_states_reason`);
`joint_states` is zeros unless the dataset has a 7-D joint feature, `robot_states` is rebuilt from the
8-D state (gripper qpos, eef position, eef quaternion from the axis-angle).

pyarrow and PyAV (`av`) are imported where they are used: importing this module stays cheap.
"""
from __future__ import annotations

import difflib
import json
import os
import queue
import re
import shutil
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Protocol

import h5py
import numpy as np

from common.conventions import ACTION_DIM, PROPRIO_DIM, upright
from common.files import atomic_path
from formats.demos import Demo, DemoFile, DemoWriter, demo_path, view_path

SUPPORTED_VERSIONS = ("v3.0",)
CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = EPISODES_DIR + "/" + CHUNK_FILE + ".parquet"
CHUNKS_SIZE = 1000          # files per chunk folder (LeRobot's DEFAULT_CHUNK_SIZE)
DATA_FILE_MB = 100          # LeRobot's defaults: a new data / video file past this size
VIDEO_FILE_MB = 200

CAMERA_KEY = "observation.images.image"     # agentview in LeRobot's LIBERO conversions
WRIST_KEY = "observation.images.image2"     # wrist camera
STATE_KEY = "observation.state"
ACTION_KEY = "action"
STATE_NAMES = ["eef_x", "eef_y", "eef_z", "eef_axis_angle_x", "eef_axis_angle_y", "eef_axis_angle_z",
               "gripper_qpos_left", "gripper_qpos_right"]
ACTION_NAMES = ["dx", "dy", "dz", "d_axis_angle_x", "d_axis_angle_y", "d_axis_angle_z", "gripper"]
SOURCE_ATTR = "source"
SOURCE_PREFIX = "lerobot:"
MAIN_SUITES = ("spatial", "object", "goal", "long")   # what LeRobot's LIBERO conversions hold
IMAGE_DTYPES = ("video", "image")

# Video encodings of `make export` (PyAV): name -> (encoder, codec name in info.json, options). GOP 2
# as LeRobot's encoder (cheap random access); preset 12 is SVT-AV1's fastest.
ENCODINGS = {
    "av1": ("libsvtav1", "av1", {"g": "2", "crf": "30", "preset": "12"}),
    "h264": ("libx264", "h264", {"g": "2", "crf": "23", "preset": "veryfast"}),
    "png": (None, "png", {}),     # images in the parquet table ({bytes, path}), lossless
}
LIBERO_HF_REPO = "yifengzhu-hf/LIBERO-datasets"   # LIBERO's download_utils.HF_REPO_ID


def _pq():
    import pyarrow as pa
    import pyarrow.parquet as pq
    return pa, pq


def _av():
    os.environ.setdefault("SVT_LOG", "1")   # SVT-AV1 prints its banner at info level; errors only
    import av
    return av


# ---- the source: a folder or a Hub dataset ------------------------------------------------------------
HUB_ID = re.compile(r"[A-Za-z0-9][\w.-]*/[\w.-]+")


def is_hub_id(src: str) -> bool:
    return bool(HUB_ID.fullmatch(str(src))) and not Path(src).expanduser().exists()


def hub_snapshot(repo_id: str, patterns: list[str], what: str) -> Path:
    """`snapshot_download` of a Hub dataset (the files matching `patterns`) into huggingface_hub's cache;
    resumable. Offline or unreachable: a one-line error with the manual step."""
    from huggingface_hub import snapshot_download
    try:
        return Path(snapshot_download(repo_id=repo_id, repo_type="dataset", allow_patterns=patterns))
    except Exception as e:  # noqa: BLE001 - every hub failure ends the same way
        if isinstance(e, (KeyboardInterrupt, MemoryError)):
            raise
        reason = str(e).strip().splitlines()[0][:160] if str(e).strip() else type(e).__name__
        raise ValueError(f"cannot download {what} of Hub dataset {repo_id!r} ({type(e).__name__}: {reason}); "
                         f"download it where the Hub is reachable (`hf download {repo_id} --repo-type dataset "
                         f"--local-dir DIR`) and pass SRC=DIR") from None


# ---- reading ---------------------------------------------------------------------------------------
@dataclass
class Episode:
    """One episode of a LeRobot dataset, as meta/episodes describes it."""
    index: int
    length: int
    task: str | None
    data_file: Path
    videos: dict[str, tuple[Path, float, float]] = field(default_factory=dict)  # key -> (mp4, from_ts, to_ts)


def _col_numpy(arr) -> np.ndarray:
    """A pyarrow (chunked) array -> numpy; list / fixed-size-list columns -> [N, D]."""
    import pyarrow as pa
    if isinstance(arr, pa.ChunkedArray):
        arr = arr.combine_chunks()
    if pa.types.is_list(arr.type) or pa.types.is_fixed_size_list(arr.type) or pa.types.is_large_list(arr.type):
        n = len(arr)
        values = arr.flatten().to_numpy(zero_copy_only=False)
        return values.reshape(n, -1) if n else values.reshape(0, 0)
    return arr.to_numpy(zero_copy_only=False)


class LeRobotDataset:
    """Read access to a LeRobot v3.0 dataset folder (meta, episodes, data tables, videos).

    Episode metadata without a `tasks` column (HuggingFaceVLA/libero) names each episode's task only
    through the `task_index` of its rows in the data files: `tasks_from_data` False leaves those tasks
    None (`task_data_files` lists the data files that hold them) for a folder whose data files are not
    there yet (a Hub dataset of which only `meta/` is fetched)."""

    def __init__(self, root: str | Path, tasks_from_data: bool = True):
        self.root = Path(root).expanduser()
        if not self.root.is_dir():
            raise FileNotFoundError(f"LeRobot dataset folder {self.root} does not exist")
        info_file = self.root / INFO_PATH
        if not info_file.is_file():
            raise FileNotFoundError(f"{self.root}: missing {INFO_PATH} (not a LeRobot dataset folder)")
        try:
            self.info = json.loads(info_file.read_text())
        except ValueError as e:
            raise ValueError(f"{info_file}: not valid JSON ({e})") from None
        version = self.info.get("codebase_version")
        if version not in SUPPORTED_VERSIONS:
            hint = " (convert it with lerobot's `convert_dataset_v21_to_v30` first)" if str(version).startswith("v2") else ""
            raise ValueError(f"{info_file}: codebase_version {version!r} is not supported; valid: "
                             f"{', '.join(SUPPORTED_VERSIONS)}{hint}")
        try:
            self.fps = float(self.info["fps"])
            self.features: dict = dict(self.info["features"])
        except KeyError as e:
            raise ValueError(f"{info_file}: missing key {e.args[0]!r}") from None
        self.data_path = self.info.get("data_path") or DATA_PATH
        self.video_path = self.info.get("video_path") or VIDEO_PATH
        self.tasks = self._load_tasks()
        self.episodes = self._load_episodes(tasks_from_data)

    # -- metadata
    @property
    def image_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f.get("dtype") in IMAGE_DTYPES]

    def dtype(self, key: str) -> str:
        return self.features[key]["dtype"]

    def _load_tasks(self) -> dict[int, str]:
        path = self.root / TASKS_PATH
        if not path.is_file():
            return {}
        _, pq = _pq()
        t = pq.read_table(path)
        names = t.column_names
        import pyarrow as pa
        is_text = lambda n: pa.types.is_string(t.schema.field(n).type) or pa.types.is_large_string(t.schema.field(n).type)  # noqa: E731
        text = "task" if "task" in names else next((n for n in names if n != "task_index" and is_text(n)), None)
        if text is None or "task_index" not in names:
            raise ValueError(f"{path}: expected a 'task' (index) and a 'task_index' column, found {names}")
        return {int(i): str(s) for i, s in zip(t.column("task_index").to_pylist(), t.column(text).to_pylist())}

    def task_data_files(self) -> list[str]:
        """Data files (relative to the root) that the tasks of episodes still without one are read from."""
        return sorted({e.data_file.relative_to(self.root).as_posix() for e in self.episodes if e.task is None})

    def _load_episodes(self, tasks_from_data: bool = True) -> list[Episode]:
        _, pq = _pq()
        files = sorted((self.root / EPISODES_DIR).glob("chunk-*/file-*.parquet"))
        if not files:
            raise FileNotFoundError(f"{self.root}: no {EPISODES_DIR}/chunk-*/file-*.parquet (v3.0 episode metadata)")
        video_keys = [k for k in self.image_keys if self.dtype(k) == "video"]
        rows: list[dict] = []
        for f in files:
            cols = [c for c in pq.read_schema(f).names if not c.startswith("stats/")]
            rows += pq.read_table(f, columns=cols).to_pylist()
        episodes = []
        for r in rows:
            try:
                tasks = r.get("tasks")
                ep = Episode(index=int(r["episode_index"]), length=int(r["length"]),
                             task=str(tasks[0]) if tasks else None,
                             data_file=self.root / self.data_path.format(chunk_index=int(r["data/chunk_index"]),
                                                                         file_index=int(r["data/file_index"])))
                for k in video_keys:
                    if f"videos/{k}/chunk_index" in r:
                        p = self.root / self.video_path.format(video_key=k, chunk_index=int(r[f"videos/{k}/chunk_index"]),
                                                               file_index=int(r[f"videos/{k}/file_index"]))
                        ep.videos[k] = (p, float(r[f"videos/{k}/from_timestamp"]), float(r[f"videos/{k}/to_timestamp"]))
            except KeyError as e:
                raise ValueError(f"{self.root / EPISODES_DIR}: episode row without column {e.args[0]!r}") from None
            episodes.append(ep)
        episodes.sort(key=lambda e: e.index)
        if tasks_from_data and any(e.task is None for e in episodes):
            self._tasks_from_data(episodes)
        return episodes

    def _tasks_from_data(self, episodes: list[Episode]) -> None:
        """Episodes metadata without a `tasks` column: each episode's task from its first row's task_index."""
        _, pq = _pq()
        for f in sorted({e.data_file for e in episodes if e.task is None}):
            if not f.is_file():
                raise FileNotFoundError(f"{self.root}: data file {f.relative_to(self.root)} is missing")
            t = pq.read_table(f, columns=["episode_index", "task_index"])
            first = {}
            for e, ti in zip(t.column("episode_index").to_pylist(), t.column("task_index").to_pylist()):
                first.setdefault(int(e), int(ti))
            for e in episodes:
                if e.task is None and e.data_file == f:
                    if e.index not in first:
                        raise ValueError(f"{f}: no rows of episode {e.index} (its task_index names its task: the "
                                         f"episodes in {EPISODES_DIR} have no 'tasks' column)")
                    e.task = self.tasks.get(first[e.index])
                    if e.task is None:
                        raise ValueError(f"{self.root}: task_index {first[e.index]} of episode {e.index} is not in {TASKS_PATH}")

    # -- checks before anything is written
    def check_feature(self, key: str, kind: str, dims: int | None = None) -> None:
        if key not in self.features:
            valid = self.image_keys if kind == "camera" else [k for k in self.features if k not in self.image_keys]
            raise ValueError(f"{self.root}: {kind} key {key!r} is not in {INFO_PATH} features; "
                             f"{'camera' if kind == 'camera' else 'other'} keys: {', '.join(valid) or 'none'}")
        f = self.features[key]
        if kind == "camera" and f.get("dtype") not in IMAGE_DTYPES:
            raise ValueError(f"{self.root}: feature {key!r} has dtype {f.get('dtype')!r}, not video or image")
        if dims is not None and list(f.get("shape", [])) != [dims]:
            raise ValueError(f"{self.root}: feature {key!r} has shape {f.get('shape')}, expected [{dims}]")

    def check_files(self, episodes: list[Episode], cameras: list[str]) -> None:
        """Every data and video file exists and every video is long enough for its episodes' timestamps."""
        for f in sorted({e.data_file for e in episodes}):
            if not f.is_file():
                raise FileNotFoundError(f"{self.root}: data file {f.relative_to(self.root)} is missing")
        need: dict[Path, tuple[float, int]] = {}
        for e in episodes:
            for k in cameras:
                if self.dtype(k) != "video":
                    continue
                if k not in e.videos:
                    raise ValueError(f"{self.root}: episode {e.index} has no videos/{k}/... columns in {EPISODES_DIR}")
                p, t0, t1 = e.videos[k]
                end = max(t1, t0 + e.length / self.fps)
                if end > need.get(p, (0.0, -1))[0]:
                    need[p] = (end, e.index)
        for p, (end, ep) in sorted(need.items()):
            if not p.is_file():
                raise FileNotFoundError(f"{self.root}: video file {p.relative_to(self.root)} is missing")
            n = video_frame_count(p)
            if n < round(end * self.fps) - 0.01:
                raise ValueError(f"{p}: the video holds {n} frames ({n / self.fps:.3f} s at {self.fps:g} fps), but "
                                 f"episode {ep} needs frames up to {end:.3f} s (its to_timestamp): video shorter "
                                 f"than its episodes")


def video_frame_count(path: Path) -> int:
    """Frames in an mp4's video stream, from the container's index (no decoding)."""
    av = _av()
    try:
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            if s.frames:
                return int(s.frames)
            dur = s.duration * s.time_base if s.duration else (c.duration or 0) / 1e6
            return int(round(float(dur) * float(s.average_rate or 0)))
    except (av.FFmpegError, IndexError) as e:
        raise ValueError(f"{path}: not a readable video ({e})") from None


class VideoCursor:
    """Sequential decoder over concatenated-episode mp4 files: reading the next episode continues where
    the last one stopped; a jump backwards or far ahead seeks to the keyframe before it."""

    SEEK_AHEAD = 48   # frames: decode forward through a gap up to this long, seek past longer ones

    def __init__(self, fps: float):
        self.fps = fps
        self.path: Path | None = None
        self.container = None
        self.next = 0
        self.decode_s = 0.0

    def _open(self, path: Path) -> None:
        av = _av()
        self.close()
        try:
            self.container = av.open(str(path))
            self.stream = self.container.streams.video[0]
        except (av.FFmpegError, IndexError) as e:
            raise ValueError(f"{path}: not a readable video ({e})") from None
        self.stream.thread_type = "AUTO"
        self.path = path
        self._frames = self.container.decode(self.stream)
        self.next = 0

    def _seek(self, first: int) -> None:
        self.container.seek(int(first / self.fps / self.stream.time_base), stream=self.stream, backward=True, any_frame=False)
        self._frames = self.container.decode(self.stream)
        self.next = first

    def read(self, path: Path, first: int, count: int) -> list[np.ndarray]:
        """Frames number first .. first+count-1 (at `fps`) of `path` as RGB uint8 arrays."""
        t0 = time.perf_counter()
        if path != self.path:
            self._open(path)
        if first < self.next or first - self.next > self.SEEK_AHEAD:
            self._seek(first)
        out: list[np.ndarray] = []
        while len(out) < count:
            try:
                frame = next(self._frames, None)
            except Exception as e:  # noqa: BLE001 - a corrupt stream
                raise ValueError(f"{path}: cannot decode frame {first + len(out)}: {e}") from None
            if frame is None:
                end = self.next
                raise ValueError(f"{path}: the video ends at frame {end} ({end / self.fps:.3f} s); the episode needs "
                                 f"frames {first}..{first + count - 1} (up to {(first + count) / self.fps:.3f} s)")
            idx = round(float(frame.time) * self.fps) if frame.pts is not None else self.next
            self.next = idx + 1
            want = first + len(out)
            if idx < want:
                continue
            if idx > want:
                raise ValueError(f"{path}: no frame at {want / self.fps:.3f} s (frame {want}); next frame is at "
                                 f"{idx / self.fps:.3f} s")
            out.append(frame.to_ndarray(format="rgb24"))
        self.decode_s += time.perf_counter() - t0
        return out

    def close(self) -> None:
        if self.container is not None:
            self.container.close()
        self.container, self.path = None, None


def decode_image(buf: bytes | None, where: str) -> np.ndarray:
    """PNG/JPEG bytes -> RGB uint8 [H, W, 3]."""
    import cv2
    img = None if buf is None else cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{where}: image bytes cannot be decoded")
    return img[..., ::-1]


class TableCache:
    """The needed columns of the data files, one file in memory at a time (shared by threads)."""

    def __init__(self, ds: LeRobotDataset, numeric: list[str], images: list[str]):
        self.ds, self.numeric, self.images = ds, numeric, images
        self.lock = threading.Lock()
        self.files: dict[Path, dict] = {}
        self.read_s = 0.0

    def _load(self, path: Path) -> dict:
        _, pq = _pq()
        t0 = time.perf_counter()
        cols = ["episode_index", "frame_index"] + self.numeric + self.images
        have = pq.read_schema(path).names
        missing = [c for c in cols if c not in have]
        if missing:
            raise ValueError(f"{path}: missing column(s) {', '.join(missing)} (has {', '.join(have)})")
        t = pq.read_table(path, columns=cols)
        out = {"episode_index": _col_numpy(t.column("episode_index")).astype(np.int64),
               "frame_index": _col_numpy(t.column("frame_index")).astype(np.int64)}
        for c in self.numeric:
            out[c] = _col_numpy(t.column(c))
        for c in self.images:
            col = t.column(c).combine_chunks()
            out[c] = (col.field("bytes"), col.field("path"))
        self.read_s += time.perf_counter() - t0
        return out

    def rows(self, ep: Episode) -> tuple[dict, np.ndarray]:
        """(the file's columns, the row indices of `ep` in frame order)."""
        with self.lock:
            if ep.data_file not in self.files:
                if len(self.files) >= 2:
                    self.files.pop(next(iter(self.files)))
                self.files[ep.data_file] = self._load(ep.data_file)
            cols = self.files[ep.data_file]
        rows = np.nonzero(cols["episode_index"] == ep.index)[0]
        if len(rows) != ep.length:
            raise ValueError(f"{ep.data_file}: episode {ep.index} has {len(rows)} rows, {EPISODES_DIR} says "
                             f"length {ep.length}")
        rows = rows[np.argsort(cols["frame_index"][rows], kind="stable")]
        return cols, rows

    def numeric_rows(self, ep: Episode) -> dict[str, np.ndarray]:
        cols, rows = self.rows(ep)
        return {c: cols[c][rows] for c in self.numeric}

    def image_bytes(self, ep: Episode, key: str) -> list[bytes | None]:
        import pyarrow as pa
        cols, rows = self.rows(ep)
        data, paths = cols[key]
        take = pa.array(rows)
        out = data.take(take).to_pylist()
        if any(b is None for b in out):   # a path instead of bytes (relative to the dataset root)
            for i, p in enumerate(paths.take(take).to_pylist()):
                if out[i] is None and p and (self.ds.root / p).is_file():
                    out[i] = (self.ds.root / p).read_bytes()
        return out


# ---- LIBERO tasks by instruction ----------------------------------------------------------------------
def normalize_instruction(text: str) -> str:
    return " ".join(str(text).strip().strip('"').strip().rstrip(".").lower().split())


class TaskCatalogue(Protocol):
    """Where an import finds the simulator's tasks: `sims.suites` is one (the module itself). Passed in, so
    that this format layer imports nothing of the simulators above it."""

    def get_suite(self, name: str): ...
    def list_tasks(self, suite: str) -> list: ...
    def parse_tasks(self, suite: str, spec: str) -> list: ...


def match_tasks(instructions: list[str], suite: str | None, catalogue: TaskCatalogue) -> dict[str, "object"]:
    """instruction -> LIBERO Task (from `catalogue`, e.g. sims.suites). `suite` None: the suites LeRobot's
    LIBERO conversions hold (spatial, object, goal, long), then 90. An instruction of no LIBERO task is an
    error listing close matches; one matching several tasks of the chosen suites is an error too."""
    order = list(MAIN_SUITES) + ["90"]
    chosen = [catalogue.get_suite(suite).name] if suite else order
    every: dict[str, list] = {}
    for s in order:
        for t in catalogue.list_tasks(s):
            every.setdefault(normalize_instruction(t.language), []).append(t)
    index = {k: [t for t in v if t.suite in chosen] for k, v in every.items()}
    index = {k: v for k, v in index.items() if v}
    out = {}
    for text in instructions:
        key = normalize_instruction(text)
        cands = index.get(key, [])
        if cands:   # the first suite (in MAIN_SUITES, then 90) that has the instruction
            cands = [c for c in cands if c.suite == cands[0].suite]
        if len(cands) == 1:
            out[text] = cands[0]
            continue
        if len(cands) > 1:
            names = ", ".join(f"{c.suite}/{c.name}" for c in cands)
            raise ValueError(f"task {text!r} matches several LIBERO tasks ({names}); the dataset does not say which")
        if suite and key in every:   # a task of another suite: not this import's
            out[text] = None
            continue
        close = difflib.get_close_matches(key, list(index), n=3, cutoff=0.6)
        where = f"suite {suite!r}" if suite else "the LIBERO suites"
        hint = "; close matches: " + "; ".join(repr(c) for c in close) if close else ""
        raise ValueError(f"task {text!r} is not a LIBERO task of {where}{hint}")
    return out


def state_width(task) -> int:
    """Length of the task's flat MuJoCo state (1 + nq + nv), from its fixed init states (no simulator)."""
    return int(np.asarray(task.init_states()).shape[-1])


def axis_angle_to_quat_xyzw(aa: np.ndarray) -> np.ndarray:
    """Inverse of common.conventions.quat_xyzw_to_axis_angle (angles in [0, 2 pi], no sign flip)."""
    aa = np.asarray(aa, np.float64)
    angle = np.linalg.norm(aa, axis=-1)
    safe = angle > 1e-12
    scale = np.where(safe, np.sin(angle / 2) / np.where(safe, angle, 1.0), 0.5)
    return np.concatenate([aa * scale[..., None], np.cos(angle / 2)[..., None]], axis=-1)


# ---- import: a LeRobot dataset -> LIBERO demo files ------------------------------------------------------
@dataclass
class ImportOptions:
    camera: str = CAMERA_KEY
    wrist: str = WRIST_KEY
    state_key: str = STATE_KEY
    action_key: str = ACTION_KEY
    image_size: int = 128
    rotate: int = 180          # the dataset's images are LIBERO's raw renders rotated by this (0 or 180)
    workers: int = 2           # image-decoding threads (PNG); video: one decoding thread per camera
    overwrite: bool = False


@dataclass
class ImportPlan:
    dataset: LeRobotDataset
    source: str                                    # what data.attrs["source"] records after "lerobot:"
    episodes: list[Episode]                        # to import, in dataset order
    task_of: dict[int, object]                     # episode index -> LIBERO Task
    out_files: dict[str, Path]                     # task name -> demo file to write
    skipped_complete: list[Path] = field(default_factory=list)
    other_suites: int = 0                          # episodes of tasks outside the requested suite
    joint_key: str | None = None


@dataclass
class ImportResult:
    files: list[Path]
    episodes: int
    frames: int
    wall_s: float
    decode_s: float        # summed over the decoding threads (video decode or image decode)
    convert_s: float       # rotation + resize, summed over the decoding threads
    table_s: float         # parquet reads
    write_s: float         # HDF5 writes (main thread)


def file_source(path: Path) -> str | None:
    try:
        with h5py.File(path, "r") as f:
            v = f["data"].attrs.get(SOURCE_ATTR) if "data" in f else None
    except OSError:
        return None
    return None if v is None else (v.decode() if isinstance(v, bytes) else str(v))


def plan_import(ds: LeRobotDataset, source: str, out_dir: Callable[[str], Path], suite: str | None = None,
                tasks_spec: str | None = None, opts: ImportOptions | None = None, check_files: bool = True, *,
                catalogue: TaskCatalogue) -> ImportPlan:
    """Which episodes go to which LIBERO demo file; every check that needs no decoding (keys, shapes,
    tasks, files, video lengths, existing outputs) runs here, before anything is written.
    `check_files` False: metadata only (a Hub dataset whose data files are not fetched yet). `catalogue`:
    the tasks to match the dataset's instructions against (`sims.suites`)."""
    opts = opts or ImportOptions()
    if opts.rotate not in (0, 180):
        raise ValueError(f"--rotate {opts.rotate}: valid: 0, 180")
    cams = [opts.camera, opts.wrist]
    for k in cams:
        ds.check_feature(k, "camera")
    ds.check_feature(opts.state_key, "state", PROPRIO_DIM)
    ds.check_feature(opts.action_key, "action", ACTION_DIM)
    if tasks_spec not in (None, "", "all") and not suite:
        raise ValueError("TASKS= needs SUITE= (task indices and names are per suite)")
    wanted = None if tasks_spec in (None, "", "all") else {t.name for t in catalogue.parse_tasks(suite, tasks_spec)}
    if any(e.task is None for e in ds.episodes):
        raise ValueError(f"{ds.root}: the tasks of {sum(e.task is None for e in ds.episodes)} episode(s) are not read "
                         f"yet (no 'tasks' column in {EPISODES_DIR}; they are in {', '.join(ds.task_data_files()[:3])})")
    texts = sorted({e.task for e in ds.episodes})
    tasks = match_tasks(texts, suite, catalogue)
    chosen, task_of, other = [], {}, 0
    for e in ds.episodes:
        t = tasks[e.task]
        if t is None:
            other += 1
            continue
        if wanted is not None and t.name not in wanted:
            continue
        chosen.append(e)
        task_of[e.index] = t
    if not chosen:
        what = f"suite {suite!r}" + (f", tasks {tasks_spec}" if wanted is not None else "") if suite else "LIBERO"
        raise ValueError(f"{ds.root}: no episodes of {what} (the dataset's tasks: "
                         + "; ".join(repr(x) for x in texts[:4]) + (" ..." if len(texts) > 4 else "") + ")")
    joint = next((k for k, f in ds.features.items() if "joint" in k.lower() and list(f.get("shape", [])) == [7]
                  and f.get("dtype") in ("float32", "float64")), None)
    out_files: dict[str, Path] = {}
    counts: dict[str, int] = {}
    for e in chosen:
        t = task_of[e.index]
        out_files[t.name] = demo_path(out_dir(t.suite), t.name)
        counts[t.name] = counts.get(t.name, 0) + 1
    plan = ImportPlan(ds, source, chosen, task_of, out_files, other_suites=other, joint_key=joint)
    tag = SOURCE_PREFIX + source
    for name, path in list(out_files.items()):
        if not path.exists() or opts.overwrite:
            continue
        have = file_source(path)
        n = None
        if have == tag:
            try:
                with DemoFile(path) as df:
                    n = len(df)
            except ValueError:
                n = None
        if have == tag and n == counts[name]:
            plan.skipped_complete.append(path)
            plan.episodes = [e for e in plan.episodes if task_of[e.index].name != name]
            del out_files[name]
            continue
        why = f"imported from {have[len(SOURCE_PREFIX):]}" if have and have.startswith(SOURCE_PREFIX) else "not imported from this dataset"
        raise ValueError(f"{path} exists ({why}); delete it, pass --overwrite 1, or write elsewhere with DATA=")
    if check_files:
        ds.check_files(plan.episodes, cams)
    return plan


def _to_upright(frames: list[np.ndarray], rotate: int) -> np.ndarray:
    """LeRobot frames -> upright frames (the project's convention): raw = rot180(frame) (or the frame
    itself with rotate 0), then the one OpenGL flip."""
    import cv2
    out = np.empty((len(frames), *frames[0].shape), np.uint8)
    for i, f in enumerate(frames):   # upright(rot180(f)) is one horizontal flip (cv2.flip: SIMD, no temp)
        cv2.flip(np.ascontiguousarray(f), 1 if rotate == 180 else 0, dst=out[i])
    return out


def to_lerobot(frames: np.ndarray) -> np.ndarray:
    """Upright frames -> the orientation of LeRobot's LIBERO datasets: rot180(upright(x)) (raw rotated
    180 degrees), which is one horizontal flip."""
    import cv2
    out = np.empty_like(frames)
    for i, f in enumerate(frames):
        cv2.flip(np.ascontiguousarray(f), 1, dst=out[i])
    return out


class _CameraReader(threading.Thread):
    """Decodes one camera's frames of every planned episode, in order, into a bounded queue."""

    def __init__(self, plan: ImportPlan, key: str, tables: TableCache, pool: ThreadPoolExecutor,
                 resize: Callable, opts: ImportOptions, stop: threading.Event):
        super().__init__(daemon=True)
        self.plan, self.key, self.tables, self.pool, self.resize, self.opts, self.stop = plan, key, tables, pool, resize, opts, stop
        self.out: queue.Queue = queue.Queue(maxsize=3)
        self.decode_s = self.convert_s = 0.0
        self.video = plan.dataset.dtype(key) == "video"

    def _put(self, item) -> None:
        while not self.stop.is_set():
            try:
                self.out.put(item, timeout=0.2)
                return
            except queue.Full:
                continue

    def run(self) -> None:
        cursor = VideoCursor(self.plan.dataset.fps) if self.video else None
        fps = self.plan.dataset.fps
        try:
            for ep in self.plan.episodes:
                if self.stop.is_set():
                    return
                t0 = time.perf_counter()
                if cursor is not None:
                    p, t_from, _ = ep.videos[self.key]
                    frames = cursor.read(p, int(round(t_from * fps)), ep.length)
                else:
                    where = f"{ep.data_file}: episode {ep.index} {self.key}"
                    blobs = self.tables.image_bytes(ep, self.key)
                    frames = list(self.pool.map(lambda i: decode_image(blobs[i], f"{where} frame {i}"), range(len(blobs))))
                t1 = time.perf_counter()
                self.decode_s += t1 - t0
                imgs = self.resize(_to_upright(frames, self.opts.rotate), self.opts.image_size)
                self.convert_s += time.perf_counter() - t1
                self._put((ep.index, imgs))
        except BaseException as e:  # noqa: BLE001 - handed to the main thread
            self._put(e)
        finally:
            if cursor is not None:
                cursor.close()

    def get(self):
        item = self.out.get()
        if isinstance(item, BaseException):
            raise item
        return item


def import_dataset(plan: ImportPlan, resize: Callable[[np.ndarray, int], np.ndarray],
                   opts: ImportOptions | None = None, progress: bool = True) -> ImportResult:
    """Write the plan's demo files (one per LIBERO task, demos in episode order), all or nothing: each
    file is written under a temp name and closed there when its last episode is in; only when every
    episode of the run is in are they all renamed into place. On any error every file of this run
    (finished or not) is removed, so a failed import leaves no new file behind.
    `resize(images [N, H, W, 3], size)` is the shared resize (policy.preprocess.resize_frames)."""
    from tqdm import tqdm
    opts = opts or ImportOptions()
    ds = plan.dataset
    t_start = time.perf_counter()
    cams = [opts.camera, opts.wrist]
    numeric = [opts.state_key, opts.action_key] + ([plan.joint_key] if plan.joint_key else [])
    numeric += [k for k in ("next.reward", "next.done") if k in ds.features]
    tables = TableCache(ds, numeric, [k for k in cams if ds.dtype(k) == "image"])
    remaining: dict[str, int] = {}
    for e in plan.episodes:
        name = plan.task_of[e.index].name
        remaining[name] = remaining.get(name, 0) + 1
    writers: dict[str, DemoWriter] = {}
    widths: dict[str, int] = {}
    staged: list[tuple[Path, Path]] = []   # (complete file under its temp name, final path)
    done: list[Path] = []
    stop = threading.Event()
    pool = ThreadPoolExecutor(max(1, opts.workers))
    readers = [_CameraReader(plan, k, tables, pool, resize, opts, stop) for k in cams]
    total = sum(e.length for e in plan.episodes)
    bar = tqdm(total=total, unit="frame", desc="import", disable=not progress, dynamic_ncols=True)
    write_s = 0.0
    for r in readers:
        r.start()
    try:
        for n, ep in enumerate(plan.episodes):
            cols = tables.numeric_rows(ep)
            frames = {}
            for r in readers:
                idx, imgs = r.get()
                if idx != ep.index:
                    raise RuntimeError(f"import: camera {r.key} delivered episode {idx}, expected {ep.index}")
                frames[r.key] = imgs
            t0 = time.perf_counter()
            task = plan.task_of[ep.index]
            w = writers.get(task.name)
            if w is None:   # writes <dir>/.<stage name>.<pid>.tmp.hdf5, "committed" to the stage name below
                final = plan.out_files[task.name]
                w = writers[task.name] = DemoWriter(_stage_name(final), task, image_size=opts.image_size)
                w.final = final
                w.f["data"].attrs[SOURCE_ATTR] = SOURCE_PREFIX + plan.source
                w.f["data"].attrs["lerobot_fps"] = ds.fps
                w.f["data"].attrs["lerobot_cameras"] = json.dumps({"agentview": opts.camera, "wrist": opts.wrist})
                w.f["data"].attrs["placeholder_keys"] = json.dumps(
                    ["states"] + ([] if plan.joint_key else ["obs/joint_states"]))
                widths[task.name] = state_width(task)
            w.add(_demo(ep, cols, frames, opts, plan.joint_key, widths[task.name]))
            remaining[task.name] -= 1
            if remaining[task.name] == 0:
                w = writers.pop(task.name)
                staged.append((w.commit(), w.final))
            write_s += time.perf_counter() - t0
            bar.update(ep.length)
            bar.set_postfix_str(f"episodes {n + 1}/{len(plan.episodes)}, files {len(staged)}")
        if writers:
            raise RuntimeError(f"import: {', '.join(writers)} still open after the last episode")
        for tmp, final in staged:   # every file is complete: now they appear, together
            os.replace(tmp, final)
            done.append(final)
    except BaseException:
        for w in writers.values():
            w.abort()
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
        raise
    finally:
        stop.set()
        for r in readers:
            r.join(timeout=10)
        pool.shutdown(wait=True)
        bar.close()
    return ImportResult(done, len(plan.episodes), total, time.perf_counter() - t_start,
                        sum(r.decode_s for r in readers), sum(r.convert_s for r in readers), tables.read_s, write_s)


def _stage_name(path: Path) -> Path:
    """Where a finished demo file waits (hidden, same folder) until every file of the import is done."""
    return path.with_name(f".{path.name}.{os.getpid()}.staged{path.suffix}")


def _demo(ep: Episode, cols: dict, frames: dict, opts: ImportOptions, joint_key: str | None, width: int) -> Demo:
    T = ep.length
    state = np.asarray(cols[opts.state_key], np.float64).reshape(T, PROPRIO_DIM)
    action = np.asarray(cols[opts.action_key], np.float64).reshape(T, ACTION_DIM)
    where = f"{ep.data_file}: episode {ep.index}"
    if not np.isfinite(action).all():
        raise ValueError(f"{where}: {opts.action_key} contains NaN or inf")
    robot = np.concatenate([state[:, 6:8], state[:, :3], axis_angle_to_quat_xyzw(state[:, 3:6])], axis=-1)
    rewards = dones = None
    if "next.reward" in cols:
        rewards = np.asarray(cols["next.reward"]).reshape(T)
    if "next.done" in cols:
        dones = np.asarray(cols["next.done"]).reshape(T).astype(np.uint8)
    return Demo(actions=action, states=np.full((T, width), np.nan), agentview=frames[opts.camera],
                wrist=frames[opts.wrist], ee_states=state[:, :6], gripper_states=state[:, 6:8],
                joint_states=np.asarray(cols[joint_key], np.float64).reshape(T, 7) if joint_key else None,
                robot_states=robot, rewards=rewards, dones=dones,
                extra_attrs={"lerobot_episode_index": ep.index})


def no_states_reason(path: str | Path) -> str | None:
    """Why a demo file cannot be re-rendered (no simulator states), or None when it can."""
    try:
        with h5py.File(path, "r") as f:
            data = f["data"]
            src = data.attrs.get(SOURCE_ATTR)
            src = src.decode() if isinstance(src, bytes) else src
            if src and str(src).startswith(SOURCE_PREFIX):
                return (f"imported from the LeRobot dataset {str(src)[len(SOURCE_PREFIX):]}, which holds no "
                        f"simulator states (its 'states' are NaN placeholders)")
            keys = [k for k in data.keys() if k.startswith("demo_")]
            if keys and "states" not in data[keys[0]]:
                return f"data/{keys[0]} has no simulator 'states'"
    except (OSError, KeyError):
        return None
    return None


# ---- writing: LIBERO demos -> a LeRobot v3.0 dataset ------------------------------------------------------
def _chunk_file(i: int) -> tuple[int, int]:
    return divmod(i, CHUNKS_SIZE)


class _VideoFile:
    """One camera's current mp4 (episodes appended one after the other; a new file past max_mb)."""

    def __init__(self, root: Path, key: str, fps: int, shape: tuple[int, int], encoding: str, crf: int | None,
                 max_mb: float):
        self.root, self.key, self.fps, self.shape, self.max_mb = root, key, fps, shape, max_mb
        self.encoder, _, opts = ENCODINGS[encoding]
        self.options = dict(opts)
        if crf is not None:
            self.options["crf"] = str(crf)
        self.file_i = 0
        self.container = None
        self.n = 0
        self.encode_s = 0.0

    def path(self) -> Path:
        c, f = _chunk_file(self.file_i)
        return self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=c, file_index=f)

    def _open(self) -> None:
        av = _av()
        p = self.path()
        p.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(p), "w")
        s = self.container.add_stream(self.encoder, rate=self.fps)
        s.height, s.width = self.shape
        s.pix_fmt = "yuv420p"
        s.time_base = Fraction(1, self.fps)
        s.options = self.options
        self.stream = s
        self.n = 0

    def add(self, frames: np.ndarray) -> tuple[int, int, float, float]:
        """Encode one episode; returns (chunk_index, file_index, from_timestamp, to_timestamp)."""
        av = _av()
        t0 = time.perf_counter()
        if self.container is None:
            self._open()
        start = self.n
        for img in frames:
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            vf.pts = self.n
            for pkt in self.stream.encode(vf):
                self.container.mux(pkt)
            self.n += 1
        c, f = _chunk_file(self.file_i)
        out = (c, f, start / self.fps, self.n / self.fps)
        p = self.path()
        if p.exists() and p.stat().st_size > self.max_mb * 2**20:
            self.close()
            self.file_i += 1
        self.encode_s += time.perf_counter() - t0
        return out

    def close(self) -> None:
        if self.container is not None:
            t0 = time.perf_counter()
            for pkt in self.stream.encode():
                self.container.mux(pkt)
            self.container.close()
            self.container = None
            self.encode_s += time.perf_counter() - t0


class _Stats:
    """Running statistics of one feature (numeric: kept whole; images: per-channel sums)."""

    def __init__(self, image: bool):
        self.image = image
        self.parts: list[np.ndarray] = []
        self.n = 0
        self.sum = self.hist = self.min = self.max = None

    def add(self, x: np.ndarray) -> None:
        if not self.image:
            self.parts.append(np.asarray(x, np.float64).reshape(len(x), -1))
            return
        x = np.asarray(x, np.uint8)
        # per-channel histograms of the uint8 values: exact sums, squares, min and max, cheaply
        hist = np.stack([np.bincount(x[..., c].ravel(), minlength=256) for c in range(3)])
        self.hist = hist if self.sum is None else self.hist + hist
        self.sum = True
        self.n += len(x)

    def result(self) -> dict:
        if self.image:
            v = np.arange(256) / 255.0
            pixels = self.hist.sum(1)
            mean = (self.hist * v).sum(1) / pixels
            std = np.sqrt(np.maximum((self.hist * v * v).sum(1) / pixels - mean ** 2, 0))
            nz = self.hist > 0
            self.min = np.array([v[np.argmax(r)] for r in nz])
            self.max = np.array([v[255 - np.argmax(r[::-1])] for r in nz])
            cube = lambda v: [[[float(c)]] for c in v]  # noqa: E731 - LeRobot's (3, 1, 1) image stats
            return {"min": cube(self.min), "max": cube(self.max), "mean": cube(mean), "std": cube(std), "count": [self.n]}
        return numeric_stats(np.concatenate(self.parts))


def numeric_stats(x: np.ndarray) -> dict:
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": [len(x)]}
    for q in (1, 10, 50, 90, 99):
        out[f"q{q:02d}"] = np.quantile(x, q / 100, axis=0)
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in out.items()}


def _hf_feature(f: dict) -> dict:
    if f["dtype"] == "image":
        return {"_type": "Image"}
    shape = list(f["shape"])
    if shape == [1]:
        return {"dtype": f["dtype"], "_type": "Value"}
    return {"feature": {"dtype": f["dtype"], "_type": "Value"}, "length": shape[0], "_type": "Sequence"}


class LeRobotWriter:
    """Write a LeRobot v3.0 dataset into `root` (normally a temp folder renamed when complete):

        w = LeRobotWriter(root, fps=20, cameras={CAMERA_KEY: (128, 128), WRIST_KEY: (128, 128)}, encoding="av1")
        w.add_episode(instruction, {CAMERA_KEY: frames, WRIST_KEY: frames}, state [T, 8], action [T, 7])
        info = w.close()

    Frames are uint8 `[T, H, W, 3]` exactly as they go into the dataset (already rotated). State and
    action keep float64 when given float64 (info.json dtype "float64"), else they are float32. Cameras
    are encoded on threads, one per camera."""

    def __init__(self, root: str | Path, fps: int, cameras: dict[str, tuple[int, int]], encoding: str = "av1",
                 crf: int | None = None, robot_type: str = "panda", data_file_mb: float = DATA_FILE_MB,
                 video_file_mb: float = VIDEO_FILE_MB, extra_info: dict | None = None):
        if encoding not in ENCODINGS:
            raise ValueError(f"unknown encoding {encoding!r}; valid: {', '.join(ENCODINGS)}")
        self.root, self.fps, self.cameras, self.encoding = Path(root), int(fps), dict(cameras), encoding
        self.robot_type, self.data_file_mb, self.video_file_mb = robot_type, data_file_mb, video_file_mb
        self.extra_info = extra_info or {}
        self.videos = {} if encoding == "png" else {
            k: _VideoFile(self.root, k, self.fps, hw, encoding, crf, video_file_mb) for k, hw in self.cameras.items()}
        self.pool = ThreadPoolExecutor(max(1, len(self.cameras)))
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict] = []
        self.rows: list = []          # pyarrow tables of the current data file
        self.rows_bytes = 0
        self.data_i = 0
        self.frames = 0
        self.state_dim = self.action_dim = None
        self.dtypes: dict[str, str] = {}   # STATE_KEY / ACTION_KEY -> "float64" or "float32", from the first episode
        self.stats: dict[str, _Stats] = {}
        self.encode_s = 0.0
        self.root.mkdir(parents=True, exist_ok=True)

    def _features(self) -> dict:
        f: dict = {}
        for k, (h, w) in self.cameras.items():
            if self.encoding == "png":
                f[k] = {"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channels"]}
            else:
                f[k] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                        "info": {"video.height": h, "video.width": w, "video.codec": ENCODINGS[self.encoding][1],
                                 "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": self.fps,
                                 "video.channels": 3, "has_audio": False}}
        f[STATE_KEY] = {"dtype": self.dtypes.get(STATE_KEY, "float32"), "shape": [self.state_dim or PROPRIO_DIM],
                        "names": STATE_NAMES}
        f[ACTION_KEY] = {"dtype": self.dtypes.get(ACTION_KEY, "float32"), "shape": [self.action_dim or ACTION_DIM],
                         "names": ACTION_NAMES}
        f["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
        for k in ("frame_index", "episode_index", "index", "task_index"):
            f[k] = {"dtype": "int64", "shape": [1], "names": None}
        return f

    def _float(self, key: str, x: np.ndarray) -> np.ndarray:
        """float64 input stays float64 (the project's actions, bit for bit), anything else becomes float32
        (LeRobot's usual dtype); the first episode fixes a key's dtype, later ones are cast to it."""
        x = np.asarray(x)
        dtype = self.dtypes.setdefault(key, "float64" if x.dtype == np.float64 else "float32")
        return x.astype(dtype, copy=False)

    def add_episode(self, task: str, images: dict[str, np.ndarray], state: np.ndarray, action: np.ndarray) -> int:
        pa, _ = _pq()
        import cv2
        state = self._float(STATE_KEY, state)
        action = self._float(ACTION_KEY, action)
        T = len(action)
        if T == 0:
            raise ValueError("an episode needs at least one frame")
        if set(images) != set(self.cameras):
            raise ValueError(f"episode cameras {sorted(images)} != dataset cameras {sorted(self.cameras)}")
        for k, x in images.items():
            if x.shape != (T, *self.cameras[k], 3) or x.dtype != np.uint8:
                raise ValueError(f"camera {k}: frames {x.dtype} {x.shape}, expected uint8 {(T, *self.cameras[k], 3)}")
        if state.ndim != 2 or len(state) != T:
            raise ValueError(f"state has shape {state.shape}, expected ({T}, D)")
        self.state_dim = self.state_dim or state.shape[1]
        self.action_dim = self.action_dim or action.shape[1]
        ep = len(self.episodes)
        ti = self.tasks.setdefault(task, len(self.tasks))
        t0 = time.perf_counter()
        futures = {k: self.pool.submit(v.add, images[k]) for k, v in self.videos.items()}
        frame_index = np.arange(T, dtype=np.int64)
        cols = {
            STATE_KEY: pa.FixedSizeListArray.from_arrays(pa.array(state.reshape(-1)), state.shape[1]),
            ACTION_KEY: pa.FixedSizeListArray.from_arrays(pa.array(action.reshape(-1)), action.shape[1]),
            "timestamp": pa.array((frame_index / self.fps).astype(np.float32)),
            "frame_index": pa.array(frame_index),
            "episode_index": pa.array(np.full(T, ep, np.int64)),
            "index": pa.array(self.frames + frame_index),
            "task_index": pa.array(np.full(T, ti, np.int64)),
        }
        nbytes = state.nbytes + action.nbytes + 36 * T
        if self.encoding == "png":
            for k, x in images.items():
                blobs = list(self.pool.map(lambda im: cv2.imencode(".png", cv2.cvtColor(im, cv2.COLOR_RGB2BGR))[1].tobytes(), x))
                paths = [f"frame_{self.frames + i:06d}.png" for i in range(T)]
                cols[k] = pa.StructArray.from_arrays([pa.array(blobs, pa.binary()), pa.array(paths, pa.string())],
                                                     names=["bytes", "path"])
                nbytes += sum(map(len, blobs))
        video_meta = {k: f.result() for k, f in futures.items()}
        self.encode_s += time.perf_counter() - t0
        c, f = _chunk_file(self.data_i)
        meta = {"episode_index": ep, "tasks": [task], "length": T, "data/chunk_index": c, "data/file_index": f,
                "dataset_from_index": self.frames, "dataset_to_index": self.frames + T}
        for k, (vc, vf, t_from, t_to) in video_meta.items():
            meta.update({f"videos/{k}/chunk_index": vc, f"videos/{k}/file_index": vf,
                         f"videos/{k}/from_timestamp": t_from, f"videos/{k}/to_timestamp": t_to})
        meta.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        for key, x in ((STATE_KEY, state), (ACTION_KEY, action)):
            for name, v in numeric_stats(x).items():
                meta[f"stats/{key}/{name}"] = v
        self.episodes.append(meta)
        for k, x in ((STATE_KEY, state), (ACTION_KEY, action), ("timestamp", cols["timestamp"].to_numpy()),
                     ("frame_index", frame_index), ("episode_index", np.full(T, ep)),
                     ("index", self.frames + frame_index), ("task_index", np.full(T, ti))):
            self.stats.setdefault(k, _Stats(False)).add(x)
        for k, x in images.items():
            self.stats.setdefault(k, _Stats(True)).add(x)
        self.rows.append(pa.table(cols))
        self.rows_bytes += nbytes
        self.frames += T
        if self.rows_bytes > self.data_file_mb * 2**20:
            self._flush_data()
        return ep

    def _schema_metadata(self) -> dict:
        feats = {k: _hf_feature(v) for k, v in self._features().items() if v["dtype"] != "video"}
        return {b"huggingface": json.dumps({"info": {"features": feats}}).encode()}

    def _flush_data(self) -> None:
        pa, pq = _pq()
        if not self.rows:
            return
        c, f = _chunk_file(self.data_i)
        path = self.root / DATA_PATH.format(chunk_index=c, file_index=f)
        path.parent.mkdir(parents=True, exist_ok=True)
        table = pa.concat_tables(self.rows)
        table = table.replace_schema_metadata(self._schema_metadata())
        pq.write_table(table, path)
        self.rows, self.rows_bytes = [], 0
        self.data_i += 1

    def close(self) -> dict:
        pa, pq = _pq()
        if not self.episodes:
            raise ValueError("no episodes to write")
        self._flush_data()
        for v in self.videos.values():
            v.close()
            self.encode_s += v.encode_s
        self.pool.shutdown(wait=True)
        ep_path = self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        ep_path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self.episodes), ep_path)
        self._write_tasks()
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": self.robot_type,
            "total_episodes": len(self.episodes), "total_frames": self.frames, "total_tasks": len(self.tasks),
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": self.data_file_mb,
            "video_files_size_in_mb": self.video_file_mb, "fps": self.fps,
            "splits": {"train": f"0:{len(self.episodes)}"}, "data_path": DATA_PATH,
            "video_path": None if self.encoding == "png" else VIDEO_PATH, "features": self._features(),
            **self.extra_info,
        }
        (self.root / INFO_PATH).write_text(json.dumps(info, indent=4))
        (self.root / STATS_PATH).write_text(json.dumps({k: s.result() for k, s in self.stats.items()}, indent=4))
        return info

    def _write_tasks(self) -> None:
        """meta/tasks.parquet as pandas writes a DataFrame indexed by `task` (LeRobot reads it with pandas)."""
        pa, pq = _pq()
        names = list(self.tasks)
        table = pa.table({"task_index": pa.array([self.tasks[n] for n in names], pa.int64()),
                          "task": pa.array(names, pa.string())})
        pandas_meta = {"index_columns": ["task"], "column_indexes": [{"name": None, "field_name": None,
                       "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
                       "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                                    "numpy_type": "int64", "metadata": None},
                                   {"name": "task", "field_name": "task", "pandas_type": "unicode",
                                    "numpy_type": "object", "metadata": None}],
                       "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3"}
        pq.write_table(table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()}),
                       self.root / TASKS_PATH)

    def abort(self) -> None:
        for v in self.videos.values():
            try:
                v.close()
            except Exception:  # noqa: BLE001 - the folder is removed anyway
                pass
        self.pool.shutdown(wait=True)


# ---- export: the project's demo files -> a LeRobot dataset --------------------------------------------------
@dataclass
class ExportResult:
    path: Path
    episodes: int
    frames: int
    wall_s: float
    encode_s: float
    read_s: float
    info: dict


def view_key(view: str, first: bool) -> str:
    """Camera key of a view: the first exported view is `observation.images.image` (LeRobot's LIBERO
    agentview key), further ones `observation.images.image_<view>`."""
    return CAMERA_KEY if first else CAMERA_KEY + "_" + re.sub(r"[^A-Za-z0-9]+", "_", view).strip("_")


def read_view_agentview(demo_file: Path, view: str, key: str) -> np.ndarray:
    """Upright agentview frames of demo `key` re-rendered at `view` (make render's view file)."""
    vp = view_path(demo_file, view)
    if not vp.is_file():
        raise FileNotFoundError(f"{vp}: no rendered view {view!r} of {demo_file.name}; run `make render "
                                f"VIEWS={view}` first")
    with h5py.File(vp, "r") as f:
        conv = f["data"].attrs.get("macros_image_convention", "opengl")
        conv = conv.decode() if isinstance(conv, bytes) else str(conv)
        name = f"data/{key}/obs/agentview_rgb"
        if name not in f:
            raise ValueError(f"{vp}: missing key {name!r}")
        return upright(f[name][()], conv)


def export_demos(files: list[tuple[Path, str]], out: str | Path, views: list[str], encoding: str = "av1",
                 fps: int = 20, crf: int | None = None, overwrite: bool = False, progress: bool = True,
                 source: str = "", data_file_mb: float = DATA_FILE_MB, video_file_mb: float = VIDEO_FILE_MB) -> ExportResult:
    """Write the demos of `files` ([(demo file, instruction)]) as one LeRobot v3.0 dataset at `out`: the
    first view (`original` = the stored agentview) as `observation.images.image`, further rendered views
    as `observation.images.image_<view>`, the wrist camera as `observation.images.image2`; images in the
    orientation of LeRobot's LIBERO conversions (raw rotated 180 degrees); state = the 8-D proprio
    (ee_states ++ gripper_states), action (7), both in the demo files' dtype (float64 in the project's and
    LIBERO's files, so `make import` gives them back bit for bit; float32 stays float32). The folder is
    written under a temp name and renamed when complete."""
    from tqdm import tqdm
    out = Path(out)
    if out.exists() and not overwrite:
        raise ValueError(f"{out} exists; delete it, pass --overwrite 1, or choose another OUT=")
    if not files:
        raise FileNotFoundError("no demo files to export")
    t_start = time.perf_counter()
    with DemoFile(files[0][0]) as df:
        h, w = df.frame_shape(df.keys[0])[:2]
        wh, ww = df.frame_shape(df.keys[0], "wrist")[:2]
    keys = {view_key(v, i == 0): v for i, v in enumerate(views)}
    cameras = {k: (h, w) for k in keys} | {WRIST_KEY: (wh, ww)}
    n_total = 0
    for f, _ in files:
        with DemoFile(f) as df:
            n_total += sum(df.length(k) for k in df.keys)
            for v in views:
                if v != "original" and not view_path(f, v).is_file():
                    read_view_agentview(f, v, df.keys[0])   # raises the missing-view error
    extra = {"geoaware": {"views": keys, "image_orientation": "LIBERO raw (opengl) renders rotated 180 degrees, as lerobot/libero",
                          "state": "eef position (3), eef axis-angle (3), gripper qpos (2)", "source": source}}
    bar = tqdm(total=n_total, unit="frame", desc=f"export {encoding}", disable=not progress, dynamic_ncols=True)
    read_s = 0.0
    backup = None
    with atomic_path(out) as tmp:
        writer = LeRobotWriter(tmp, fps, cameras, encoding, crf=crf, extra_info=extra, data_file_mb=data_file_mb,
                               video_file_mb=video_file_mb)
        try:
            for f, instruction in files:
                with DemoFile(f) as df:
                    for key in df.keys:
                        t0 = time.perf_counter()
                        d = df.demo(key)
                        images = {}
                        for k, v in keys.items():
                            up = d.agentview if v == "original" else read_view_agentview(f, v, key)
                            if up.shape != (len(d), h, w, 3):
                                raise ValueError(f"{view_path(f, v)}: {key} frames {up.shape}, expected {(len(d), h, w, 3)}")
                            images[k] = to_lerobot(up)
                        images[WRIST_KEY] = to_lerobot(d.wrist)
                        read_s += time.perf_counter() - t0
                        if not np.isfinite(d.actions).all():
                            raise ValueError(f"{f}: {key}/actions contains NaN or inf")
                        state = np.concatenate([d.ee_states, d.gripper_states], axis=-1)   # proprio, file dtype
                        writer.add_episode(instruction, images, state, d.actions)
                        bar.update(len(d))
            info = writer.close()
        except BaseException:
            writer.abort()
            bar.close()
            raise
        bar.close()
        if out.exists():   # --overwrite: move the old dataset aside, then the new one in
            backup = out.with_name(f".{out.name}.{os.getpid()}.old")
            os.replace(out, backup)
    if backup is not None:
        shutil.rmtree(backup, ignore_errors=True)
    return ExportResult(out, len(writer.episodes), writer.frames, time.perf_counter() - t_start, writer.encode_s,
                        read_s, info)


# ---- the official LIBERO HDF5 files -------------------------------------------------------------------
def libero_hf_repo() -> str:
    """The Hub dataset LIBERO's own downloader uses (libero.libero.utils.download_utils.HF_REPO_ID)."""
    try:
        from libero.libero.utils import download_utils
        return str(getattr(download_utils, "HF_REPO_ID", LIBERO_HF_REPO))
    except Exception:  # noqa: BLE001 - LIBERO's module imports optional packages; the constant is enough
        return LIBERO_HF_REPO


def fetch_libero_files(libero_name: str, local_dir: str | Path, expected: list[str],
                       repo_id: str | None = None) -> list[Path]:
    """`<local_dir>/<libero_name>/<expected file>` for every expected file, downloading what is missing
    from LIBERO's Hub dataset (`snapshot_download` into `local_dir`: resumable, complete files kept).
    Offline or unreachable: a one-line error naming the files and where to put them."""
    repo = repo_id or libero_hf_repo()
    local_dir = Path(local_dir)
    target = local_dir / libero_name
    missing = [n for n in expected if not (target / n).is_file()]
    if missing:
        from huggingface_hub import snapshot_download
        try:
            snapshot_download(repo_id=repo, repo_type="dataset", local_dir=str(local_dir),
                              allow_patterns=[f"{libero_name}/*"])
        except Exception as e:  # noqa: BLE001 - every hub failure ends the same way
            if isinstance(e, (KeyboardInterrupt, MemoryError)):
                raise
            reason = (str(e).strip().splitlines() or [type(e).__name__])[0][:120]
            missing = [n for n in expected if not (target / n).is_file()]
            names = ", ".join(missing[:10]) + (f", ... ({len(missing)} in all)" if len(missing) > 10 else "")
            raise ValueError(f"cannot download {libero_name} from Hub dataset {repo} ({type(e).__name__}: {reason}); "
                             f"put the {len(missing)} missing file(s) of its folder {libero_name}/ ({names}) into "
                             f"{target} (e.g. `hf download {repo} --repo-type dataset --include '{libero_name}/*' "
                             f"--local-dir {local_dir}` where the Hub is reachable) and rerun") from None
        missing = [n for n in expected if not (target / n).is_file()]
        if missing:
            raise ValueError(f"Hub dataset {repo} folder {libero_name}/ lacks {len(missing)} expected file(s): "
                             + ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else ""))
    return [target / n for n in expected]
