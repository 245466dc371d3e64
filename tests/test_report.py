"""make report: the paper's tables from eval.json files, numbers recomputed, missing cells '-'."""
import json

import pytest

from pipeline.report import ReportConfig, report
from pipeline.results import rate_cell
from pipeline.stats import paired_difference
from sims.libero.env import LiberoEnv


INPUTS = {"geoaware": ["tokens"], "baku": ["images"], "evo0": ["images", "tokens"], "blind": [], "state": ["state"]}
REAL = "sha256:" + "ab" * 32        # a pretrained backbone's weights id, as eval.json records it


def write_eval(path, suite, policy, head, outcomes, layers=None, view_independent=False, random=True, backbone=None,
               **meta):
    """outcomes: {view: [bool, ...]} -> an eval.json as make eval writes it (meta.backbone: the weights id
    of a token policy's backbone, `random:vggt-tiny:0` with random weights, else a sha256)."""
    episodes = {}
    for view, results in outcomes.items():
        for i, ok in enumerate(results):
            episodes[f"task_a|{view}|{i}"] = {"task": "task_a", "view": view, "episode": i, "success": ok,
                                              "steps": 10, "failure": None if ok else "step limit"}
    tokens = "tokens" in INPUTS.get(policy, ["tokens"])
    if backbone is None and tokens:
        backbone = "random:vggt-tiny:0" if random else REAL
    m = {"suite": suite, "run": path.parent.parent.parent.name, "policy": policy, "head": head,
         "random_weights": random and tokens, "view_independent": view_independent, "placement": "fixed",
         "views": list(outcomes), "ckpt": str(path.parent / "missing.pt"), "inputs": INPUTS.get(policy, ["tokens"]),
         "backbone": backbone, "layers": layers if tokens else None, **meta}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"meta": m, "episodes": episodes}))


def ok(k, n):
    return [True] * k + [False] * (n - k)


@pytest.fixture()
def runs(tmp_path):
    r = tmp_path / "runs"
    write_eval(r / "geo_a/eval/all/eval.json", "object", "geoaware", "mlp",
               {"original": ok(7, 10), "unseen_left": ok(3, 10), "unseen_right": ok(5, 10),
                "level1a": ok(6, 10), "level5b": ok(1, 10)}, layers=[4, 11, 17, 23])
    write_eval(r / "geo_b/eval/all/eval.json", "object", "geoaware", "mlp",
               {"original": ok(9, 10), "unseen_left": ok(8, 10)}, layers=[20, 21, 22, 23])
    write_eval(r / "baku/eval/orig/eval.json", "object", "baku", "mlp", {"original": ok(10, 10)})
    write_eval(r / "blind/eval/all/eval.json", "object", "blind", "mlp", {"original": ok(4, 10)}, view_independent=True)
    write_eval(r / "geo_a/eval/ablate/eval.json", "object", "geoaware", "mlp", {"original": ok(2, 10)},
               layers=[4, 11, 17, 23], ablate="zero:agentview")
    return r


def section(md, heading):
    """The text from `heading` (a line starting with it) to the next heading."""
    start = md.index(heading)
    end = md.find("\n#", start + 1)
    return md[start:] if end < 0 else md[start:end]


def row(md, name, heading):
    """The cells after the name of the row named exactly `name` in the table under `heading`."""
    lines = [x for x in section(md, heading).splitlines() if x.startswith("|")]
    found = [c for c in ([c.strip() for c in x.strip("|").split("|")] for x in lines) if c[0] == name]
    assert len(found) == 1, (name, heading, lines)
    return found[0][1:]


def test_report_tables_recompute_every_cell_and_leave_missing_cells_empty(runs, tmp_path):
    out = report(ReportConfig(runs=str(runs / "*"), out=str(tmp_path / "rep"), artifacts=str(tmp_path)))
    md = (out / "report.md").read_text()
    t1 = "### Table 1"
    tiny = "vggt-tiny (random weights, seed 0)"
    # two GeoAware runs with different backbone layers are two rows, never pooled
    assert row(md, "GeoAware BAKU, layers 4,11,17,23 [random weights]", t1) == [tiny, rate_cell(7, 10), rate_cell(8, 20)]
    assert row(md, "GeoAware BAKU, layers 20-23 [random weights]", t1) == [tiny, rate_cell(9, 10), rate_cell(8, 10)]
    assert "pooled" not in section(md, t1)
    baku = row(md, "BAKU", t1)
    assert baku == ["none (raw frames)", "100% (10/10, 72-100)", "-"]   # never evaluated on unseen views: '-'
    blind = row(md, "blind control (no image)", t1)                   # evaluated once, holds for every view
    assert blind == ["none (no image)", "40% (4/10, 17-69)*", "40% (4/10, 17-69)*"]   # Wilson 0.168-0.687
    # per-view table: a view one run lacks stays '-' for that row
    per_view = row(md, "BAKU", "### object, every view")
    assert per_view == ["none (raw frames)", rate_cell(10, 10), "-", "-"]
    # layer ablation rows, by backbone layers, with the blind control as a row
    abl = "### Layer ablation, object - LIBERO's fixed init states: GeoAware BAKU, backbone " + tiny
    assert row(md, "layers 4,11,17,23", abl) == [rate_cell(7, 10), rate_cell(8, 20)]
    assert row(md, "layers 20-23", abl) == [rate_cell(9, 10), rate_cell(8, 10)]
    assert row(md, "blind control (no image)", abl) == [rate_cell(4, 10) + "*", rate_cell(4, 10) + "*"]
    # camera-shift levels: level 0 is the original view; unevaluated levels '-'
    lv = row(md, "GeoAware BAKU, layers 4,11,17,23 [random weights]", "### Success per camera-shift level, object - LIBERO's")
    assert lv[0] == tiny and lv[1] == rate_cell(7, 10) and lv[2] == rate_cell(6, 10) and lv[3] == "-" and lv[6] == rate_cell(1, 10)
    # the ablated evaluation is its own row, not pooled into the policy's
    abl_row = row(md, "GeoAware BAKU, layers 4,11,17,23 [random weights] [zero:agentview]", "### Evaluation-time ablations")
    assert abl_row[2] == rate_cell(2, 10)
    d, lo, hi = paired_difference(ok(2, 10), ok(7, 10))                 # against geo_a unablated, same 10 episodes
    assert abl_row[4] == f"{100 * d:+.0f} ({100 * lo:+.0f} to {100 * hi:+.0f}, 10 pairs)" and abl_row[4].startswith("-50 (")
    assert abl_row[5] == "-"                                           # no unseen episode was ablated
    assert "random-weight backbone" in md
    for f in ("report.html", "table1.png", "levels.png"):
        assert (out / f).stat().st_size > 0
    assert "<table>" in (out / "report.html").read_text()


@pytest.fixture()
def grid(tmp_path):
    """The paper plan and the layer ablation of one suite side by side: two heads, two placements, three
    layer presets, random and pretrained weights, two seeds of one preset, the blind control per placement."""
    r = tmp_path / "runs"
    even4, last4, all24 = [4, 11, 17, 23], [20, 21, 22, 23], list(range(24))
    write_eval(r / "paper_mlp_s0/eval/a/eval.json", "object", "geoaware", "mlp",
               {"original": ok(9, 10), "unseen_left": ok(8, 10), "level1a": ok(7, 10), "level5b": ok(3, 10)}, layers=even4)
    write_eval(r / "paper_mlp_s1/eval/a/eval.json", "object", "geoaware", "mlp",
               {"original": ok(7, 10), "unseen_left": ok(6, 10)}, layers=even4)
    write_eval(r / "paper_vq/eval/a/eval.json", "object", "geoaware", "vqbet",
               {"original": ok(1, 10), "unseen_left": ok(0, 10)}, layers=even4)
    write_eval(r / "layers_last4/eval/a/eval.json", "object", "geoaware", "mlp",
               {"original": ok(5, 10), "unseen_left": ok(4, 10)}, layers=last4)
    write_eval(r / "layers_all/eval/a/eval.json", "object", "geoaware", "mlp",
               {"original": ok(2, 10), "unseen_left": ok(3, 10)}, layers=all24)
    write_eval(r / "layers_vq_last4/eval/a/eval.json", "object", "geoaware", "vqbet",
               {"original": ok(2, 10), "unseen_left": ok(2, 10)}, layers=last4)
    write_eval(r / "real_mlp/eval/a/eval.json", "object", "geoaware", "mlp",
               {"original": ok(6, 10), "unseen_left": ok(5, 10)}, layers=even4, random=False)
    write_eval(r / "blind/eval/a/eval.json", "object", "blind", "mlp", {"original": ok(9, 10)}, view_independent=True)
    write_eval(r / "wide_last4/eval/a/eval.json", "object", "geoaware", "mlp",
               {"original": ok(0, 10), "unseen_left": ok(1, 10)}, layers=last4, placement="wide")
    write_eval(r / "wide_even4/eval/a/eval.json", "object", "geoaware", "mlp",
               {"original": ok(3, 10), "unseen_left": ok(2, 10), "level1a": ok(2, 10), "level3b": ok(1, 10)},
               layers=even4, placement="wide")
    write_eval(r / "wide_blind/eval/a/eval.json", "object", "blind", "mlp", {"original": ok(4, 10)},
               view_independent=True, placement="wide")
    return r


def test_report_keeps_heads_placements_layers_and_weights_apart(grid, tmp_path):
    md = (report(ReportConfig(runs=str(grid / "*"), out=str(tmp_path / "rep"), artifacts=str(tmp_path))) / "report.md").read_text()
    tiny, real = "vggt-tiny (random weights, seed 0)", "vggt-1b (sha256:abababababab)"
    fixed, wide = "### Table 1 - LIBERO's fixed init states", "### Table 1 - wide placements"
    # Table 1, fixed placements: one row per policy, head, layers and weights; the two seeds of one preset pool
    assert row(md, "GeoAware BAKU, layers 4,11,17,23 [random weights] (2 runs pooled)", fixed) == [
        tiny, rate_cell(9 + 7, 20), rate_cell(8 + 6, 20)]
    assert row(md, "GeoAware BAKU, layers 20-23 [random weights]", fixed) == [tiny, rate_cell(5, 10), rate_cell(4, 10)]
    assert row(md, "GeoAware BAKU, layers 0-23 [random weights]", fixed) == [tiny, rate_cell(2, 10), rate_cell(3, 10)]
    assert row(md, "GeoAware BAKU", fixed) == [real, rate_cell(6, 10), rate_cell(5, 10)]      # pretrained: its own row
    assert row(md, "GeoAware VQ-BeT, layers 4,11,17,23 [random weights]", fixed) == [tiny, rate_cell(1, 10), rate_cell(0, 10)]
    assert row(md, "GeoAware VQ-BeT, layers 20-23 [random weights]", fixed) == [tiny, rate_cell(2, 10), rate_cell(2, 10)]
    assert row(md, "blind control (no image)", fixed) == ["none (no image)", rate_cell(9, 10) + "*", rate_cell(9, 10) + "*"]
    assert len([x for x in section(md, fixed).splitlines() if x.startswith("| ")]) == 1 + 7     # header + 7 rows
    # Table 1, wide placements: nothing of the fixed runs
    assert row(md, "GeoAware BAKU, layers 4,11,17,23 [random weights]", wide) == [tiny, rate_cell(3, 10), rate_cell(2, 10)]
    assert row(md, "GeoAware BAKU, layers 20-23 [random weights]", wide) == [tiny, rate_cell(0, 10), rate_cell(1, 10)]
    assert row(md, "blind control (no image)", wide) == ["none (no image)", rate_cell(4, 10) + "*", rate_cell(4, 10) + "*"]
    assert len([x for x in section(md, wide).splitlines() if x.startswith("| ")]) == 1 + 3
    # the layer ablation: a table per placement, head and weights, with that placement's blind control
    abl = "### Layer ablation, object - "
    assert md.count(abl) == 3                       # fixed MLP, fixed VQ-BeT, wide MLP (pretrained: one preset, no table)
    mlp = f"{abl}LIBERO's fixed init states: GeoAware BAKU, backbone {tiny}"
    assert row(md, "layers 4,11,17,23 (2 runs pooled)", mlp) == [rate_cell(16, 20), rate_cell(14, 20)]  # not + VQ-BeT 1/10
    assert row(md, "layers 20-23", mlp) == [rate_cell(5, 10), rate_cell(4, 10)]
    assert row(md, "layers 0-23", mlp) == [rate_cell(2, 10), rate_cell(3, 10)]
    assert row(md, "blind control (no image)", mlp) == [rate_cell(9, 10) + "*", rate_cell(9, 10) + "*"]
    assert len([x for x in section(md, mlp).splitlines() if x.startswith("| ")]) == 1 + 4
    vq = f"{abl}LIBERO's fixed init states: GeoAware VQ-BeT, backbone {tiny}"
    assert row(md, "layers 4,11,17,23", vq) == [rate_cell(1, 10), rate_cell(0, 10)]
    assert row(md, "layers 20-23", vq) == [rate_cell(2, 10), rate_cell(2, 10)]
    assert row(md, "blind control (no image)", vq) == [rate_cell(9, 10) + "*", rate_cell(9, 10) + "*"]
    wmlp = f"{abl}wide placements (held-out seeds): GeoAware BAKU, backbone {tiny}"
    assert row(md, "layers 4,11,17,23", wmlp) == [rate_cell(3, 10), rate_cell(2, 10)]
    assert row(md, "layers 20-23", wmlp) == [rate_cell(0, 10), rate_cell(1, 10)]
    assert row(md, "blind control (no image)", wmlp) == [rate_cell(4, 10) + "*", rate_cell(4, 10) + "*"]
    assert len([x for x in section(md, wmlp).splitlines() if x.startswith("| ")]) == 1 + 3
    # camera-shift levels per placement: the wide run's levels are not the fixed runs'
    lf = row(md, "GeoAware BAKU, layers 4,11,17,23 [random weights] (2 runs pooled)",
             "### Success per camera-shift level, object - LIBERO's fixed init states")
    assert lf == [tiny, rate_cell(16, 20), rate_cell(7, 10), "-", "-", "-", rate_cell(3, 10)]
    lw = row(md, "GeoAware BAKU, layers 4,11,17,23 [random weights]",
             "### Success per camera-shift level, object - wide placements")
    assert lw == [tiny, rate_cell(3, 10), rate_cell(2, 10), "-", rate_cell(1, 10), "-", "-"]
    assert row(md, "blind control (no image)", "### Success per camera-shift level, object - wide")[1] == rate_cell(4, 10)


def test_report_names_every_backbone_in_the_header_and_per_row(grid, tmp_path):
    write_eval(grid / "baku/eval/a/eval.json", "object", "baku", "mlp", {"original": ok(3, 10)})
    write_eval(grid / "evo0/eval/a/eval.json", "object", "evo0", "mlp", {"original": ok(2, 10)}, layers=[23],
               random=False, backbone="sha256:" + "cd" * 32, config={"backbone": "/weights/my_vggt.safetensors"})
    md = (report(ReportConfig(runs=str(grid / "*"), out=str(tmp_path / "rep"), artifacts=str(tmp_path))) / "report.md").read_text()
    header = md.split("## Success rates")[0]
    backbones = next(x for x in header.splitlines() if x.startswith("Backbones: "))
    for name, n in (("vggt-tiny (random weights, seed 0)", 8), ("vggt-1b (sha256:abababababab)", 1),
                    ("my_vggt.safetensors (sha256:cdcdcdcdcdcd)", 1), ("none (raw frames)", 1), ("none (no image)", 2)):
        assert f"{name}: {n} evaluation(s)" in backbones, (name, backbones)
    fixed = "### Table 1 - LIBERO's fixed init states"
    assert row(md, "BAKU", fixed)[0] == "none (raw frames)"
    assert row(md, "Evo-0 BAKU", fixed)[0] == "my_vggt.safetensors (sha256:cdcdcdcdcdcd)"
    assert row(md, "GeoAware BAKU", fixed)[0] == "vggt-1b (sha256:abababababab)"
    assert "backbone vggt-tiny (random weights, seed 0)" in md        # the layer ablation's heading


def test_report_reads_analysis_json(runs, tmp_path):
    an = tmp_path / "analysis" / "object" / "a"
    an.mkdir(parents=True)
    stats = {"cosine": 0.9, "cosine_ci": [0.88, 0.92], "l2": 0.4, "l2_ci": [0.3, 0.5], "ratio": 0.5, "ratio_ci": [0.4, 0.6]}
    same = {"cosine": 1.0, "cosine_ci": [1.0, 1.0], "l2": 0.0, "l2_ci": [0.0, 0.0], "ratio": 0.0, "ratio_ci": [0.0, 0.0]}
    (an / "analysis.json").write_text(json.dumps({"meta": {
        "suite": "object", "frames": 10, "tasks": ["task_a"], "views": ["original", "unseen_left", "level3a"],
        "reference_view": "original", "random_weights": True}, "runs": {
        "geo": {"kind": "policy", "policy": "geoaware", "inputs": ["tokens"], "backbone": "random:vggt-tiny:0",
                "random_weights": True, "views": {"original": same, "unseen_left": stats}},
        "baku": {"kind": "policy", "policy": "baku", "inputs": ["images"], "backbone": None, "random_weights": False,
                 "views": {"original": same, "unseen_left": {**stats, "cosine": 0.7, "cosine_ci": [0.6, 0.8],
                                                             "collapsed": True, "ratio": None}}},
        "backbone:random-s0:layer3": {"kind": "backbone", "weights": "random:vggt-tiny:0", "layer": 3,
                                      "random_weights": True, "views": {"original": same}}}}))
    out = report(ReportConfig(runs=f"{runs}/* {an}", out=str(tmp_path / "rep"), artifacts=str(tmp_path)))
    md = (out / "report.md").read_text()
    assert "5 evaluation(s), 1 embedding analysis(es)" in md
    head = "### Embedding invariance, object: `analysis/object/a`"
    assert row(md, "geo", head) == ["vggt-tiny (random weights, seed 0)", "0.900 (0.880-0.920) / 0.500 (0.400-0.600)", "- / -"]
    assert row(md, "baku", head) == ["none (raw frames)", "0.700 (0.600-0.800) / collapsed", "- / -"]
    assert row(md, "backbone:random-s0:layer3", head) == ["vggt-tiny (random weights, seed 0)", "- / -", "- / -"]
    assert "`analysis/object/a/analysis.json`" in md.split("## Sources")[1]
    # an analysis alone makes a report too
    md = (report(ReportConfig(runs=str(an), out=str(tmp_path / "rep2"), artifacts=str(tmp_path))) / "report.md").read_text()
    assert "0 evaluation(s), 1 embedding analysis(es)" in md and "vggt-tiny (random weights, seed 0): 1 analysis(es)" in md


class QuickResetEnv(LiberoEnv):
    """LIBERO without the model rebuild and the settle steps of every reset: episodes start in a fraction
    of the time (the test below checks which views are evaluated and recorded, not what the policy does)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **{**kwargs, "hard_reset": False, "settle_steps": 0})


def test_eval_views_levels_records_every_level_view_and_the_report_draws_them(tiny_ckpt, tmp_path):
    """VIEWS=levels resolves to level1a..level5b; eval.json records them; the report puts them per level."""
    from pipeline.eval import EvalConfig, evaluate
    from sims.views import level_views
    out = evaluate(EvalConfig(suite="object", ckpt=str(tiny_ckpt), views="levels", episodes=1, max_steps=2,
                              workers=1, name="levels_test"), progress=False, env_factory="test_report:QuickResetEnv")
    data = json.loads((out / "eval.json").read_text())
    names = [f"level{L}{v}" for L in range(1, 6) for v in "ab"]
    assert [v.name for v in level_views()] == names
    assert data["meta"]["views"] == names
    assert sorted({e["view"] for e in data["episodes"].values()}) == sorted(names)
    assert len(data["episodes"]) == 10 and data["meta"]["backbone"] == "random:vggt-tiny:0"
    md = (report(ReportConfig(runs=str(out), out=str(tmp_path / "rep"), artifacts=str(tmp_path))) / "report.md").read_text()
    wins = {L: sum(e["success"] for e in data["episodes"].values() if e["view"].startswith(f"level{L}")) for L in range(1, 6)}
    lv = row(md, "GeoAware BAKU [random weights]", "### Success per camera-shift level, object - LIBERO's fixed init states")
    assert lv == ["vggt-tiny (random weights, seed 0)", "-"] + [rate_cell(wins[L], 2) for L in range(1, 6)]


def test_report_refuses_empty_or_unknown_input(tmp_path):
    with pytest.raises(FileNotFoundError, match="matches no file"):
        report(ReportConfig(runs=str(tmp_path / "nothing*"), artifacts=str(tmp_path)))
    (tmp_path / "r").mkdir()
    with pytest.raises(FileNotFoundError, match="no eval.json or analysis.json"):
        report(ReportConfig(runs=str(tmp_path / "r"), artifacts=str(tmp_path)))
    (tmp_path / "r" / "eval.json").write_text('{"episodes": {}}')
    with pytest.raises(ValueError, match="not an eval.json"):
        report(ReportConfig(runs=str(tmp_path / "r"), artifacts=str(tmp_path)))


def test_weights_ids_parse_without_torch_and_name_backbones():
    """The report names backbones from their weights ids with the one torch-free parser."""
    import subprocess
    import sys
    from pipeline.report import backbone_name
    from policy.weights_id import parse_weights_id, weights_tag
    assert parse_weights_id("random:vggt-tiny:7") == ("random", "vggt-tiny", 7)
    assert parse_weights_id(REAL) == ("sha256", "ab" * 32, 0)
    assert weights_tag("random:vggt-1b:3") == "random-s3" and weights_tag(REAL) == "ab" * 6
    for bad in ("random:vggt-tiny", "random:vggt-tiny:x", "sha256:", "hub:vggt"):
        with pytest.raises(ValueError, match="unknown backbone weights id"):
            parse_weights_id(bad)
    assert backbone_name("random:vggt-tiny:7", ["tokens"]) == "vggt-tiny (random weights, seed 7)"
    assert backbone_name(REAL, ["tokens"], source="/w/model.pt") == "model.pt (sha256:abababababab)"
    assert backbone_name("hub:vggt", ["tokens"]) == "hub:vggt"     # an id it cannot parse is shown as it is
    out = subprocess.run([sys.executable, "-c", "import sys, pipeline.report, policy.weights_id; print('torch' in sys.modules)"],
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
