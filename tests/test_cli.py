"""Stage commands: `make render` end to end on a recorded demo, and one-line errors for bad input."""
import importlib
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from pipeline.__main__ import STAGES
from pipeline.paths import REPO_ROOT
from formats.demos import DemoFile, view_path


def run(*args, env=None):
    return subprocess.run([sys.executable, "-m", "pipeline", *args], cwd=REPO_ROOT, capture_output=True,
                          text=True, env={**os.environ, **(env or {})}, timeout=600)


def test_render_writes_views_next_to_the_demos_and_is_resumable(demo_file, env):
    from pipeline.render import main
    main(["--suite", "object", "--views", "unseen_left,yaw=-20,elev=5", "--data", str(demo_file.parent)])
    out = view_path(demo_file, "unseen_left")
    out2 = view_path(demo_file, "yaw=-20,elev=5")
    assert out.parent.parent == demo_file.parent / "views"
    with h5py.File(out) as f, DemoFile(demo_file) as src:
        assert f["data"].attrs["view"] == "unseen_left"
        assert sorted(f["data"].keys()) == ["demo_0", "demo_1"]
        imgs = f["data/demo_0/obs/agentview_rgb"][()][:, ::-1]  # stored OpenGL-style like the source
        orig = src.demo(0).agentview
        assert imgs.shape == orig.shape == (12, 128, 128, 3)
        assert np.abs(imgs.astype(int) - orig).mean() > 10  # a different viewpoint
        assert f["data"].attrs["camera_K"].shape == (3, 3)
    # the frames are the simulator's at that view, in both demos (not another view, not the flip undone twice)
    for path, view in ((out, "unseen_left"), (out2, "yaw=-20,elev=5")):
        env.set_view(view)
        with h5py.File(path) as f, DemoFile(demo_file) as src:
            for k in ("demo_0", "demo_1"):
                states, imgs = src.demo(k).states, f[f"data/{k}/obs/agentview_rgb"][()][:, ::-1]
                for t in (0, len(states) // 2, len(states) - 1):
                    assert np.array_equal(imgs[t], env.render_camera(states[t])), (view, k, t)
    with h5py.File(out) as a, h5py.File(out2) as b:                                   # two different views
        assert np.abs(b["data/demo_0/obs/agentview_rgb"][()].astype(int) - a["data/demo_0/obs/agentview_rgb"][()]).mean() > 5
    mtime = out.stat().st_mtime_ns
    main(["--suite", "object", "--views", "unseen_left", "--data", str(demo_file.parent)])
    assert out.stat().st_mtime_ns == mtime  # finished files are not redone


@pytest.mark.parametrize("args,needle", [
    (["render", "--suite", "nope"], "error: unknown suite 'nope'; valid: spatial, object, goal, long, 90"),
    (["render", "--suite", "object", "--views", "sideways", "--data", "{demos}"], "error: unknown view 'sideways'; valid: original"),
    (["render", "--suite", "object", "--tasks", "12", "--data", "{demos}"], "error: task index 12 out of range"),
    (["render", "--suite", "object", "--data", "/nonexistent/dir"], "error: demo folder /nonexistent/dir does not exist"),
    (["frobnicate"], "error: unknown stage 'frobnicate'"),
    (["demos", "--suite", "object", "--tasks", "0", "--n", "0"], "error: --n must be at least 1"),
    (["demos", "--suite", "object", "--tasks", "0", "--placement", "wide", "--n", "40000"],
     "error: --max-tries: demo placement seeds must stay below 100000 (evaluation seeds start there)"),
    (["demos", "--suite", "object", "--placement", "scattered"], "error: unknown placement 'scattered'; valid: fixed, sampled, wide"),
    (["coverage", "--suite", "object", "--placement", "scattered"], "error: unknown placement 'scattered'; valid: fixed, sampled, wide"),
    (["eval", "--suite", "object", "--placement", "scattered"], "error: unknown placement 'scattered'; valid: fixed, sampled, wide"),
    (["eval", "--suite", "object", "--ablate", "blur:agentview"],
     "error: unknown ablation 'blur:agentview'; valid: zero:agentview, zero:wrist, shuffle:agentview, shuffle:wrist (or none)"),
])
def test_bad_input_gives_one_line_error_and_nonzero_exit(args, needle, demo_file):
    args = [a.replace("{demos}", str(demo_file.parent)) for a in args]
    r = run(*args)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and needle in lines[0], r.stderr


def test_dataclass_flags_get_their_annotated_types():
    from dataclasses import dataclass
    from pipeline.config import parse

    @dataclass
    class C:
        a: int = 1
        b: int | None = None
        c: float = 0.5
        d: bool = False
        e: str | None = None

    c = parse(C, ["--a", "3", "--b", "7", "--c", "2.5", "--d", "1", "--e", "x"])
    assert (c.a, c.b, c.c, c.d, c.e) == (3, 7, 2.5, True, "x")
    assert isinstance(c.b, int)
    assert parse(C, []).b is None
    with pytest.raises(SystemExit):
        parse(C, ["--b", "seven"])


@pytest.mark.parametrize("stage", sorted(STAGES))
def test_every_stage_help_lists_its_options(stage, capsys):
    """`python -m pipeline <stage> --help` exits 0 with the usage and each option's help, a '%' in a help
    text included (argparse %-formats help strings: learn-check's '30% of ...' once crashed it)."""
    with pytest.raises(SystemExit) as e:
        importlib.import_module(STAGES[stage][0]).main(["--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0
    assert out.startswith("usage: make ") and "--" in out and "(default: " in out


def test_artifact_paths_keep_the_layout(tmp_path):
    """pipeline/paths.py: the folders the stages used to build by hand, unchanged."""
    from pipeline import paths
    root = tmp_path.resolve()
    assert paths.store_path("object", "x", root) == root / "features" / "object" / "x.zarr"
    assert paths.store_path("object", "x.zarr", root) == root / "features" / "object" / "x.zarr"
    assert paths.demo_parts_dir(root / "demos" / "object", "t") == root / "demos" / "object" / ".parts" / "t"
    assert paths.analysis_root(root) == root / "analysis"
    assert paths.analysis_dir("object", "n", root) == root / "analysis" / "object" / "n"
    assert paths.downloads_dir("libero", root) == root / "downloads" / "libero"
