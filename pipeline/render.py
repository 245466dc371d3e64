"""`make render SUITE=object VIEWS=unseen [TASKS=0,3] [DATA=dir]`: re-render stored demos' agentview
images at other camera views, from each step's stored simulator `states` (never by replaying
actions, never from the stored `model_file` XML, which carries the original camera and would win).

Output, next to the demo files: `<DATA>/views/<view>/<task>_demo.hdf5` (see formats/demos.py).
SUITE=calvin re-renders CALVIN's static camera the same way (sims/calvin/env.py: render_camera; views
unseen_left/right/high/low). Each (task, view) file is written under a temp name and renamed when
complete, so a rerun skips finished files and redoes only interrupted ones.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common.conventions import HDF5_IMAGE_KEY, IMAGE_CONVENTION, MOVABLE_CAMERA, upright
from formats.demos import AtomicH5, DemoFile, list_demo_files, view_path
from formats.lerobot import no_states_reason
from sims.suites import get_suite, list_tasks, make_env, parse_tasks
from sims.views import View, resolve_views

from .config import parse
from .paths import demos_dir


@dataclass
class RenderConfig:
    """Re-render stored demos at other camera views from their stored states."""
    suite: str = field(default="object", metadata={"help": "suite: spatial, object, goal, long, 90, calvin"})
    views: str = field(default="unseen", metadata={"help": "views or sets: unseen, adapt3r, named, sweep, names, yaw=30,elev=10"})
    tasks: str = field(default="all", metadata={"help": "task indices or names, comma-separated, or all"})
    data: str | None = field(default=None, metadata={"help": "folder of *_demo.hdf5 (default $ARTIFACTS/demos/<suite>)"})
    image_size: int | None = field(default=None, metadata={"help": "render size (default: the stored images' size)"})
    artifacts: str | None = field(default=None, metadata={"help": "data root (default $ARTIFACTS or ./artifacts)"})


def render_file(demo_file: Path, suite: str, views: list[View], image_size: int | None = None,
                progress: bool = True) -> list[Path]:
    """Write one view file per view for `demo_file`; returns the paths (existing ones are kept)."""
    with DemoFile(demo_file) as df:
        names = {t.name: t for t in list_tasks(suite)}
        if df.task_name not in names:
            raise ValueError(f"{demo_file}: task {df.task_name!r} is not in suite {suite!r}")
        task = names[df.task_name]
        reason = no_states_reason(demo_file)
        if reason:
            raise ValueError(f"{demo_file}: cannot re-render: {reason}; make render needs each step's stored simulator states")
        todo = [v for v in views if not v.is_original and not view_path(demo_file, v.name).exists()]
        if not todo:
            return [view_path(demo_file, v.name) for v in views if not v.is_original]
        size = image_size or df.frame_shape(df.keys[0])[0]
        n_frames = sum(df.length(k) for k in df.keys)
        with make_env(suite, task, image_size=size) as env:   # LiberoEnv or CalvinEnv (sims/suites.py)
            env.reset(0)  # builds the scene (camera defaults, pivot)
            for view in todo:
                env.set_view(view)
                out = view_path(demo_file, view.name)
                bar = tqdm(total=n_frames, desc=f"{task.name[:40]} @ {view.name}", unit="frame", disable=not progress)
                with AtomicH5(out) as w:
                    data = w.f.create_group("data")
                    data.attrs["view"] = view.name
                    data.attrs["view_params"] = json.dumps({k: v for k, v in asdict(view).items() if k != "name"})
                    data.attrs["source_file"] = demo_file.name
                    data.attrs["macros_image_convention"] = IMAGE_CONVENTION
                    data.attrs["camera_K"] = env.camera().K
                    for key in df.keys:
                        states = df.states(key)
                        imgs = np.empty((len(states), size, size, 3), np.uint8)
                        for t, s in enumerate(states):
                            imgs[t] = env.render_camera(s)
                            bar.update()
                        g = data.create_group(key)
                        g.create_dataset("obs/" + HDF5_IMAGE_KEY[MOVABLE_CAMERA], data=upright(imgs))
                        g.attrs["camera_world_from_camera"] = env.camera().world_from_camera
                bar.close()
    return [view_path(demo_file, v.name) for v in views if not v.is_original]


def main(argv: list[str] | None = None) -> None:
    cfg = parse(RenderConfig, argv, prog="make render")
    suite = get_suite(cfg.suite).name
    data = Path(cfg.data) if cfg.data else demos_dir(suite, cfg.artifacts)
    files = list_demo_files(data)
    tasks = parse_tasks(suite, cfg.tasks)
    by_name = {f.name[: -len("_demo.hdf5")]: f for f in files}
    missing = [t.name for t in tasks if t.name not in by_name]
    if cfg.tasks not in ("all", "", None) and missing:
        raise FileNotFoundError(f"{data}: no demo file for task(s) {', '.join(missing)}")
    for t in tasks:
        if t.name not in by_name:
            continue
        for p in render_file(by_name[t.name], suite, resolve_views(cfg.views, t.family), cfg.image_size):
            print(p)
