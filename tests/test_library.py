"""The project as a library: the gymnasium environments (sims/gym_env.py) and trained policies with
from_pretrained / reset / select_action / save_pretrained (policy/pretrained.py)."""
from __future__ import annotations

import numpy as np
import pytest

import sims.gym_env  # noqa: F401 - registers the geoaware/* ids

TASK = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"


@pytest.fixture(scope="module")
def gym_env():
    import gymnasium
    env = gymnasium.make("geoaware/LIBERO-Object-v0", task=0, view="unseen_left", placement="wide")
    yield env
    env.close()


def test_ids_and_check_env(gym_env):
    """One id per suite; the LIBERO-Object environment passes gymnasium's own checker."""
    import gymnasium
    from gymnasium.utils.env_checker import check_env
    ids = sorted(k for k in gymnasium.registry if k.startswith("geoaware/"))
    assert ids == ["geoaware/CALVIN-D-v0", "geoaware/LIBERO-90-v0", "geoaware/LIBERO-Goal-v0", "geoaware/LIBERO-Long-v0",
                   "geoaware/LIBERO-Object-v0", "geoaware/LIBERO-Spatial-v0"]
    check_env(gym_env.unwrapped, skip_render_check=False)
    obs, info = gym_env.reset(seed=100000)
    assert set(obs) == {"agentview", "wrist", "proprio", "state", "instruction"}
    assert obs["agentview"].shape == (128, 128, 3) and obs["proprio"].dtype == np.float32
    assert info["instruction"] == obs["instruction"] == "pick up the alphabet soup and place it in the basket"
    assert info["seed"] == 100000 and info["placement"] == "wide" and info["success"] is False
    assert gym_env.render().shape == (128, 128, 3)


def test_seeded_resets_are_identical_and_seeds_differ(gym_env):
    a, _ = gym_env.reset(seed=7)
    b, _ = gym_env.reset(seed=7)
    c, _ = gym_env.reset(seed=8)
    assert np.array_equal(a["agentview"], b["agentview"]) and np.array_equal(a["wrist"], b["wrist"])
    assert np.array_equal(a["state"], b["state"])
    assert np.abs(a["agentview"].astype(int) - c["agentview"]).mean() > 1       # another scene
    obs, reward, terminated, truncated, info = gym_env.step(np.zeros(7, np.float32))
    assert (reward, terminated, truncated) == (0.0, False, False) and obs["agentview"].shape == (128, 128, 3)


def test_select_action_replays_make_evals_rollout_exactly(tiny_ckpt, monkeypatch, tmp_path):
    """For one checkpoint and seed, the library's select_action on the gymnasium environment chooses exactly the
    actions `make eval` sent to its worker (same steps, same success); so does the save_pretrained copy
    (safetensors, no pickle); a new instruction string works and changes the action."""
    import gymnasium

    import sims.pool as P
    from pipeline.eval import EvalConfig, evaluate
    from policy import from_pretrained
    sent = []
    real_send = P.SimPool.send
    monkeypatch.delenv("GEOAWARE_INLINE", raising=False)   # make eval as a user runs it: its worker a process

    def spy(self, w, fn, *args):
        if fn is P.step_episode:
            assert args[0].dtype == np.float32          # the action executed, as select_action returns it
            sent.append(np.array(args[0]))
        return real_send(self, w, fn, *args)
    monkeypatch.setattr(P.SimPool, "send", spy)
    out = evaluate(EvalConfig(suite="object", ckpt=str(tiny_ckpt), views="unseen_left", episodes=1, max_steps=6,
                              workers=1, placement="wide", name="library"), progress=False)
    import json
    ep, = json.loads((out / "eval.json").read_text())["episodes"].values()
    assert len(sent) == ep["steps"] == 6

    env = gymnasium.make("geoaware/LIBERO-Object-v0", task=TASK, view="unseen_left", placement="wide", max_steps=6)
    policy = from_pretrained(tiny_ckpt.parent)        # a run folder: its last.pt
    saved = from_pretrained(policy.save_pretrained(tmp_path / "saved"))
    assert {p.name for p in (tmp_path / "saved").iterdir()} == {"model.safetensors", "language.safetensors",
                                                                 "config.json", "normalization.json"}
    obs, _ = env.reset(seed=100000)
    policy.reset()
    saved.reset()
    mine, done = [], False
    # make eval computes with the cores its workers leave (pipeline/eval.py): torch's thread count changes
    # the last bits of a float, so the comparison uses the same count
    import os
    from sims.threads import torch_threads
    with torch_threads(max(1, (os.cpu_count() or 1) - 1)):
        while not done:
            a = policy.select_action(obs)
            assert a.shape == (7,) and a.dtype == np.float32
            assert np.array_equal(a, saved.select_action(obs))
            mine.append(a)
            obs, _, terminated, truncated, info = env.step(a)
            done = terminated or truncated
    assert len(mine) == 6 and info["success"] == ep["success"]
    # exactly: make eval once stepped its workers with the float64 temporal aggregate and the library with
    # it rounded to float32 (two trajectories, 1e-9 of state apart, that crossed a rounding edge at step 5
    # when an inline pool had left torch on 1 thread); both now execute the float32 action
    assert np.array_equal(np.stack(mine), np.stack(sent))
    policy.reset()
    new = policy.select_action({**obs, "instruction": "grab the soup can and drop it into the basket"})
    policy.reset()
    trained = policy.select_action(obs)
    assert np.isfinite(new).all() and not np.array_equal(new, trained)
    env.close()


def test_bad_library_input_is_refused_in_one_line(tmp_path, tiny_ckpt):
    import gymnasium
    from policy import from_pretrained
    with pytest.raises(ValueError, match=r"unknown task '99'|task index 99") as e:
        gymnasium.make("geoaware/LIBERO-Object-v0", task=99)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="unknown view 'sideways'") as e:
        gymnasium.make("geoaware/LIBERO-Object-v0", task=0, view="sideways")
    with pytest.raises(ValueError, match="unknown placement 'scattered'; valid: fixed, sampled, wide") as e:
        gymnasium.make("geoaware/LIBERO-Object-v0", task=0, placement="scattered")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="neither config.json with model.safetensors .* nor last.pt"):
        from_pretrained(tmp_path / "empty")
    policy = from_pretrained(tiny_ckpt)
    with pytest.raises(ValueError, match="observation must be a dict with 'instruction'"):
        policy.select_action({"agentview": np.zeros((128, 128, 3), np.uint8)})


def test_after_import_gymnasium_alone_the_module_form_of_the_id_makes_the_env():
    """gymnasium 1.x loads no plugin entry points: in a fresh interpreter that imports only gymnasium,
    `gymnasium.make("sims.gym_env:geoaware/LIBERO-Object-v0", ...)` imports the module, which registers
    every id, and builds the environment (its observation has the documented keys)."""
    import os
    import subprocess
    import sys
    from pathlib import Path
    code = ("import sys, gymnasium; assert 'sims.gym_env' not in sys.modules\n"
            "env = gymnasium.make('sims.gym_env:geoaware/LIBERO-Object-v0', task=0, image_size=64, max_steps=3)\n"
            "obs, info = env.reset(seed=0); print(sorted(obs), gymnasium.spec('geoaware/CALVIN-D-v0').id); env.close()")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         cwd=Path(__file__).resolve().parent.parent, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "['agentview', 'instruction', 'proprio', 'state', 'wrist'] geoaware/CALVIN-D-v0"
