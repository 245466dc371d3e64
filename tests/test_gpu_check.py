"""`make gpu-check` (benchmarks/gpu_check.py): its dry run (GPU_CHECK_DRY=1) on the CPU, whole, and the pure
logic it relies on (budget shares, the peak table, steps/s from metrics.jsonl)."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from benchmarks.gpu_check import (ACTION_ATOL, MD_NAME, JSON_NAME, WEIGHTS, Budget, metrics_steps_per_s,
                                  peak_bf16_tflops)

ROOT = Path(__file__).resolve().parent.parent


def numbers(obj, path=""):
    """Every (path, number) in a JSON value (bools excluded)."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from numbers(v, f"{path}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from numbers(v, f"{path}[{i}]")
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        yield path, obj


def test_dry_run_measures_every_part_with_finite_positive_numbers(tmp_path):
    out = tmp_path / "out"
    env = {**os.environ, "GPU_CHECK_DRY": "1"}
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "benchmarks.gpu_check", "--out", str(out), "--work", str(tmp_path / "work"),
                        "--budget-s", "480"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    took = time.perf_counter() - t0
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    data = json.loads((out / JSON_NAME).read_text())
    md = (out / MD_NAME).read_text()
    assert data["mode"] == "dry" and data["complete"] and data["random_weights"]
    assert list(data["parts"]) == list(WEIGHTS)
    for name, part in data["parts"].items():
        assert part["status"] == "ok", (name, part.get("error"), part.get("notes"))
        assert 0 < part["seconds"] and part["share_s"] > 0
    for where, v in numbers(data):
        assert math.isfinite(v), where

    b = data["parts"]["backbone"]
    assert b["gflop_per_timestep"] > 0 and b["peak_bf16_tflops"] == "unknown"     # the CPU: no card in the table
    eager = [row for row in b["rows"] if row["variant"] == "eager"]
    assert [row["batch"] for row in eager] == [1, 2, 4]
    compiled = [row for row in b["rows"] if row["variant"].startswith("torch.compile")]
    assert len(compiled) == 1 and compiled[0]["speedup_vs_eager"] > 0 and compiled[0]["compile_s"] > 0
    for row in eager + compiled:
        assert row["status"] == "ok" and row["timesteps_per_s"] > 0 and row["tflop_s"] > 0 and row["peak_rss_bytes"] > 0
        assert row["peak_fraction"] is None

    f = data["parts"]["features"]
    assert f["timesteps"] == 24 and all(x > 0 for x in f["bare_forward_s"])
    for k in ("features_encode_s", "features_total_s", "encode_ratio", "end_to_end_ratio", "store_write_mb_s",
              "bytes_per_timestep", "encode_store_mb_s"):
        assert f[k] > 0, k

    rows = {row["name"]: row for row in data["parts"]["train"]["rows"]}
    for policy in ("geoaware", "baku"):
        row = rows[f"make train POLICY={policy}"]
        assert row["status"] == "ok" and row["steps_per_s"] > 0 and row["batch"] == 8 and row["steps_done"] == 4
        assert row["gpu_busy_fraction"] is None and row["cpu_cores_busy"] > 0   # the dry run's busy fraction: CPU cores
    pre = rows["make pretrain-backbone"]
    if pre["status"] == "skipped":
        assert pre["note"] == "make pretrain-backbone not available"
    else:
        assert pre["status"] == "ok" and pre["steps_per_s"] > 0 and pre["steps_done"] == 3

    e = data["parts"]["eval"]
    assert e["episode"]["steps"] > 0 and e["episode"]["env_steps_per_s"] > 0
    assert len(e["rows"]) == 2
    for row in e["rows"]:
        assert row["status"] == "ok" and row["both_cpu"] and row["max_abs_diff_fp32"] <= ACTION_ATOL
        assert row["chunk_shape"][0] == 2 and row["chunk_shape"][-1] == 7
    assert "DRY RUN on the CPU" in md and "RANDOM WEIGHTS" in md and "both the CPU" in md
    assert data["elapsed_s"] < 300, f"the dry run took {data['elapsed_s']:.0f} s (> 5 min); whole call {took:.0f} s"


def test_budget_shares_carry_over_what_a_part_leaves():
    now = [0.0]
    b = Budget(100, {"a": 0.5, "b": 0.25, "c": 0.25}, clock=lambda: now[0])
    assert b.share("a") == pytest.approx(50)
    now[0] = 10.0                                  # "a" used 10 of its 50 s: "b" and "c" split the 90 s left
    assert b.share("b") == pytest.approx(45)
    now[0] = 99.0
    assert b.share("c") == pytest.approx(1)        # the last part gets whatever is left
    with pytest.raises(ValueError):
        b.share("a")
    now[0] = 150.0
    assert b.left() == 0.0


def test_peak_table_matches_the_longest_name_and_says_unknown_otherwise():
    assert peak_bf16_tflops("NVIDIA H100 80GB HBM3") == pytest.approx(989.4)
    assert peak_bf16_tflops("NVIDIA H100 PCIe") == pytest.approx(756.0)
    assert peak_bf16_tflops("NVIDIA H200") == pytest.approx(989.4)
    assert peak_bf16_tflops("NVIDIA A100-SXM4-80GB") == pytest.approx(312.0)
    assert peak_bf16_tflops("NVIDIA L40S") == pytest.approx(362.0)
    assert peak_bf16_tflops("NVIDIA L40") == pytest.approx(181.0)
    assert peak_bf16_tflops("NVIDIA L4") == pytest.approx(121.0)
    assert peak_bf16_tflops("Tesla V100-SXM2-16GB") is None


def test_steps_per_s_leaves_the_first_interval_out():
    rows = [{"step": 10, "steps_per_s": 1.0}, {"step": 20, "steps_per_s": 10.0}, {"step": 40, "steps_per_s": 5.0},
            {"step": 40, "val_loss": 0.1}]
    sps, n = metrics_steps_per_s(rows)
    assert n == 30 and sps == pytest.approx(30 / (10 / 10.0 + 20 / 5.0))
    assert metrics_steps_per_s([{"step": 3, "steps_per_s": 2.0}]) == (2.0, 3)
    assert metrics_steps_per_s([]) == (None, 0)


def test_a_failing_part_is_recorded_and_the_json_written_after_each_part(tmp_path):
    from benchmarks.gpu_check import Check

    c = Check(tmp_path / "out", tmp_path / "work", budget_s=60, dry=True)

    def broken(rec):
        rec["rows"] = [{"variant": "eager", "batch": 1, "status": "ok", "timesteps_per_s": 1.0}]
        raise RuntimeError("no such kernel")

    def row_failed(rec):
        rec["rows"] = [{"name": "make train POLICY=baku", "status": "failed", "error": "exited 2"},
                       {"name": "make pretrain-backbone", "status": "skipped", "note": "make pretrain-backbone not available"}]

    c.run_part("backbone", broken)
    saved = json.loads((tmp_path / "out" / JSON_NAME).read_text())["parts"]["backbone"]
    assert saved["status"] == "failed" and saved["error"] == "RuntimeError: no such kernel" and "traceback" in saved
    assert saved["rows"][0]["timesteps_per_s"] == 1.0          # what finished before the error is kept
    c.run_part("features", row_failed)
    saved = json.loads((tmp_path / "out" / JSON_NAME).read_text())["parts"]["features"]
    assert saved["status"] == "failed" and saved["error"] == "make train POLICY=baku: exited 2"
    c.budget.t0 -= 60                                           # the budget is spent: the next parts are skipped
    c.run_part("train", broken)
    c.run_part("eval", broken)
    parts = json.loads((tmp_path / "out" / JSON_NAME).read_text())["parts"]
    assert parts["train"]["status"] == parts["eval"]["status"] == "skipped"
    assert "budget ran out" in parts["eval"]["notes"][0]
    md = (tmp_path / "out" / MD_NAME).read_text()
    assert "no such kernel" in md and "| skipped |" in md


def test_summary_renders_a_gpu_result():
    from benchmarks.gpu_check import RANDOM_NOTE, summary
    gib = 2**30
    r = {"mode": "gpu", "note": RANDOM_NOTE, "started": "2027-01-01T00:00:00", "budget_s": 480, "elapsed_s": 400,
         "complete": True, "missing_modules": [],
         "device": {"type": "cuda", "name": "NVIDIA H100 80GB HBM3", "memory_bytes": 80 * gib, "peak_bf16_tflops": 989.4,
                    "torch": "2.13.0", "cuda": "12.8", "python": "3.11", "cpu_count": 16},
         "parts": {"backbone": {"title": "1. backbone forward", "status": "ok", "seconds": 100.0, "share_s": 144, "notes": [],
                                "error": None, "config": "vggt-1b", "weights": "random:vggt-1b:0", "views": 2,
                                "image_size": 126, "precision": "bf16 autocast", "gflop_per_timestep": 317.7, "build_s": 9.0,
                                "rows": [{"variant": "eager", "batch": 64, "status": "ok", "timesteps_per_s": 1000.0,
                                          "s_per_call": 0.064, "tflop_s": 317.7, "peak_fraction": 0.32,
                                          "peak_memory_bytes": 9 * gib},
                                         {"variant": "torch.compile (inductor)", "batch": 32, "status": "ok",
                                          "timesteps_per_s": 1200.0, "s_per_call": 0.027, "tflop_s": 381.2,
                                          "peak_fraction": 0.385, "peak_memory_bytes": 7 * gib, "speedup_vs_eager": 1.2,
                                          "helps": True, "compile_s": 70.0}]},
                   "train": {"title": "3. make train", "status": "ok", "seconds": 120.0, "share_s": 130, "notes": [],
                             "error": None, "rows": [{"name": "make train POLICY=baku", "status": "ok", "batch": 64,
                                                      "steps_per_s": 12.0, "steps_measured": 190,
                                                      "gpu_busy_fraction": 0.8, "cpu_cores_busy": 1.4}]}}}
    md = summary(r)
    assert "NVIDIA H100 80GB HBM3" in md and "32.0%" in md and "x1.20 vs eager (helps)" in md and "| 80% |" in md
