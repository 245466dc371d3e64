"""`make export FORMAT=lerobot SUITE=object [VIEWS=original,unseen_left] [TASKS=..] [DATA=dir] [OUT=dir] [CODEC=av1|h264|png]`:
the suite's demo files (and views rendered by `make render`) as one LeRobot v3.0 dataset,
`$ARTIFACTS/lerobot/<suite>_<views>/` by default.

The first view is `observation.images.image` (`original`: the stored agentview), further views
`observation.images.image_<view>`, the wrist camera `observation.images.image2`, in the orientation of
LeRobot's LIBERO conversions; `observation.state` = the 8-D proprio, `action` = the 7-D action
(in the demo files' dtype: float64, so `make import` gives them back bit for bit). Video AV1
(libsvtav1) or H.264 (libx264) through PyAV, or PNG images in the table.
`make import SRC=<that folder>` reads it back. Work: formats/lerobot.py; facts: docs/datasets.md.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from formats.demos import DemoFile, list_demo_files
from formats.lerobot import ENCODINGS, export_demos
from sims.suites import get_suite, parse_tasks
from sims.views import resolve_views

from .config import parse
from .paths import artifacts_root, demos_dir

FORMATS = ("lerobot",)


@dataclass
class ExportConfig:
    """Export demo files (any rendered view) as a LeRobot v3.0 dataset."""
    format: str = field(default="lerobot", metadata={"help": "output format: lerobot (LeRobot v3.0)"})
    suite: str = field(default="object", metadata={"help": "suite: spatial, object, goal, long, 90"})
    views: str = field(default="original", metadata={"help": "views, comma-separated (the first is observation.images.image); other than original: rendered by make render"})
    tasks: str = field(default="all", metadata={"help": "task indices or names, comma-separated, or all"})
    codec: str = field(default="av1", metadata={"help": "av1 (libsvtav1), h264 (libx264) or png (images in the parquet table)"})
    crf: int | None = field(default=None, metadata={"help": "video quality (default: av1 30, h264 23)"})
    fps: int = field(default=20, metadata={"help": "frames per second recorded in the dataset (LIBERO's control rate: 20)"})
    data: str | None = field(default=None, metadata={"help": "folder of *_demo.hdf5 (default $ARTIFACTS/demos/<suite>)"})
    out: str | None = field(default=None, metadata={"help": "output folder (default $ARTIFACTS/lerobot/<suite>_<views>)"})
    overwrite: bool = field(default=False, metadata={"help": "1: replace an existing output folder"})
    artifacts: str | None = field(default=None, metadata={"help": "data root (default $ARTIFACTS or ./artifacts)"})


def run(cfg: ExportConfig, progress: bool = True):
    if cfg.format not in FORMATS:
        raise ValueError(f"unknown format {cfg.format!r}; valid: {', '.join(FORMATS)}")
    if cfg.codec not in ENCODINGS:
        raise ValueError(f"unknown codec {cfg.codec!r}; valid: {', '.join(ENCODINGS)}")
    suite = get_suite(cfg.suite).name
    data = Path(cfg.data) if cfg.data else demos_dir(suite, cfg.artifacts)
    by_name = {f.name[: -len("_demo.hdf5")]: f for f in list_demo_files(data)}
    tasks = [t for t in parse_tasks(suite, cfg.tasks) if t.name in by_name]
    if not tasks:
        raise FileNotFoundError(f"{data}: no demo files of the requested tasks ({cfg.tasks}) of suite {suite!r}")
    views = ["original" if v.is_original else v.name for v in resolve_views(cfg.views, tasks[0].family)]
    files = []
    for t in tasks:
        with DemoFile(by_name[t.name]) as df:
            files.append((by_name[t.name], df.language or t.language))
    tag = re.sub(r"[^A-Za-z0-9_+-]+", "_", "+".join(views))
    out = Path(cfg.out) if cfg.out else artifacts_root(cfg.artifacts) / "lerobot" / f"{suite}_{tag}"
    res = export_demos(files, out, views, encoding=cfg.codec, fps=cfg.fps, crf=cfg.crf, overwrite=cfg.overwrite,
                       progress=progress, source=f"geoaware demos {suite}: {data}")
    print(f"export: {res.episodes} episodes, {res.frames} frames, {len(files)} tasks, views {', '.join(views)} "
          f"({cfg.codec}) in {res.wall_s:.1f} s ({res.frames / max(res.wall_s, 1e-9):.0f} frames/s; encode "
          f"{res.encode_s:.1f} s, read {res.read_s:.1f} s)")
    print(res.path)
    return res


def main(argv: list[str] | None = None) -> None:
    run(parse(ExportConfig, argv, prog="make export"))
