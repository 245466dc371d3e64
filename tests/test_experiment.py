"""make experiment / make ablation: the plan, shards, the disk check, and one real run end to end."""
import json

import pytest

import pipeline.experiment as experiment_mod
from pipeline.experiment import ExperimentConfig, StoreSpec, experiment, plan_runs, store_bytes


def test_the_paper_plan_and_its_shards():
    runs = plan_runs(ExperimentConfig(plan="paper", seeds="0,1"))
    names = [r.name("paper", "object") for r in runs]
    assert len(runs) == 12 and len(set(names)) == 12
    assert {(r.policy, r.head) for r in runs} == {("geoaware", "mlp"), ("geoaware", "vqbet"), ("baku", "mlp"),
                                                  ("baku", "vqbet"), ("evo0", "mlp"), ("blind", "mlp")}
    # shards take whole runs and together take each run exactly once
    shards = [plan_runs(ExperimentConfig(plan="paper", seeds="0,1"))[i::3] for i in range(3)]
    assert sorted(r.name("paper", "object") for s in shards for r in s) == sorted(names)
    with pytest.raises(ValueError, match="unknown plan"):
        plan_runs(ExperimentConfig(plan="nope"))


def test_store_size_follows_the_layout():
    # VGGT-1B at 126 px: 9 x 9 patches + 5 special tokens, 2048 channels, 2 views, fp16
    four = store_bytes(StoreSpec("even4", False), "vggt-1b", "fp16", 1000)
    assert four == 1000 * 2 * 4 * 86 * 2048 * 2
    assert store_bytes(StoreSpec("all", False), "vggt-1b", "fp16", 1000) == 6 * four       # 24 layers: 6x
    int8 = store_bytes(StoreSpec("even4", False), "vggt-1b", "int8", 1000)
    assert int8 == 1000 * (2 * 4 * 86 * 2048 + 2 * 4 * 2048 * 2)
    assert store_bytes(StoreSpec(None, True), "vggt-1b", "fp16", 10) == 10 * 2 * 128 * 128 * 3
    # CALVIN: 196 px backbone input (14 x 14 patches + 5), 200 px frames
    assert store_bytes(StoreSpec("even4", True), "vggt-1b", "fp16", 1, "calvin") == 2 * 4 * 201 * 2048 * 2 + 2 * 200 * 200 * 3


def test_a_plan_that_does_not_fit_the_disk_is_refused_before_anything_runs(cache_demo_dir, tmp_path, monkeypatch):
    monkeypatch.setattr(experiment_mod, "free_bytes", lambda path: 10_000_000)
    cfg = ExperimentConfig(plan="layers", layers="even4,all", tasks="0", data=str(cache_demo_dir),
                           artifacts=str(tmp_path))
    with pytest.raises(ValueError, match=r"need .* GB .* 0\.0 GB free; DTYPE=int8 would need"):
        experiment(cfg, progress=False)
    assert not (tmp_path / "features").exists() and not (tmp_path / "runs").exists()


def test_a_plan_whose_weights_are_missing_is_refused_before_anything_runs(cache_demo_dir, tmp_path):
    cfg = ExperimentConfig(plan="layers", layers="even4", tasks="0", backbone=str(tmp_path / "nope.pt"),
                           data=str(cache_demo_dir), artifacts=str(tmp_path))
    with pytest.raises(FileNotFoundError, match=r"nope\.pt: no such weights file\. Nothing was run: .*vggt-tiny"):
        experiment(cfg, progress=False)
    assert not (tmp_path / "features").exists() and not (tmp_path / "runs").exists()
    cfg.dry = True                                           # the plan itself can still be printed
    assert experiment(cfg, progress=False) is None


def test_one_ablation_run_end_to_end_then_resumes_as_done(cache_demo_dir, tmp_path):
    cfg = ExperimentConfig(plan="layers", layers="even4", tasks="0", backbone="vggt-tiny", steps=2, batch=2,
                           views="original", episodes=1, max_steps=3, workers=1, data=str(cache_demo_dir),
                           artifacts=str(tmp_path))
    out = experiment(cfg, progress=False)
    run = tmp_path / "runs" / "layers_object_geoaware-mlp_even4_s0"
    assert (run / "done.json").is_file() and (run / "last.pt").is_file()
    ev = json.loads(next(run.glob("eval/*/eval.json")).read_text())
    assert len(ev["episodes"]) == 1 and ev["meta"]["random_weights"]
    md = (out / "report.md").read_text()
    assert "GeoAware BAKU [random weights]" in md and "random-weight backbone" in md
    mtime = (run / "last.pt").stat().st_mtime
    experiment(cfg, progress=False)                          # a second call finds the run done
    assert (run / "last.pt").stat().st_mtime == mtime
