"""`make import SRC=<dataset folder | hub repo id> [SUITE=..] [TASKS=..] [DATA=dir]`: a LeRobot v3.0
dataset (video or images in the table) -> demo files in the project's LIBERO layout,
`$ARTIFACTS/demos/<suite>/<task>_demo.hdf5`, one per LIBERO task (matched by instruction).

Images go back to LIBERO's raw orientation at 128 x 128 (policy.preprocess.resize_frames), the 8-D
state to obs/ee_states (+ ee_pos, ee_ori) and obs/gripper_states, the action to actions. The files
record `data.attrs["source"] = "lerobot:<SRC>"`; they hold no simulator states (NaN placeholders), so
`make render` refuses them. A hub repo id downloads the metadata, then only the files the chosen
episodes need, through huggingface_hub into its cache (episodes without a `tasks` column, as in
HuggingFaceVLA/libero: every data file first, since only its rows name the tasks). The files of one
run appear together or not at all. Work: formats/lerobot.py; facts: docs/datasets.md.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from formats.lerobot import (ACTION_KEY, CAMERA_KEY, STATE_KEY, WRIST_KEY, ImportOptions, LeRobotDataset, hub_snapshot,
                          import_dataset, is_hub_id, plan_import)
from sims import suites
from sims.suites import get_suite

from .config import parse
from .paths import demos_dir


@dataclass
class ImportConfig:
    """Import a LeRobot v3.0 dataset as LIBERO demo files."""
    src: str = field(default="", metadata={"help": "LeRobot v3.0 dataset: a folder, or a Hub dataset repo id (e.g. lerobot/libero)"})
    suite: str | None = field(default=None, metadata={"help": "only this suite's tasks (default: every LIBERO task in the dataset, each to its suite's folder)"})
    tasks: str = field(default="all", metadata={"help": "task indices or names of --suite, comma-separated, or all"})
    data: str | None = field(default=None, metadata={"help": "output folder (default $ARTIFACTS/demos/<suite>; needs --suite)"})
    camera: str = field(default=CAMERA_KEY, metadata={"help": "agentview camera key"})
    wrist: str = field(default=WRIST_KEY, metadata={"help": "wrist camera key"})
    state_key: str = field(default=STATE_KEY, metadata={"help": "8-D state feature (eef pos, axis-angle, gripper qpos)"})
    action_key: str = field(default=ACTION_KEY, metadata={"help": "7-D action feature"})
    rotate: int = field(default=180, metadata={"help": "the dataset's images are LIBERO's raw renders rotated by this many degrees (180: LeRobot's LIBERO conversions; 0)"})
    image_size: int = field(default=128, metadata={"help": "stored image size (LIBERO's 128)"})
    workers: int = field(default=2, metadata={"help": "image-decoding threads (video: one thread per camera, plus the decoder's own)"})
    overwrite: bool = field(default=False, metadata={"help": "1: replace existing demo files"})
    artifacts: str | None = field(default=None, metadata={"help": "data root (default $ARTIFACTS or ./artifacts)"})


def open_source(src: str, suite: str | None, tasks: str, opts: ImportOptions):
    """(dataset, source name): a local folder, or a Hub dataset fetched in steps: the metadata first;
    when its episodes have no `tasks` column (HuggingFaceVLA/libero) the data files that name their
    tasks (`task_index` per row) next; then the data and video files of the episodes to import."""
    if not src:
        raise ValueError("--src (SRC=) is required: a LeRobot v3.0 dataset folder or a Hub dataset repo id")
    if not is_hub_id(src):
        root = Path(src).expanduser()
        if not root.exists():
            raise FileNotFoundError(f"SRC {src!r}: no such folder, and not a Hub repo id (owner/name)")
        return LeRobotDataset(root), str(root.resolve())
    root = hub_snapshot(src, ["meta/*"], "the metadata")
    ds = LeRobotDataset(root, tasks_from_data=False)
    need = ds.task_data_files()
    if need:   # the tasks are only in the data files: fetch those, then read the tasks from them
        root = hub_snapshot(src, ["meta/*", *need], f"{len(need)} data file(s) (the episodes' tasks)")
        ds = LeRobotDataset(root)
    plan = plan_import(ds, src, lambda s: Path("/nonexistent"), suite, tasks, ImportOptions(**{**vars(opts), "overwrite": True}), catalogue=suites,
                       check_files=False)
    files = {e.data_file.relative_to(root).as_posix() for e in plan.episodes}
    files |= {e.videos[k][0].relative_to(root).as_posix() for e in plan.episodes for k in (opts.camera, opts.wrist) if k in e.videos}
    if files <= set(need):   # everything is here already (images in the table: the data files were all of it)
        return ds, src
    # the task files again too: cached, free, and kept should the repo's revision have moved meanwhile
    root = hub_snapshot(src, ["meta/*", *sorted(files | set(need))], f"{len(files)} data/video file(s)")
    return LeRobotDataset(root), src


def run(cfg: ImportConfig, progress: bool = True):
    from policy.preprocess import resize_frames
    suite = get_suite(cfg.suite).name if cfg.suite else None
    if cfg.data and not suite:
        raise ValueError("DATA= (--data) needs SUITE=: one output folder holds one suite's demos")
    opts = ImportOptions(camera=cfg.camera, wrist=cfg.wrist, state_key=cfg.state_key, action_key=cfg.action_key,
                         image_size=cfg.image_size, rotate=cfg.rotate, workers=cfg.workers, overwrite=cfg.overwrite)
    ds, source = open_source(cfg.src, suite, cfg.tasks, opts)
    out_dir = (lambda s: Path(cfg.data)) if cfg.data else (lambda s: demos_dir(s, cfg.artifacts))
    plan = plan_import(ds, source, out_dir, suite, cfg.tasks, opts, catalogue=suites)
    for p in plan.skipped_complete:
        print(f"{p}: complete (imported from this dataset), skipped")
    if plan.other_suites:
        print(f"import: {plan.other_suites} episodes of other suites' tasks left out (SUITE={suite})")
    if not plan.episodes:
        print("import: nothing to do")
        return None
    print(f"import: {len(plan.episodes)} episodes, {sum(e.length for e in plan.episodes)} frames of {ds.root} "
          f"-> {len(plan.out_files)} demo file(s); cameras {opts.camera} ({ds.dtype(opts.camera)}), "
          f"{opts.wrist} ({ds.dtype(opts.wrist)})")
    res = import_dataset(plan, resize_frames, opts, progress=progress)
    fps = res.frames / max(res.wall_s, 1e-9)
    print(f"import: {res.episodes} episodes, {res.frames} frames in {res.wall_s:.1f} s ({fps:.0f} frames/s); "
          f"decode {res.decode_s:.1f} s, rotate+resize {res.convert_s:.1f} s (thread time), tables {res.table_s:.1f} s, "
          f"HDF5 {res.write_s:.1f} s")
    for p in res.files:
        print(p)
    return res


def main(argv: list[str] | None = None) -> None:
    run(parse(ImportConfig, argv, prog="make import"))
