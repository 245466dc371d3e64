"""The official CALVIN dataset (github.com/mees/calvin, dataset/README.md) -> this project's demo files.

    make import-calvin SRC=<task_D_D>            (= python -m pipeline demos --suite calvin --source <dir>)
    import_demos(src, out_dir, tasks, n=50)      -> <out_dir>/<task>_demo.hdf5, at most n demos per task

Layout read (one split folder, e.g. `task_D_D/training` or `task_D_D/validation`; `SRC` may also be
the `task_D_D` folder itself, which means its `training` split):

    episode_XXXXXXX.npz               one timestep (frame index XXXXXXX, 7 digits): rgb_static (200, 200, 3),
                                      rgb_gripper (84, 84, 3), robot_obs (15,), scene_obs (24,),
                                      rel_actions (7,), ... (depth, tactile, absolute actions: unused)
    ep_start_end_ids.npy              [[start, end], ...] frame ranges of the recorded play episodes (inclusive)
    lang_annotations/auto_lang_ann.npy   a pickled dict: language.ann (instructions), language.task (task ids),
                                      info.indx ([(start, end), ...] annotated windows, inclusive)

Every annotated window of one of the 8 tasks (`sims.calvin.env.TASKS`, by CALVIN's own task ids) that lies
inside one recorded episode becomes a demo, in the order of the annotation file, at most `n` per task.
A demo holds, per frame: `rel_actions` as actions (the action space `CalvinEnv.step` takes), the
47-D state `sims.calvin.env.full_state(robot_obs ++ scene_obs)` (fingers at half the opening width, the
controller's target = the TCP pose: `render_state` re-renders it, so `make render SUITE=calvin`
works on imported demos too), the static camera as agentview (resized to `image_size` if it differs,
INTER_AREA) and the gripper camera as wrist (84 px resized to `image_size`, bilinear, as `CalvinEnv`
does). The file's instruction is the task's (CALVIN's validation annotation, what evaluation
conditions on); each demo keeps its own annotation and frame range as attributes (`source_*`).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from common.conventions import ACTION_DIM

ANNOTATIONS = Path("lang_annotations") / "auto_lang_ann.npy"
EPISODES = "ep_start_end_ids.npy"
FRAME_KEYS = ("rgb_static", "rgb_gripper", "robot_obs", "scene_obs", "rel_actions")


def frame_path(split: Path, index: int) -> Path:
    return Path(split) / f"episode_{int(index):07d}.npz"


def find_split(src: str | Path) -> Path:
    """The split folder: `src` itself when it holds the annotations, else `src/training`."""
    src = Path(src)
    if not src.is_dir():
        raise FileNotFoundError(f"CALVIN dataset folder {src} does not exist")
    for cand in (src, src / "training"):
        if (cand / ANNOTATIONS).is_file():
            return cand
    raise FileNotFoundError(f"{src}: no {ANNOTATIONS} (nor training/{ANNOTATIONS}); expected a CALVIN split folder "
                            f"such as task_D_D/training (dataset/README.md of github.com/mees/calvin)")


def read_annotations(split: Path) -> list[tuple[int, str, int, int, str]]:
    """[(annotation index, task id, start, end, instruction)] of the split, in file order."""
    path = Path(split) / ANNOTATIONS
    try:
        ann = np.load(path, allow_pickle=True).item()
        tasks, texts, windows = ann["language"]["task"], ann["language"]["ann"], ann["info"]["indx"]
    except (OSError, ValueError, AttributeError) as e:
        raise ValueError(f"{path}: not a readable CALVIN annotation file: {e}") from None
    except KeyError as e:
        raise ValueError(f"{path}: missing key {e.args[0]!r} (expected language.ann, language.task, info.indx)") from None
    if not len(tasks) == len(texts) == len(windows):
        raise ValueError(f"{path}: language.task ({len(tasks)}), language.ann ({len(texts)}) and info.indx "
                         f"({len(windows)}) differ in length")
    return [(i, str(t), int(w[0]), int(w[1]), str(a)) for i, (t, a, w) in enumerate(zip(tasks, texts, windows))]


def read_episodes(split: Path) -> np.ndarray:
    path = Path(split) / EPISODES
    if not path.is_file():
        raise FileNotFoundError(f"{split}: no {EPISODES} (the recorded episodes' frame ranges)")
    ids = np.asarray(np.load(path), dtype=np.int64).reshape(-1, 2)
    return ids


def windows(split: Path, task_names: list[str], n: int) -> dict[str, list[tuple[int, int, int, str]]]:
    """task -> its first n annotated windows (annotation index, start, end, instruction) that lie inside
    one recorded episode."""
    episodes = read_episodes(split)
    out: dict[str, list] = {t: [] for t in task_names}
    for i, task, start, end, text in read_annotations(split):
        if task not in out or len(out[task]) >= n or end < start:
            continue
        if not np.any((episodes[:, 0] <= start) & (end <= episodes[:, 1])):
            continue   # crosses a recording boundary: not one continuous trajectory
        out[task].append((i, start, end, text))
    return out


def _frame(split: Path, index: int) -> dict[str, np.ndarray]:
    path = frame_path(split, index)
    if not path.is_file():
        raise FileNotFoundError(f"CALVIN frame {path} does not exist (an annotated window refers to it)")
    try:
        with np.load(path) as z:
            missing = [k for k in FRAME_KEYS if k not in z.files]
            if missing:
                raise ValueError(f"{path}: missing key {missing[0]!r} (a CALVIN frame holds {', '.join(FRAME_KEYS)}, ...)")
            return {k: np.asarray(z[k]) for k in FRAME_KEYS}
    except (OSError, EOFError) as e:
        raise ValueError(f"{path}: not a readable npz file (truncated?): {e}") from None


def _resize(img: np.ndarray, size: int, interpolation: str) -> np.ndarray:
    if img.shape[:2] == (size, size):
        return np.ascontiguousarray(img, dtype=np.uint8)
    import cv2
    flag = cv2.INTER_AREA if interpolation == "area" else cv2.INTER_LINEAR
    return np.ascontiguousarray(cv2.resize(np.asarray(img, np.uint8), (size, size), interpolation=flag), dtype=np.uint8)


def window_demo(split: Path, start: int, end: int, image_size: int):
    """Frames start..end (inclusive) of the split -> a `formats.demos.Demo` (see the module docstring)."""
    from sims.calvin.env import full_state
    from sims.calvin.record import calvin_demo
    frames = [_frame(split, j) for j in range(start, end + 1)]
    where = f"{split}: frames {start}..{end}"
    for k, shape in (("robot_obs", (15,)), ("scene_obs", (24,)), ("rel_actions", (ACTION_DIM,))):
        bad = next((f[k].shape for f in frames if f[k].shape != shape), None)
        if bad is not None:
            raise ValueError(f"{where}: {k} has shape {bad}, expected {shape}")
    for k in ("rgb_static", "rgb_gripper"):
        bad = next((f[k].shape for f in frames if f[k].ndim != 3 or f[k].shape[2] != 3), None)
        if bad is not None:
            raise ValueError(f"{where}: {k} has shape {bad}, expected (H, W, 3)")
    actions = np.stack([f["rel_actions"] for f in frames]).astype(np.float64)
    if not np.isfinite(actions).all():
        raise ValueError(f"{where}: rel_actions contains NaN or inf")
    states = full_state(np.stack([np.r_[f["robot_obs"], f["scene_obs"]] for f in frames]).astype(np.float64))
    agentview = np.stack([_resize(f["rgb_static"], image_size, "area") for f in frames])
    wrist = np.stack([_resize(f["rgb_gripper"], image_size, "linear") for f in frames])
    return calvin_demo(actions, states, agentview, wrist)


def import_demos(src: str | Path, out_dir: str | Path, tasks, n: int = 50, image_size: int = 200) -> dict[str, dict]:
    """Write `<out_dir>/<task>_demo.hdf5` for each task (CalvinTask or name) from the official dataset at
    `src`, at most n demos each; a complete file with the same windows is kept. Raises ValueError naming
    every requested task without a single annotated window."""
    from sims.calvin.env import get_task
    from formats.demos import DemoFile, DemoWriter, demo_path
    if n < 1:
        raise ValueError(f"--n must be at least 1, got {n}")
    split = find_split(src)
    tasks = [get_task(t.name if hasattr(t, "name") else t) for t in tasks]
    found = windows(split, [t.name for t in tasks], n)
    out_dir = Path(out_dir)
    result, empty = {}, []
    t0 = time.perf_counter()
    for task in tasks:
        wins = found[task.name]
        path = demo_path(out_dir, task.name)
        if not wins:
            empty.append(task.name)
            continue
        want = [f"{s}-{e}" for _, s, e, _ in wins]
        if path.is_file():
            with DemoFile(path) as df:
                have = [str(df.attrs(k).get("source_frames", "")) for k in df.keys]
            if have == want:
                print(f"{task.name}: complete ({len(have)} demos from {split}), skipped")
                result[task.name] = {"complete": True, "demos": len(have), "file": str(path), "skipped": True}
                continue
        steps = 0
        with DemoWriter(path, task, image_size=image_size) as w:
            for i, start, end, text in wins:
                demo = window_demo(split, start, end, image_size)
                demo.extra_attrs = {"source": "calvin_dataset", "source_split": str(split), "source_frames": f"{start}-{end}",
                                    "source_annotation": text, "source_annotation_index": i}
                w.add(demo)
                steps += len(demo)
        print(f"{task.name}: {len(wins)} demos ({steps} steps) from {split} -> {path}"
              + ("" if len(wins) >= n else f" (the split has only {len(wins)} annotated windows of this task)"))
        result[task.name] = {"complete": True, "demos": len(wins), "steps": steps, "file": str(path)}
    print(f"import: {sum(r['demos'] for r in result.values())} demos of {len(result)} task(s) in "
          f"{time.perf_counter() - t0:.1f} s")
    if empty:
        raise ValueError(f"{split / ANNOTATIONS}: no annotated window inside a recorded episode for task(s) "
                         f"{', '.join(empty)}")
    return result
