"""The evaluation protocol: intervals, the blind control, view independence, ablations, held-out seeds."""
import json

import numpy as np
import pytest
import torch

from conftest import train_run
from pipeline.stats import paired_difference, wilson
from policy.checkpoint import load_checkpoint
from policy.rollout import RolloutPolicy


def test_wilson_interval_matches_the_closed_form_and_stays_inside_0_1():
    lo, hi = wilson(14, 20)
    assert (round(lo, 4), round(hi, 4)) == (0.4810, 0.8545)     # statsmodels proportion_confint(method="wilson")
    assert wilson(0, 10)[0] == 0.0 and 0.27 < wilson(0, 10)[1] < 0.28
    assert wilson(10, 10)[1] == pytest.approx(1.0) and 0.72 < wilson(10, 10)[0] < 0.73
    with pytest.raises(ValueError, match="successes 11 must lie in 0..10"):
        wilson(11, 10)


def test_unpaired_difference_matches_newcombes_published_intervals():
    from pipeline.stats import unpaired_difference
    # Newcombe (1998), Statistics in Medicine 17:873, Table II, method 10
    assert unpaired_difference(56, 70, 48, 80) == pytest.approx((0.2, 0.0524, 0.3339), abs=1e-4)
    assert unpaired_difference(9, 10, 3, 10) == pytest.approx((0.6, 0.1705, 0.8090), abs=1e-4)
    assert unpaired_difference(10, 10, 0, 20)[2] == 1.0                # clipped to [-1, 1]
    with pytest.raises(ValueError, match="two non-empty samples; got 5 and 0"):
        unpaired_difference(1, 5, 0, 0)


def test_eval_json_summary_counts_each_view_and_task_with_wilson_intervals():
    from pipeline.results import success_summary
    res = {}
    for task, view, wins in (("a", "original", 14), ("a", "unseen_left", 5), ("b", "original", 20), ("b", "unseen_left", 0)):
        for i in range(20):
            res[f"{task}|{view}|{i}"] = {"task": task, "view": view, "episode": i, "success": i < wins}
    s = success_summary(res, ["a", "b"], ["original", "unseen_left"])
    assert s["tasks"]["a"]["original"] == {"successes": 14, "episodes": 20, "rate": 0.7, "ci95": [0.481, 0.8545]}
    assert s["views"]["original"]["successes"] == 34 and s["views"]["original"]["episodes"] == 40
    assert s["unseen_pooled"] == {"successes": 5, "episodes": 40, "rate": 0.125,
                                  "ci95": [round(x, 4) for x in wilson(5, 40)]}
    assert "unseen_pooled" not in success_summary(res, ["a"], ["original"])


def test_paired_difference_is_antisymmetric_and_covers_the_truth():
    a = [True] * 12 + [True] * 9 + [False] * 2 + [False] * 21
    b = [True] * 12 + [False] * 9 + [True] * 2 + [False] * 21
    d, lo, hi = paired_difference(a, b)
    assert d == pytest.approx(7 / 44) and lo < d < hi and lo > 0      # 9 vs 2 discordant pairs: a is better
    d2, lo2, hi2 = paired_difference(b, a)
    assert (d2, lo2, hi2) == pytest.approx((-d, -hi, -lo))
    # coverage: correlated pairs with a true difference of 0.2, n = 40
    rng = np.random.default_rng(0)
    hits, trials = 0, 400
    for _ in range(trials):
        u = rng.random(40)
        x, y = u < 0.7, u < 0.5                                       # P(x) - P(y) = 0.2, strongly paired
        flip = rng.random(40) < 0.15                                  # some discordance both ways
        y = np.where(flip, ~y, y)
        true = 0.7 - (0.5 * 0.85 + 0.5 * 0.15)
        _, lo, hi = paired_difference(list(x), list(y))
        hits += lo <= true <= hi
    assert 0.90 <= hits / trials <= 0.995, hits / trials


@pytest.fixture(scope="module")
def blind_ckpt(tiny_store, tmp_path_factory):
    return train_run(tiny_store, tmp_path_factory.mktemp("blind") / "blind", policy="blind", steps=4, batch=4,
                     val_every=100, ckpt_every=100)


def test_blind_control_has_no_observation_and_is_evaluated_once(blind_ckpt, tmp_path):
    ck = load_checkpoint(blind_ckpt)
    assert ck["inputs"] == [] and ck["policy_config"]["name"] == "blind"
    policy = RolloutPolicy(ck, torch.device("cpu"))
    assert not policy.needs_images and not hasattr(policy, "backbone")
    obs = [{"proprio": np.zeros(8, np.float32), "state": np.zeros(10)}] * 3
    chunks = policy.act(obs, [ck["tasks"][0]["name"]] * 3)
    assert chunks.shape == (3, 10, 7)
    with pytest.raises(ValueError, match="cannot be ablated"):
        RolloutPolicy(ck, torch.device("cpu"), ablate="zero:agentview")
    from pipeline.eval import EvalConfig, evaluate
    out = evaluate(EvalConfig(suite="object", ckpt=str(blind_ckpt), views="original,unseen_left", episodes=1,
                              max_steps=2, workers=1, name="blind"), progress=False)
    data = json.loads((out / "eval.json").read_text())
    assert data["meta"]["view_independent"] and len(data["episodes"]) == 1          # not repeated per view
    assert "view-independent" in (out / "results.md").read_text()


def test_zero_ablation_replaces_one_camera_and_leaves_the_other(tiny_ckpt, env):
    ck = load_checkpoint(tiny_ckpt)
    obs = env.reset(0)
    task = ck["tasks"][0]["name"]
    full = RolloutPolicy(ck, torch.device("cpu")).observe([obs], [task])["tokens"]
    wrist = RolloutPolicy(ck, torch.device("cpu"), ablate="zero:wrist").observe([obs], [task])["tokens"]
    assert torch.equal(wrist[:, 0], full[:, 0]) and torch.count_nonzero(wrist[:, 1]) == 0
    assert torch.count_nonzero(full[:, 1]) > 0
    shuffled = RolloutPolicy(ck, torch.device("cpu"), ablate="shuffle:agentview").observe([obs], [task], [3], [5])
    assert torch.equal(shuffled["tokens"][:, 1], full[:, 1]) and not torch.equal(shuffled["tokens"][:, 0], full[:, 0])
    with pytest.raises(ValueError, match="unknown ablation 'blur:agentview'; valid: zero:agentview, zero:wrist"):
        RolloutPolicy(ck, torch.device("cpu"), ablate="blur:agentview")


def test_bad_protocol_requests_are_refused(tiny_ckpt):
    from pipeline.eval import EvalConfig, evaluate
    with pytest.raises(ValueError, match="unknown placement 'scattered'; valid: fixed, sampled, wide"):
        evaluate(EvalConfig(suite="object", ckpt=str(tiny_ckpt), placement="scattered"), progress=False)
    with pytest.raises(ValueError, match="episodes must be in 1..50"):
        evaluate(EvalConfig(suite="object", ckpt=str(tiny_ckpt), first=45, episodes=10), progress=False)


def test_evaluation_seeds_that_a_demo_started_from_are_refused(tiny_ckpt, tmp_path):
    from pipeline.eval import EvalConfig, evaluate
    ck = load_checkpoint(tiny_ckpt)
    ck["tasks"][0]["placement"], ck["tasks"][0]["placement_seeds"] = "wide", [0, 1, 2, 100_003]
    path = tmp_path / "wide" / "last.pt"
    path.parent.mkdir()
    torch.save(ck, path)
    with pytest.raises(ValueError, match=r"evaluation seeds 100000..100004 \(wide\) include 1 seed\(s\) a training demo"):
        evaluate(EvalConfig(suite="object", ckpt=str(path), placement="wide", episodes=5), progress=False)


def test_held_out_0_allows_demo_seeds_and_says_how_many_were_reused(tiny_ckpt):
    """`--held-out 0` (a fit diagnostic) lets episodes start at the demos' own seeds; the sentence the
    results print counts the reused seeds per task, and `make report` files it under its own protocol."""
    from pipeline.eval import EvalConfig, check_config, check_held_out, default_name, resolved
    from pipeline.report import Evaluation
    from types import SimpleNamespace
    ck = load_checkpoint(tiny_ckpt)
    ck["tasks"][0]["placement"], ck["tasks"][0]["placement_seeds"] = "wide", [0, 1, 2, 7, 100_003]
    tasks = [SimpleNamespace(name=ck["tasks"][0]["name"])]      # check_held_out reads the task's name
    fit = resolved(EvalConfig(suite="object", placement="wide", first=0, episodes=5, held_out=False))
    starts = check_held_out(fit, ck, tasks)
    assert "seeds 0..4, NOT held out" in starts and starts.endswith(f"{tasks[0].name} 3 of 5")
    assert default_name(fit).endswith("_wide0_fit")
    with pytest.raises(ValueError, match=r"evaluation seeds 0..4 \(wide\) include 3 seed\(s\)"):
        check_held_out(resolved(EvalConfig(suite="object", placement="wide", first=0, episodes=5)), ck, tasks)
    with pytest.raises(ValueError, match="--held-out 0 applies to seeded placements"):
        check_config(resolved(EvalConfig(suite="object", placement="fixed", held_out=False)))
    label = lambda meta: Evaluation(None, {"placement": "wide", **meta}, {}, "", "baku", None).protocol  # noqa: E731
    assert label({}) == "wide placements (held-out seeds)"
    assert label({"held_out": False}) == "wide placements (training-demo seeds: a fit diagnostic)"
