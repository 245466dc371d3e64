"""Evaluation: live tokens equal cached ones, temporal aggregation, the rollout loop, resume, failures."""
import json

import numpy as np
import pytest
import torch

from cache.dataset import TimestepBatches, to_torch
from pipeline.eval import EvalConfig, evaluate
from policy.checkpoint import load_checkpoint
from policy.rollout import EpisodeActor, RolloutPolicy, TemporalAggregator
from formats.demos import DemoFile
from sims.libero.env import LiberoEnv


def test_live_tokens_of_a_rerendered_demo_frame_equal_the_cached_tokens(tiny_ckpt, tiny_store, cache_demo_dir, env):
    policy = RolloutPolicy(load_checkpoint(tiny_ckpt), torch.device("cpu"))
    with DemoFile(next(cache_demo_dir.glob("*.hdf5"))) as f:
        states = f.demo("demo_1").states
    for t in (0, 6, 10):
        obs = env.render_state(states[t])                # the evaluation path: simulator -> obs
        live = policy.tokens(obs["agentview"][None], obs["wrist"][None])[0]
        cached = to_torch(TimestepBatches(tiny_store, batch_size=1).batch_at(np.array([1]), np.array([t])))["tokens"][0]
        assert torch.equal(live, cached), t


def test_temporal_aggregation_weights_on_a_hand_made_example():
    agg = TemporalAggregator(chunk=3, decay=0.01)
    c0 = np.array([[0.0] * 7, [1.0] * 7, [2.0] * 7])
    c1 = np.array([[10.0] * 7, [11.0] * 7, [12.0] * 7])
    c2 = np.array([[20.0] * 7, [21.0] * 7, [22.0] * 7])
    c3 = np.array([[30.0] * 7, [31.0] * 7, [32.0] * 7])
    assert np.allclose(agg(0, c0), 0.0)
    w = np.exp(-0.01 * np.arange(3))
    assert np.allclose(agg(1, c1), (w[0] * 1 + w[1] * 10) / w[:2].sum())          # oldest weighted most
    assert np.allclose(agg(2, c2), (w[0] * 2 + w[1] * 11 + w[2] * 20) / w.sum())
    assert np.allclose(agg(3, c3), (w[0] * 12 + w[1] * 21 + w[2] * 30) / w.sum())  # c0 has expired


def test_open_loop_chunks_query_once_per_chunk_and_clip():
    actor = EpisodeActor(chunk=3, mode="chunk")
    chunk = np.array([[0.5] * 7, [2.0] * 7, [-3.0] * 7])
    assert actor.needs_query()
    assert np.allclose(actor.action(0, chunk), 0.5)
    assert not actor.needs_query()
    assert np.allclose(actor.planned(), 1.0) and np.allclose(actor.planned(), -1.0)   # clipped to [-1, 1]
    assert actor.needs_query()
    with pytest.raises(ValueError, match="exec must be one of aggregate, chunk, first"):
        EpisodeActor(chunk=3, mode="replan")


def test_first_mode_executes_each_new_chunks_first_action_without_lag():
    actor = EpisodeActor(chunk=3, mode="first")
    for t, v in enumerate((0.25, -0.5, 4.0)):
        assert actor.needs_query()                       # a query every step, nothing planned ahead
        got = actor.action(t, np.full((3, 7), v) + np.arange(3)[:, None])
        assert np.allclose(got, np.clip(v, -1.0, 1.0))   # the newest chunk's step 0 only, clipped


class FlakyEnv(LiberoEnv):
    """Raises inside the simulator step of the third step of every episode at the 'unseen_left' view."""

    def step(self, action):
        if self.view.name == "unseen_left" and self.steps == 2:
            raise RuntimeError("MuJoCo warning: simulation unstable (injected)")
        return super().step(action)


def test_the_loop_acts_on_each_ready_worker_alone_and_never_waits_for_the_slowest():
    """Worker 1 has not replied: worker 0 still gets its action, and every query holds one observation,
    so an episode's actions do not depend on which others were ready with it (float rounding of a batch)."""
    from types import SimpleNamespace

    from pipeline.eval import Episode, Rollouts, Running
    from sims.suites import get_task
    from sims.views import resolve_views

    class Pool:
        def __init__(self):
            self.replies, self.sent = {0: [("ok", ({"proprio": 0}, False, False, {}))]}, []

        def ready(self, busy):
            return sorted(w for w in busy if self.replies.get(w))

        def recv(self, w):
            return self.replies[w].pop(0)

        def send(self, w, fn, action):
            self.sent.append((w, fn.__name__, np.asarray(action).copy()))

    class Policy:
        chunk, calls = 3, []

        def act(self, obs, tasks, steps, episodes, lang=None):
            self.calls.append(len(obs))
            return np.full((len(obs), 3, 7), 0.01 * episodes[0])

    from policy.rollout import EpisodePolicy
    task, view = get_task("object", 0), resolve_views("original")[0]
    policy = Policy()
    running = {w: Running(Episode(task, view, 10 + w), EpisodePolicy(policy, "aggregate"), 0.0, None) for w in (0, 1)}
    loop = Rollouts(SimpleNamespace(exec="aggregate"), policy, None, None, progress=False)
    pool = Pool()
    assert loop.round(pool, running) == {}
    assert [(w, fn) for w, fn, _ in pool.sent] == [(0, "step_episode")] and np.allclose(pool.sent[0][2], 0.10)
    assert running[0].t == 1 and running[1].t == 0 and Policy.calls == [1]
    pool.replies = {0: [("ok", ({"proprio": 0}, False, False, {}))], 1: [("ok", ({"proprio": 0}, False, False, {}))]}
    loop.round(pool, running)                                      # both ready: still one query each
    assert Policy.calls == [1, 1, 1] and [w for w, _, _ in pool.sent] == [0, 0, 1] and np.allclose(pool.sent[2][2], 0.11)


def test_rollout_loop_schema_resume_and_failures(tiny_ckpt):
    cfg = EvalConfig(suite="object", ckpt=str(tiny_ckpt), views="original,unseen_left", episodes=1, max_steps=4,
                     workers=1, video=True, name="t")
    out = evaluate(cfg, progress=False, env_factory="test_eval:FlakyEnv")
    data = json.loads((out / "eval.json").read_text())
    eps = data["episodes"]
    assert len(eps) == 2
    orig = eps["pick_up_the_alphabet_soup_and_place_it_in_the_basket|original|0"]
    bad = eps["pick_up_the_alphabet_soup_and_place_it_in_the_basket|unseen_left|0"]
    assert set(orig) == {"task", "view", "episode", "success", "steps", "failure", "seconds"}
    assert orig["success"] is False and orig["steps"] == 4 and orig["failure"] == "step limit"
    assert bad["success"] is False and "simulation unstable (injected)" in bad["failure"] and bad["steps"] == 3  # failed on its third action
    assert data["meta"]["random_weights"] is True and set(data["meta"]["timing"]) >= {"sim", "render", "backbone", "policy"}
    md = (out / "results.md").read_text()
    assert "Random backbone weights: a smoke run" in md and "| pick_up_the_alphabet_soup" in md and "unseen (pooled)" in md
    assert "| 0% (0/1, 0-79) |" in md                                  # rate (successes/episodes, Wilson 95%)
    summ = data["summary"]                                            # eval.json carries the rates too
    assert summ["views"]["original"] == {"successes": 0, "episodes": 1, "rate": 0.0, "ci95": [0.0, 0.7935]}
    assert summ["unseen_pooled"]["episodes"] == 1 and summ["interval"] == "Wilson 95%"
    assert (out / "bars.png").stat().st_size > 1000
    assert (out / "videos" / "pick_up_the_alphabet_soup_and_place_it_in_the_basket__original.mp4").stat().st_size > 1000
    before = json.loads((out / "eval.json").read_text())["episodes"]
    # resume: drop one finished episode; a rerun runs exactly that one and keeps the other as it was
    data["episodes"].pop("pick_up_the_alphabet_soup_and_place_it_in_the_basket|original|0")
    (out / "eval.json").write_text(json.dumps(data))
    evaluate(cfg, progress=False)
    after = json.loads((out / "eval.json").read_text())["episodes"]
    assert set(after) == set(before)
    bad_key = "pick_up_the_alphabet_soup_and_place_it_in_the_basket|unseen_left|0"
    assert after[bad_key] == before[bad_key]                          # not rerun (the real env would now reach the step limit)
    assert after[bad_key.replace("unseen_left", "original")]["steps"] == 4


def test_video_records_the_runs_first_episode_whatever_its_index(tiny_ckpt):
    """VIDEO=1 films the first episode of the run: FIRST=3 (and wide placements, from seed 100000) too."""
    cfg = EvalConfig(suite="object", ckpt=str(tiny_ckpt), views="original", episodes=2, first=3, max_steps=2,
                     workers=1, video=True, name="v")
    out = evaluate(cfg, progress=False)
    assert sorted(json.loads((out / "eval.json").read_text())["episodes"]) == [
        f"pick_up_the_alphabet_soup_and_place_it_in_the_basket|original|{e}" for e in (3, 4)]
    assert [p.name for p in (out / "videos").iterdir()] == ["pick_up_the_alphabet_soup_and_place_it_in_the_basket__original.mp4"]
    assert (out / "videos" / "pick_up_the_alphabet_soup_and_place_it_in_the_basket__original.mp4").stat().st_size > 1000


def test_bad_eval_requests_are_refused(tiny_ckpt):
    with pytest.raises(ValueError, match="was not trained on task"):
        evaluate(EvalConfig(suite="object", ckpt=str(tiny_ckpt), tasks="3"), progress=False)
    with pytest.raises(ValueError, match="episodes must be in 1..50"):
        evaluate(EvalConfig(suite="object", ckpt=str(tiny_ckpt), episodes=60), progress=False)
    with pytest.raises(ValueError, match="was trained on suite 'object', not 'goal'"):
        evaluate(EvalConfig(suite="goal", ckpt=str(tiny_ckpt)), progress=False)
    with pytest.raises(ValueError, match="unknown view 'sideways'"):
        evaluate(EvalConfig(suite="object", ckpt=str(tiny_ckpt), views="sideways"), progress=False)


def test_rerun_of_a_finished_evaluation_builds_nothing(tiny_ckpt, monkeypatch):
    """Every episode done for this request and checkpoint: evaluate() returns the folder without loading
    the checkpoint or building the rollout policy (its backbone), and without importing torch."""
    import subprocess
    import sys
    import time
    from pathlib import Path
    import pipeline.eval as E
    import policy.rollout as R
    cfg = EvalConfig(suite="object", ckpt=str(tiny_ckpt), views="original", episodes=1, max_steps=2, workers=1,
                     name="rerun")
    out = evaluate(cfg, progress=False)
    data = json.loads((out / "eval.json").read_text())
    assert data["meta"]["complete"] is True and data["meta"]["tasks"] == [
        "pick_up_the_alphabet_soup_and_place_it_in_the_basket"]
    stamp = lambda: {p.name: p.stat().st_mtime_ns for p in out.iterdir()}  # noqa: E731
    before = stamp()

    def no(*a, **k):
        raise AssertionError("built on a finished evaluation")
    monkeypatch.setattr(R.RolloutPolicy, "__init__", no)
    monkeypatch.setattr(E, "load_checkpoint", no)
    assert evaluate(EvalConfig(**{**cfg.__dict__, "workers": 3}), progress=False) == out   # workers: same episodes
    assert stamp() == before
    older = {**data["meta"], "config": {k: v for k, v in data["meta"]["config"].items() if k != "held_out"}}
    (out / "eval.json").write_text(json.dumps({**data, "meta": older}))   # written before the option existed
    assert evaluate(cfg, progress=False) == out                           # still complete: nothing built
    # not marked complete (an older eval.json, or interrupted before the reports): no episode left, so the
    # reports are rewritten from the checkpoint's facts, still without building the policy
    monkeypatch.setattr(E, "load_checkpoint", load_checkpoint)
    (out / "eval.json").write_text(json.dumps({"meta": {k: v for k, v in data["meta"].items() if k != "complete"},
                                               "episodes": data["episodes"]}))
    assert evaluate(cfg, progress=False) == out
    again = json.loads((out / "eval.json").read_text())
    assert again["episodes"] == data["episodes"] and again["meta"]["complete"] is True
    code = ("import sys; from pipeline.eval import EvalConfig, evaluate; "
            f"evaluate(EvalConfig(suite='object', ckpt={str(tiny_ckpt)!r}, views='original', episodes=1, max_steps=2, "
            "workers=1, name='rerun'), progress=False); "
            "heavy = [m for m in ('torch', 'mujoco', 'robosuite') if m in sys.modules]; assert not heavy, heavy; "
            "print('early exit ok')")
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parent.parent, capture_output=True,
                       text=True, timeout=120)
    took = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr[-2000:]
    assert "is complete for this request and checkpoint; nothing to do" in r.stdout and "early exit ok" in r.stdout
    print(f"eval rerun on a finished evaluation: {took:.2f} s wall (fresh interpreter)")


def test_eval_json_names_the_checkpoint_relative_to_the_data_root(tiny_ckpt, monkeypatch):
    """Under ARTIFACTS, eval.json records the checkpoint as a path relative to it (the folder can move), and
    a rerun from the same root still finds the evaluation complete."""
    root = tiny_ckpt.parent.parent
    monkeypatch.setenv("ARTIFACTS", str(root))
    cfg = EvalConfig(suite="object", ckpt=str(tiny_ckpt), views="original", episodes=1, max_steps=1, workers=1,
                     name="relative")
    out = evaluate(cfg, progress=False)
    meta = json.loads((out / "eval.json").read_text())["meta"]
    assert meta["ckpt"] == f"{tiny_ckpt.parent.name}/last.pt" == meta["config"]["ckpt"]
    assert str(root) not in json.dumps(meta)
    from pipeline.eval import finished, resolved
    assert finished(resolved(cfg), tiny_ckpt, out) is not None
