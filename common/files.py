"""File-writing conventions every layer uses: nothing half-written, one content hash.

Writers produce a file under a temporary name next to the target and rename it into place only once
it is complete (`os.replace` is atomic on one file system), so a reader or a rerun never sees a torn
file and an interrupted writer leaves at most a `*.tmp` that the next run overwrites.

    with atomic_path(out) as tmp:      # any writer: h5py, torch.save, savefig, zarr ...
        write_something(tmp)
    write_text(path, text)             # the common cases
    write_json(path, obj)
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path


def temp_name(path: Path) -> Path:
    """`<dir>/.<name>.<pid>.tmp<suffix>`: same folder (same file system), hidden, unique per process, and
    ending in the target's suffix so writers that pick a format by extension (matplotlib, cv2) still do."""
    return path.with_name(f".{path.name}.{os.getpid()}.tmp{path.suffix}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path to write; rename it onto `path` if the block succeeds, remove it if not.
    Works for files and for folders (a zarr store)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_name(path)
    _remove(tmp)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        _remove(tmp)


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        p.unlink(missing_ok=True)


def write_text(path: str | os.PathLike, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json(path: str | os.PathLike, obj, indent: int | None = 1) -> Path:
    return write_text(path, json.dumps(obj, indent=indent))


def sha256_file(path: str | os.PathLike, use_cache: bool = True) -> str:
    """Hex sha256 of a file, streamed in 8 MiB blocks. With `use_cache`, the digest is kept in a
    `<path>.sha256` sidecar keyed on size and mtime, so re-hashing an unchanged multi-GB file is free
    (a read-only folder just means recomputing)."""
    path = Path(path)
    stat = path.stat()
    sidecar = path.with_name(path.name + ".sha256")
    key = {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns}
    if use_cache and sidecar.is_file():
        try:
            cached = json.loads(sidecar.read_text())
            if all(cached.get(k) == v for k, v in key.items()) and len(cached.get("sha256", "")) == 64:
                return cached["sha256"]
        except (OSError, ValueError):
            pass
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(8 << 20):
            digest.update(chunk)
    hexdigest = digest.hexdigest()
    if use_cache:
        try:
            write_json(sidecar, {"sha256": hexdigest, **key}, indent=None)
        except OSError:
            pass
    return hexdigest


def file_stats(path: str | os.PathLike) -> list[int]:
    """[size, mtime_ns]: a cheap identity of a file's content, to skip work on unchanged inputs."""
    st = Path(path).stat()
    return [st.st_size, st.st_mtime_ns]


def pyplot():
    """matplotlib.pyplot on the headless Agg backend (imported when a plot is drawn, not before)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path: str | os.PathLike, dpi: int = 110) -> Path:
    """Write a matplotlib figure atomically (temp name, then rename) and close it."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi)
    pyplot().close(fig)
    return Path(path)
