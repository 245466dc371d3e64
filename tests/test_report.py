"""make report: the paper's tables from eval.json files, numbers recomputed, missing cells '-'."""
import json

import pytest

from pipeline.report import ReportConfig, report
from pipeline.results import rate_cell


def write_eval(path, suite, policy, head, outcomes, layers=None, view_independent=False, random=True, **meta):
    """outcomes: {view: [bool, ...]} -> an eval.json as make eval writes it."""
    episodes = {}
    for view, results in outcomes.items():
        for i, ok in enumerate(results):
            episodes[f"task_a|{view}|{i}"] = {"task": "task_a", "view": view, "episode": i, "success": ok,
                                              "steps": 10, "failure": None if ok else "step limit"}
    m = {"suite": suite, "run": path.parent.parent.parent.name, "policy": policy, "head": head,
         "random_weights": random, "view_independent": view_independent, "placement": "fixed",
         "views": list(outcomes), "ckpt": str(path.parent / "missing.pt"), **meta}
    if layers:
        m["layers"] = layers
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


def row(md, name, heading):
    section = md.split(heading, 1)[1]
    line = next(x for x in section.splitlines() if x.startswith(f"| {name}"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_report_tables_recompute_every_cell_and_leave_missing_cells_empty(runs, tmp_path):
    out = report(ReportConfig(runs=str(runs / "*"), out=str(tmp_path / "rep"), artifacts=str(tmp_path)))
    md = (out / "report.md").read_text()
    t1 = "### Table 1"
    # two GeoAware runs (layers differ) pool into one row: 16/20 original, (3 + 5 + 8) / 30 unseen
    geo = row(md, "GeoAware BAKU [random weights] (2 runs pooled)", t1)
    assert geo[1:] == [rate_cell(16, 20), rate_cell(16, 30)]
    baku = row(md, "BAKU [random weights]", t1)
    assert baku[1:] == [rate_cell(10, 10), "-"]                      # never evaluated on unseen views: '-'
    blind = row(md, "blind control", t1)                              # evaluated once, holds for every view
    assert blind[1:] == [rate_cell(4, 10) + "*", rate_cell(4, 10) + "*"]
    # per-view table: a view one run lacks stays '-' for that row
    per_view = row(md, "BAKU [random weights]", "### object, every view")
    assert per_view[1:] == [rate_cell(10, 10), "-", "-"]
    # layer ablation rows, by backbone layers
    assert row(md, "layers 4,11,17,23", "### Layer ablation")[1:] == [rate_cell(7, 10), rate_cell(8, 20)]
    assert row(md, "layers 20,21,22,23", "### Layer ablation")[1:] == [rate_cell(9, 10), rate_cell(8, 10)]
    # camera-shift levels: level 0 is the original view; unevaluated levels '-'
    lv = row(md, "GeoAware BAKU [random weights]", "### Success per camera-shift level")
    assert lv[1] == rate_cell(16, 20) and lv[2] == rate_cell(6, 10) and lv[3] == "-" and lv[6] == rate_cell(1, 10)
    # the ablated evaluation is its own row, not pooled into the policy's
    assert row(md, "GeoAware BAKU [random weights] [zero:agentview]", "### Evaluation-time ablations")[2] == rate_cell(2, 10)
    assert "random-weight backbone" in md
    for f in ("report.html", "table1.png", "levels.png"):
        assert (out / f).stat().st_size > 0
    assert "<table>" in (out / "report.html").read_text()


def test_report_refuses_empty_or_unknown_input(tmp_path):
    with pytest.raises(FileNotFoundError, match="matches no file"):
        report(ReportConfig(runs=str(tmp_path / "nothing*"), artifacts=str(tmp_path)))
    (tmp_path / "r").mkdir()
    with pytest.raises(FileNotFoundError, match="no eval.json or analysis.json"):
        report(ReportConfig(runs=str(tmp_path / "r"), artifacts=str(tmp_path)))
    (tmp_path / "r" / "eval.json").write_text('{"episodes": {}}')
    with pytest.raises(ValueError, match="not an eval.json"):
        report(ReportConfig(runs=str(tmp_path / "r"), artifacts=str(tmp_path)))
