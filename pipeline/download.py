"""`make download SUITE=long [DATA=dir]`: the official LIBERO demo files (`<task>_demo.hdf5`, LIBERO's
own HDF5 layout with simulator states) of one suite, from the Hub dataset LIBERO's downloader uses
(`libero.libero.utils.download_utils.HF_REPO_ID`), through huggingface_hub directly: resumable, and
a rerun with every file present downloads nothing.

The files land in `$ARTIFACTS/downloads/libero/<libero name>/` and are linked (hard link, else a
symbolic link) into `$ARTIFACTS/demos/<suite>/`, where `make features SUITE=<suite>` finds them (`DATA=`
still overrides it there). `--data DIR` links them into DIR instead. An existing, different file of
the same name there (scripted or imported demos) is never replaced: the stage stops and names it.
Offline: a one-line error naming the files and where to put them. LIBERO's own
`download_from_huggingface` is not called: it forces a full re-download, asks before overwriting on
standard input, and passes `local_dir_use_symlinks`, which huggingface_hub >= 1.0 no longer accepts.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from formats.demos import DemoFile
from formats.lerobot import fetch_libero_files, libero_hf_repo
from sims.suites import get_suite, list_tasks

from .config import parse
from .paths import demos_dir, downloads_dir


@dataclass
class DownloadConfig:
    """Download the official LIBERO demo files of a suite (resumable)."""
    suite: str = field(default="object", metadata={"help": "suite: spatial, object, goal, long, 90"})
    data: str | None = field(default=None, metadata={"help": "folder to link the files into (default $ARTIFACTS/demos/<suite>)"})
    cache: str | None = field(default=None, metadata={"help": "download folder (default $ARTIFACTS/downloads/libero)"})
    repo: str | None = field(default=None, metadata={"help": "Hub dataset (default: LIBERO's, download_utils.HF_REPO_ID)"})
    artifacts: str | None = field(default=None, metadata={"help": "data root (default $ARTIFACTS or ./artifacts)"})


def link_into(files: list[Path], folder: Path) -> list[Path]:
    """Link each downloaded file into `folder` (hard link, else symlink); a different file of the same
    name already there is an error, never replaced."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for f in files:
        dst = folder / f.name
        if dst.exists() or dst.is_symlink():
            if dst.exists() and os.path.samefile(dst, f):
                out.append(dst)
                continue
            raise ValueError(f"{dst} exists and is not the downloaded official file {f}; move it away, or give "
                             f"the official files their own folder with DATA=<dir> (make features DATA=<dir> then)")
        try:
            os.link(f, dst)
        except OSError:
            os.symlink(f.resolve(), dst)
        out.append(dst)
    return out


def run(cfg: DownloadConfig) -> list[Path]:
    suite = get_suite(cfg.suite)
    expected = [f"{t.name}_demo.hdf5" for t in list_tasks(suite.name)]
    cache = Path(cfg.cache) if cfg.cache else downloads_dir("libero", cfg.artifacts)
    files = fetch_libero_files(suite.libero_name, cache, expected, cfg.repo or libero_hf_repo())
    demos = 0
    for f in files:   # a truncated or foreign file stops here, with its name
        with DemoFile(f) as df:
            demos += len(df)
    folder = Path(cfg.data) if cfg.data else demos_dir(suite.name, cfg.artifacts)
    linked = link_into(files, folder)
    print(f"download: {len(files)} official {suite.libero_name} files ({demos} demos) in {cache / suite.libero_name}, "
          f"linked into {folder}")
    return linked


def main(argv: list[str] | None = None) -> None:
    run(parse(DownloadConfig, argv, prog="make download"))
