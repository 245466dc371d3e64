"""Install CALVIN's simulator (mees/calvin_env) into the virtualenv, and find it at run time.

    python -m sims.calvin.install [--src DIR] [--dest DIR] [--if-available] [--force]

What it does (idempotent: a second run with the same source is a no-op):

1. copies `--src` (default: `shared/third_party/calvin_env` beside or inside the repository) to
   `--dest` (default: `<venv>/calvin_env`), without `.git`, `*.egg-info`, `__pycache__`, with write
   bits (the source is read-only in CI), through a temporary folder renamed into place;
2. copies the three CALVIN files the wrapper needs from mees/calvin (`new_playtable_tasks.yaml`, the
   task oracle; `new_playtable.yaml` and `new_playtable_validation.yaml`, the language annotations)
   from `<src>/../calvin/calvin_models/conf/...` into `<dest>/calvin/`;
3. puts `<dest>` on `sys.path` with a `calvin_env.pth` file in site-packages (no `pip install -e`:
   upstream's setup.py declares `opencv-python`, which must never be installed next to
   `opencv-python-headless`, and an egg-link would record that requirement for `pip check`);
4. writes `<dest>/INSTALL.json`: source, upstream commit, content hash, absolute `data_path`.

Dependencies come from PyPI through requirements.txt (pybullet, hydra-core, omegaconf,
numpy-quaternion, gym, gitpython); this script installs none.

At run time `locate()` finds the installation: `$CALVIN_ENV` (a user's own clone of calvin_env:
the folder holding `calvin_env/`, `conf/`, `data/`) first, else the copy installed here. `require()`
is what the environment calls: it raises `CalvinNotInstalled` with a one-line fix when nothing is found.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import sysconfig
from dataclasses import dataclass
from pathlib import Path

from common.files import atomic_path, write_text

ROOT = Path(__file__).resolve().parents[2]   # the repository (this file: sims/calvin/install.py)
UPSTREAM_COMMIT = "797142c"          # mees/calvin_env commit of shared/third_party/calvin_env
STAMP = "INSTALL.json"
PTH_NAME = "calvin_env.pth"
IGNORE = shutil.ignore_patterns(".git", "*.egg-info", "__pycache__", "*.pyc")

# (name inside <dest>/calvin/, path inside a mees/calvin checkout)
CALVIN_FILES = {
    "new_playtable_tasks.yaml": "calvin_models/conf/callbacks/rollout/tasks/new_playtable_tasks.yaml",
    "new_playtable.yaml": "calvin_models/conf/annotations/new_playtable.yaml",
    "new_playtable_validation.yaml": "calvin_models/conf/annotations/new_playtable_validation.yaml",
}
INSTALL_HINT = ("run `python -m sims.calvin.install` (part of `make setup`), or set CALVIN_ENV to a clone "
                "of mees/calvin_env with its data/")


class CalvinNotInstalled(RuntimeError):
    """calvin_env (or one of its dependencies) cannot be found."""


@dataclass(frozen=True)
class CalvinPaths:
    root: Path                 # holds calvin_env/ (the package), conf/, data/
    tasks_yaml: Path           # the task oracle config (new_playtable_tasks.yaml)
    annotations_yaml: Path | None       # training annotations (new_playtable.yaml), if found
    val_annotations_yaml: Path | None   # validation annotations: one instruction per task

    @property
    def conf(self) -> Path:
        return self.root / "conf"

    @property
    def data(self) -> Path:
        return self.root / "data"


# ---- locating ---------------------------------------------------------------------------------
def default_src() -> Path | None:
    for cand in (ROOT.parent / "shared" / "third_party" / "calvin_env", ROOT / "shared" / "third_party" / "calvin_env"):
        if (cand / "calvin_env" / "__init__.py").is_file():
            return cand
    return None


def default_dest() -> Path:
    return Path(sys.prefix) / "calvin_env"


def _is_root(path: Path) -> bool:
    return (path / "calvin_env" / "__init__.py").is_file() and (path / "conf").is_dir() and (path / "data").is_dir()


def _find_calvin_file(root: Path, name: str) -> Path | None:
    rel = CALVIN_FILES[name]
    candidates = [root / "calvin" / name,            # our copy
                  root.parent / "calvin" / rel,      # shared/third_party layout: calvin_env/ beside calvin/
                  root.parent / rel]                 # a mees/calvin clone with calvin_env as its submodule
    if name == "new_playtable_tasks.yaml":
        candidates.append(root / "conf" / "tasks" / name)  # calvin_env ships the same oracle config
    return next((c for c in candidates if c.is_file()), None)


def locate() -> CalvinPaths | None:
    """The calvin_env installation this process uses (and importable), or None."""
    override = os.environ.get("CALVIN_ENV")
    if override:
        root = Path(override).expanduser().resolve()
        if not _is_root(root):
            return None
    else:
        root = None
        for entry in sys.path:  # without importing calvin_env (its import pulls in gym, hydra, git)
            if entry and _is_root(Path(entry)):
                root = Path(entry).resolve()
                break
        if root is None and _is_root(default_dest()):
            root = default_dest().resolve()
        if root is None:
            return None
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    tasks = _find_calvin_file(root, "new_playtable_tasks.yaml")
    if tasks is None:
        return None
    return CalvinPaths(root, tasks, _find_calvin_file(root, "new_playtable.yaml"),
                       _find_calvin_file(root, "new_playtable_validation.yaml"))


def require() -> CalvinPaths:
    """`locate()`, checked: raises CalvinNotInstalled with a one-line fix when anything is missing."""
    paths = locate()
    if paths is None:
        where = f"CALVIN_ENV={os.environ['CALVIN_ENV']} is not a calvin_env checkout with conf/ and data/" \
            if os.environ.get("CALVIN_ENV") else "calvin_env is not installed"
        raise CalvinNotInstalled(f"{where}: {INSTALL_HINT}")
    if paths.val_annotations_yaml is None:
        raise CalvinNotInstalled(f"CALVIN's new_playtable_validation.yaml not found near {paths.root}: {INSTALL_HINT}")
    missing = [m for m in ("pybullet", "hydra", "omegaconf", "quaternion", "gym", "git", "scipy", "cv2")
               if _missing(m)]
    if missing:
        raise CalvinNotInstalled(f"calvin_env's dependencies are missing ({', '.join(missing)}): "
                                 "run `pip install -r requirements.txt` (or `make setup`)")
    return paths


def _missing(module: str) -> bool:
    import importlib.util
    return importlib.util.find_spec(module) is None


# ---- installing -------------------------------------------------------------------------------
def tree_hash(*folders: Path) -> str:
    """sha256 over relative paths and contents of every file (what decides whether to re-copy)."""
    h = hashlib.sha256()
    for folder in folders:
        for path in sorted(p for p in folder.rglob("*") if p.is_file()):
            rel = path.relative_to(folder).as_posix()
            if any(part in (".git", "__pycache__") or part.endswith(".egg-info") for part in rel.split("/")):
                continue
            h.update(rel.encode() + b"\0")
            h.update(hashlib.sha256(path.read_bytes()).digest())
    return h.hexdigest()


def _make_writable(folder: Path) -> None:
    for dirpath, dirnames, filenames in os.walk(folder):
        os.chmod(dirpath, 0o755)
        for f in filenames:
            p = os.path.join(dirpath, f)
            if not os.path.islink(p):
                os.chmod(p, 0o644)


def _site_packages() -> Path:
    return Path(sysconfig.get_paths()["purelib"])


def install(src: Path, dest: Path, force: bool = False, calvin_src: Path | None = None, write_pth: bool = True) -> Path:
    """Copy calvin_env (+ CALVIN's task and annotation files) to `dest`; put it on sys.path (`write_pth`)."""
    src, dest = src.resolve(), dest.resolve()
    if not _is_root(src):
        raise SystemExit(f"calvin_install: {src} is not a calvin_env checkout (needs calvin_env/, conf/, data/)")
    calvin_src = (calvin_src or src.parent / "calvin").resolve()
    extra = {name: calvin_src / rel for name, rel in CALVIN_FILES.items()}
    absent = [str(p) for p in extra.values() if not p.is_file()]
    if absent:
        raise SystemExit(f"calvin_install: CALVIN files not found: {', '.join(absent)} (pass --calvin-src)")
    digest = tree_hash(src) + ":" + hashlib.sha256(b"".join(p.read_bytes() for p in extra.values())).hexdigest()
    stamp_path = dest / STAMP
    pth = _site_packages() / PTH_NAME
    pth_ok = not write_pth or (pth.is_file() and pth.read_text().strip() == str(dest))
    if not force and stamp_path.is_file() and _is_root(dest) and pth_ok:
        try:
            if json.loads(stamp_path.read_text()).get("hash") == digest:
                print(f"calvin_install: up to date at {dest}")
                return dest
        except json.JSONDecodeError:
            pass

    old = dest.with_name(f".{dest.name}.{os.getpid()}.old")   # the install being replaced, removed after
    shutil.rmtree(old, ignore_errors=True)
    try:
        with atomic_path(dest) as staged:   # the whole tree appears at once (its stamp last written)
            shutil.copytree(src, staged, ignore=IGNORE, symlinks=False)
            (staged / "calvin").mkdir()
            for name, path in extra.items():
                shutil.copyfile(path, staged / "calvin" / name)
            _make_writable(staged)
            (staged / STAMP).write_text(json.dumps({
                "source": str(src), "calvin_source": str(calvin_src), "upstream_commit": UPSTREAM_COMMIT,
                "hash": digest, "data_path": str(dest / "data"),
            }, indent=1) + "\n")
            if dest.exists():   # a folder is not renamed onto a non-empty one: move the old install aside
                dest.rename(old)
    finally:
        shutil.rmtree(old, ignore_errors=True)
    if write_pth:
        write_text(pth, str(dest) + "\n")
    print(f"calvin_install: calvin_env {UPSTREAM_COMMIT} installed at {dest}"
          + (f" (on sys.path through {pth})" if write_pth else ""))
    return dest


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sims.calvin.install", description=__doc__.split("\n\n")[0])
    ap.add_argument("--src", type=Path, default=None,
                    help="calvin_env checkout with data/ (default: shared/third_party/calvin_env)")
    ap.add_argument("--calvin-src", type=Path, default=None, help="mees/calvin files (default: <src>/../calvin)")
    ap.add_argument("--dest", type=Path, default=None, help="where the copy goes (default: <venv>/calvin_env)")
    ap.add_argument("--if-available", action="store_true", help="exit 0 with a note when the source is absent")
    ap.add_argument("--force", action="store_true", help="copy again even when up to date")
    args = ap.parse_args(argv)
    src = args.src or default_src()
    if src is None or not Path(src).exists():
        msg = (f"calvin_install: calvin_env source not found ({src or 'shared/third_party/calvin_env'}); "
               "CALVIN stays uninstalled")
        if args.if_available:
            print(msg)
            return 0
        raise SystemExit(msg)
    install(Path(src), args.dest or default_dest(), force=args.force, calvin_src=args.calvin_src)
    return 0


if __name__ == "__main__":
    sys.exit(main())
