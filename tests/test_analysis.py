"""make analyze: view invariance of embeddings, with statistics that can tell invariance from collapse."""
import json

import numpy as np
import pytest

from conftest import train_run
from pipeline.analyze import AnalyzeConfig, analyze, select_frames
from pipeline.stats import invariance, mean_ci
from policy.checkpoint import load_checkpoint
from formats.demos import DemoFile, list_demo_files
from sims.suites import get_task


def test_invariance_statistics_separate_invariant_random_and_collapsed_encoders():
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(40, 16))
    same = invariance(ref, ref)
    assert same["cosine"] == pytest.approx(1.0) and same["l2"] == pytest.approx(0.0) and same["ratio"] == 0.0
    noisy = invariance(ref, ref + 0.2 * rng.normal(size=ref.shape))
    assert 0.9 < noisy["cosine"] < 1.0 and 0.05 < noisy["ratio"] < 0.3
    assert noisy["ratio_ci"][0] < noisy["ratio"] < noisy["ratio_ci"][1]
    unrelated = invariance(ref, rng.normal(size=ref.shape))     # the view scrambles the embedding
    assert abs(unrelated["cosine"]) < 0.2 and 0.8 < unrelated["ratio"] < 1.2
    # An encoder that maps every frame to one point has cosine 1 and L2 0, but it is not invariant:
    collapsed = invariance(np.ones((40, 16)), np.ones((40, 16)))
    assert collapsed["cosine"] == pytest.approx(1.0) and collapsed["collapsed"] and collapsed["ratio"] is None
    # Nearly collapsed (a constant plus tiny noise per frame and view): the ratio says "not invariant".
    near = invariance(1 + 1e-3 * rng.normal(size=ref.shape), 1 + 1e-3 * rng.normal(size=ref.shape))
    assert near["cosine"] > 0.999 and near["ratio"] > 0.8


def test_mean_ci_uses_the_t_quantile():
    m, lo, hi = mean_ci([1.0, 2.0, 3.0])
    assert m == 2.0 and hi - m == pytest.approx(4.303 * 1.0 / np.sqrt(3), rel=1e-3)


def test_frames_are_spread_over_demos_and_time(cache_demo_dir):
    task = get_task("object", 0)
    files = {task.name: list_demo_files(cache_demo_dir)[0]}
    frames = select_frames(files, [task], 12, seed=0)
    assert len(frames) == 12
    assert len({f.demo for f in frames}) == 6                  # every one of the six demos, twice each
    for demo in {f.demo for f in frames}:
        ts = sorted(f.t for f in frames if f.demo == demo)
        assert len(ts) == 2 and ts[0] != ts[1]                 # two different time bins
    assert select_frames(files, [task], 12, seed=0) == frames
    assert select_frames(files, [task], 12, seed=1) != frames


def test_rendered_training_view_frames_are_the_demos_own_frames(cache_demo_dir):
    """The reference row of every analysis (cosine 1 at the original view) is the embedding of the frames
    re-rendered from the stored states: they must be the frames the demo recorded, exactly, or the
    reference is not the policy's training input. The moved view must change the agentview only."""
    from pipeline.analyze import render_frames
    from sims.views import resolve_views
    task = get_task("object", 0)
    files = {task.name: list_demo_files(cache_demo_dir)[0]}
    frames = select_frames(files, [task], 6, seed=0)
    r = render_frames("object", frames, resolve_views("original,unseen_left", "libero"), progress=False)
    with DemoFile(files[task.name]) as df:
        demos = {f.demo: df.demo(f.demo) for f in frames}
    for i, f in enumerate(frames):
        d = demos[f.demo]
        assert np.array_equal(r.agentview["original"][i], d.agentview[f.t]), f
        assert np.array_equal(r.wrist[i], d.wrist[f.t]), f
        assert np.allclose(r.proprio[i], d.proprio[f.t], atol=1e-6), f
        assert np.abs(r.agentview["unseen_left"][i].astype(int) - d.agentview[f.t]).mean() > 5, f


def test_analyze_gives_cosine_one_at_the_training_view_and_less_at_a_moved_view(tiny_ckpt, cache_demo_dir, tmp_path):
    out = analyze(AnalyzeConfig(suite="object", ckpt=str(tiny_ckpt), data=str(cache_demo_dir), frames=6,
                                views="original,unseen_left", tsne=True, batch=4, artifacts=str(tmp_path)),
                  progress=False)
    result = json.loads((out / "analysis.json").read_text())
    runs = result["runs"]
    layers = load_checkpoint(tiny_ckpt)["layers"]           # the reference: the policy's own backbone layers
    assert set(runs) == {"tiny", *(f"backbone:random-s0:layer{k}" for k in layers)} and len(layers) == 4
    for run, r in runs.items():
        assert r["views"]["original"]["cosine"] == pytest.approx(1.0, abs=1e-6), run
        assert r["views"]["original"]["ratio"] == pytest.approx(0.0, abs=1e-6), run
        moved = r["views"]["unseen_left"]
        assert moved["cosine"] < 1 - 1e-4 and moved["l2"] > 1e-3 and moved["ratio"] > 0, run
        assert moved["cosine_ci"][0] <= moved["cosine"] <= moved["cosine_ci"][1]
    assert result["meta"]["random_weights"] and result["meta"]["frames"] == 6
    assert runs["tiny"]["kind"] == "policy" and runs["tiny"]["policy"] == "geoaware"
    md = (out / "results.md").read_text()
    assert "Random backbone weights" in md and "| tiny |" in md
    assert (out / "tsne.png").stat().st_size > 0 and (out / "similarity.png").stat().st_size > 0
    assert result["meta"]["timing"]["render_s_per_frame_view"] > 0


def test_analyze_refuses_what_it_cannot_embed(tiny_ckpt, cache_demo_dir, tmp_path):
    with pytest.raises(ValueError, match="nothing to analyze"):
        analyze(AnalyzeConfig(suite="object", data=str(cache_demo_dir), artifacts=str(tmp_path)), progress=False)
    with pytest.raises(ValueError, match="trained on suite 'object', not 'spatial'"):
        analyze(AnalyzeConfig(suite="spatial", ckpt=str(tiny_ckpt), data=str(cache_demo_dir)), progress=False)
    with pytest.raises(ValueError, match="frames must be >= 2"):
        analyze(AnalyzeConfig(suite="object", ckpt=str(tiny_ckpt), data=str(cache_demo_dir), frames=1,
                              artifacts=str(tmp_path)), progress=False)


@pytest.fixture(scope="module")
def baseline_ckpts(cache_demo_dir, tmp_path_factory):
    """2-step BAKU and Evo-0 runs on one store of vggt-tiny tokens plus 64 px frames of the six demos."""
    from pipeline.features import FeaturesConfig, run
    root = tmp_path_factory.mktemp("baselines")
    store = run(FeaturesConfig(suite="object", data=str(cache_demo_dir), backbone="vggt-tiny", out=str(root / "s.zarr"),
                               batch=5, images=True, policy_image_size=64), progress=False).path
    return {p: train_run(store, root / p, policy=p, steps=2, batch=4, val_every=100, ckpt_every=100, threads=2)
            for p in ("baku", "evo0")}


def test_analyze_embeds_baku_and_evo0_with_cosine_one_at_the_training_view(baseline_ckpts, cache_demo_dir, tmp_path):
    """BAKU's and Evo-0's encoder outputs (the per-view vector the trunk receives): cosine 1 against
    themselves at the training view, < 1 at a moved view; the report shows analysis.json's cells."""
    from pipeline.report import ReportConfig, report
    from pipeline.results import invariance_cell
    ckpt = ",".join(str(baseline_ckpts[p]) for p in ("baku", "evo0"))
    out = analyze(AnalyzeConfig(suite="object", ckpt=ckpt, data=str(cache_demo_dir), frames=6, views="original,level5b",
                                reference="none", tsne=False, batch=4, artifacts=str(tmp_path)), progress=False)
    result = json.loads((out / "analysis.json").read_text())
    runs = result["runs"]
    assert set(runs) == {"baku", "evo0"}
    assert runs["baku"]["policy"] == "baku" and runs["baku"]["inputs"] == ["images"] and runs["baku"]["backbone"] is None
    assert runs["evo0"]["policy"] == "evo0" and runs["evo0"]["inputs"] == ["images", "tokens"]
    assert runs["evo0"]["backbone"] == "random:vggt-tiny:0"
    for run, r in runs.items():
        assert r["views"]["original"]["cosine"] == pytest.approx(1.0, abs=1e-6), run
        assert r["views"]["original"]["l2"] == pytest.approx(0.0, abs=1e-3), run
        moved = r["views"]["level5b"]
        assert moved["cosine"] < 1 - 1e-4 and moved["l2"] > 1e-3, run
        assert moved["cosine_ci"][0] <= moved["cosine"] <= moved["cosine_ci"][1], run
    md = (report(ReportConfig(runs=str(out), out=str(tmp_path / "rep"), artifacts=str(tmp_path))) / "report.md").read_text()
    for run, backbone in (("baku", "none (raw frames)"), ("evo0", "vggt-tiny (random weights, seed 0)")):
        stats = runs[run]["views"]["level5b"]
        cells = f"| {run} | {backbone} | {invariance_cell(stats, 'cosine')} / {invariance_cell(stats, 'ratio')} |"
        assert cells in md, (cells, md)
