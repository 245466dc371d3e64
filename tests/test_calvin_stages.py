"""CALVIN through the stages: suite registry, coverage, demos, render, features, train, eval (tiny
settings: one fast task, small images, vggt-tiny), the official-dataset importer on files written here
in CALVIN's layout, and the refusal of a policy of the other simulator. Skipped where no calvin_env copy exists (conftest.calvin_or_skip)."""
import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from conftest import calvin_or_skip

calvin_or_skip()   # puts $CALVIN_ENV or the installed copy on sys.path; an error where a copy exists

from formats.demos import DemoFile  # noqa: E402

TASK = "turn_on_led"   # the expert's shortest task (~26 steps)
SIZE = 56              # small renders (a multiple of 14: also the backbone input)


def test_suite_registry_serves_calvin():
    from sims.pool import simulator_of
    from sims.suites import SUITES, get_suite, get_task, list_tasks, parse_tasks, simulator
    from sims.views import resolve_views
    s = get_suite("calvin")
    assert (s.name, s.max_steps, s.simulator, s.libero_name) == ("calvin", 360, "calvin", None)
    assert get_suite("object").simulator == "libero" and "calvin" not in SUITES   # SUITES: LIBERO's
    tasks = list_tasks("calvin")
    assert [t.name for t in tasks][:2] == ["open_drawer", "close_drawer"] and len(tasks) == 8
    assert {t.family for t in tasks} == {"calvin"} and [t.index for t in tasks] == list(range(8))
    t = get_task("calvin", TASK)
    assert t.index == 4 and t.language == "press the button to turn on the led light" and get_task("calvin", 4) == t
    assert [x.name for x in parse_tasks("calvin", "0,turn_on_led")] == ["open_drawer", TASK]
    with pytest.raises(ValueError, match="unknown task 'open_door' in suite 'calvin'"):
        get_task("calvin", "open_door")
    with pytest.raises(ValueError, match="valid: spatial, object, goal, long, 90, calvin"):
        get_suite("calvin_d")
    sim = simulator("calvin")
    assert (sim.render_size, sim.backbone_size % 14, sim.frame_size, sim.eval_episodes) == (200, 0, 200, 50)
    assert simulator_of("calvin") == "calvin" and simulator_of("libero_object") == "libero"
    assert [v.name for v in resolve_views("unseen", "calvin")] == ["unseen_left", "unseen_right", "unseen_high",
                                                                   "unseen_low"]


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("calvin_artifacts")


@pytest.fixture(scope="module")
def demos(root):
    """One expert demo of TASK through the demos stage (seeded scene 0, SIZE px)."""
    from pipeline.demos import DemosConfig, generate
    out = generate(DemosConfig(suite="calvin", tasks=TASK, n=1, workers=1, image_size=SIZE, artifacts=str(root)))
    return Path(out[TASK]["file"])


def test_coverage_stage_runs_the_calvin_expert(root):
    from pipeline.coverage import coverage
    rows = coverage("calvin", TASK, episodes=1, first=3, workers=1, artifacts=str(root))
    assert rows[0]["successes"] == 1 and rows[0]["init_states"] == [3]
    md = (root / "reports" / "expert_coverage_calvin.md").read_text()
    assert "| 4 | turn_on_led | 1/1 (100%)" in md
    from cache.store import code_version
    cells = [c.strip() for c in next(x for x in md.splitlines() if "turn_on_led" in x).strip("|").split("|")]
    assert float(cells[4]) == pytest.approx(rows[0]["seconds"], abs=0.06) and cells[5] == "3"   # s / episode
    assert cells[7].startswith(f"{code_version()}, 20") and rows[0]["code_version"] == code_version()
    with pytest.raises(ValueError, match="unknown placement 'fixed' for CALVIN; valid: seeded, wide"):
        coverage("calvin", TASK, episodes=1, workers=1, artifacts=str(root), placement="fixed")


def test_demo_file_layout_and_states_rerender(demos):
    from sims.calvin.env import CalvinEnv
    with DemoFile(demos) as f:
        assert f.keys == ["demo_0"] and f.language == "press the button to turn on the led light"
        assert f.env_args["type"] == "calvin" and f.image_convention == "opengl"
        d = f.demo(0)
        attrs = f.attrs("demo_0")
    T = len(d)
    assert 10 < T < 80 and d.actions.shape == (T, 7) and d.states.shape == (T, 47)
    assert d.agentview.shape == d.wrist.shape == (T, SIZE, SIZE, 3)
    assert d.robot_states.shape == (T, 15) and d.proprio.shape == (T, 8)
    assert (attrs["expert_placement"], attrs["expert_placement_seed"], attrs["expert_try"]) == ("seeded", 0, 0)
    with CalvinEnv(TASK, image_size=SIZE) as env:
        obs = env.reset(0)
        assert np.array_equal(obs["state"], d.states[0]) and np.array_equal(obs["proprio"], d.proprio[0])
        for t in (0, T // 2, T - 1):   # images are a function of the stored state
            assert np.array_equal(env.render_camera(d.states[t]), d.agentview[t]), t
            assert np.array_equal(env.render_camera(d.states[t], "wrist"), d.wrist[t]), t


def test_render_stage_rerenders_calvin_demos_at_an_unseen_view(demos):
    from pipeline.render import main
    from formats.demos import view_path
    main(["--suite", "calvin", "--views", "unseen_left", "--data", str(demos.parent)])
    import h5py
    with h5py.File(view_path(demos, "unseen_left")) as f, DemoFile(demos) as df:
        imgs = f["data/demo_0/obs/agentview_rgb"][()][:, ::-1]   # stored OpenGL-style, like the demo file
        assert f["data"].attrs["view"] == "unseen_left" and f["data"].attrs["camera_K"].shape == (3, 3)
        d = df.demo(0)
    assert imgs.shape == d.agentview.shape and np.abs(imgs.astype(int) - d.agentview).mean() > 5
    from sims.calvin.env import CalvinEnv
    with CalvinEnv(TASK, image_size=SIZE) as env:                  # the simulator's frames at that view
        env.reset(0)
        env.set_view("unseen_left")
        for t in (0, len(d.states) // 2, len(d.states) - 1):
            assert np.array_equal(imgs[t], env.render_camera(d.states[t])), t


@pytest.fixture(scope="module")
def ckpt(demos, root):
    from pipeline.features import FeaturesConfig, run
    from pipeline.train import TrainStageConfig, run as train
    store = run(FeaturesConfig(suite="calvin", backbone="vggt-tiny", image_size=SIZE, batch=8, artifacts=str(root)),
                progress=False).path
    return train(TrainStageConfig(suite="calvin", store=str(store), steps=4, batch=4, val_every=100, ckpt_every=100,
                                  log_every=1, threads=2, artifacts=str(root)), progress=False)


def test_features_default_sizes_follow_the_simulator():
    from pipeline.features import FeaturesConfig, resolved
    c = resolved(FeaturesConfig(suite="calvin"))
    assert (c.image_size, c.policy_image_size) == (196, 200)
    o = resolved(FeaturesConfig(suite="object"))
    assert (o.image_size, o.policy_image_size) == (126, 128)   # LIBERO's, unchanged


def test_train_and_eval_on_calvin_original_and_unseen(ckpt):
    from pipeline.eval import EvalConfig, evaluate
    from policy.checkpoint import load_checkpoint
    ck = load_checkpoint(ckpt)
    assert ck["suite"] == "calvin" and ck["store_fingerprint"]["source_image_size"] == SIZE
    assert ck["tasks"][0]["state_size"] == 47 and len(ck["tasks"][0]["object_state_index"]) == 24
    out = evaluate(EvalConfig(suite="calvin", ckpt=str(ckpt), views="original,unseen_left", episodes=1, max_steps=3,
                              workers=1), progress=False)
    data = json.loads((out / "eval.json").read_text())
    assert data["meta"]["placement"] == "seeded" and data["meta"]["first"] == 100_000
    eps = data["episodes"]
    assert sorted(eps) == [f"{TASK}|original|100000", f"{TASK}|unseen_left|100000"]
    assert all(e["steps"] == 3 and e["failure"] == "step limit" for e in eps.values())
    assert "| turn_on_led |" in (out / "results.md").read_text()


def test_eval_refuses_a_policy_of_the_other_simulator(ckpt, tmp_path):
    import torch

    from pipeline.eval import EvalConfig, evaluate
    from policy.checkpoint import load_checkpoint
    with pytest.raises(ValueError, match=r"is a CALVIN env D policy \(suite 'calvin'\); it cannot run in LIBERO") as e:
        evaluate(EvalConfig(suite="object", ckpt=str(ckpt)), progress=False)
    assert "\n" not in str(e.value)
    ck = load_checkpoint(ckpt)
    ck["suite"] = "object"
    path = tmp_path / "libero" / "last.pt"
    path.parent.mkdir()
    torch.save(ck, path)
    with pytest.raises(ValueError, match=r"is a LIBERO policy \(suite 'object'\); it cannot run in CALVIN env D") as e:
        evaluate(EvalConfig(suite="calvin", ckpt=str(path)), progress=False)
    assert "\n" not in str(e.value)


# ---- the official dataset's layout --------------------------------------------------------------
def write_split(split: Path, episodes, annotations, drop_key: str | None = None) -> None:
    """A tiny split in CALVIN's layout: frames episode_XXXXXXX.npz, ep_start_end_ids.npy, auto_lang_ann.npy."""
    rng = np.random.default_rng(0)
    split.mkdir(parents=True)
    for start, end in episodes:
        for j in range(start, end + 1):
            robot = np.r_[0.1 * j, 0.2, 0.5, np.pi, 0.0, 1.5, 0.07, rng.uniform(-1, 1, 7), 1.0].astype(np.float32)
            frame = {"rgb_static": rng.integers(0, 255, (200, 200, 3), dtype=np.uint8),
                     "rgb_gripper": rng.integers(0, 255, (84, 84, 3), dtype=np.uint8),
                     "robot_obs": robot, "scene_obs": rng.uniform(0, 0.2, 24).astype(np.float32),
                     "rel_actions": np.r_[rng.uniform(-1, 1, 6), 1.0 if j % 2 else -1.0].astype(np.float32),
                     "actions": np.zeros(7, np.float32)}
            frame.pop(drop_key, None)
            np.savez_compressed(split / f"episode_{j:07d}.npz", **frame)
    np.save(split / "ep_start_end_ids.npy", np.array(episodes))
    (split / "lang_annotations").mkdir()
    ann = {"language": {"ann": [a[2] for a in annotations], "task": [a[0] for a in annotations],
                        "emb": np.zeros((len(annotations), 1, 384), np.float32)},
           "info": {"episodes": [], "indx": [a[1] for a in annotations]}}
    np.save(split / "lang_annotations" / "auto_lang_ann.npy", ann, allow_pickle=True)


def test_official_dataset_windows_become_demo_files(tmp_path):
    from pipeline.demos import DemosConfig, generate
    from sims.calvin.env import full_state
    src = tmp_path / "task_D_D"
    annotations = [("open_drawer", (1, 4), "pull the drawer"), ("turn_on_led", (8, 12), "crosses a boundary"),
                   ("turn_on_led", (11, 14), "press the button"), ("open_drawer", (2, 6), "open the drawer"),
                   ("stack_block", (0, 3), "not one of the 8 tasks"), ("open_drawer", (12, 15), "third window")]
    write_split(src / "training", [(0, 9), (10, 15)], annotations)
    out = tmp_path / "demos"
    res = generate(DemosConfig(suite="calvin", tasks="open_drawer,turn_on_led", n=2, source=str(src), data=str(out)))
    assert {k: v["demos"] for k, v in res.items()} == {"open_drawer": 2, "turn_on_led": 1}
    with DemoFile(out / "open_drawer_demo.hdf5") as f:
        assert len(f) == 2 and f.language == "pull the handle to open the drawer"   # the task's instruction
        d = f.demo(1)
        a = f.attrs("demo_1")
    assert (a["source_frames"], a["source_annotation"], a["source"]) == ("2-6", "open the drawer", "calvin_dataset")
    frames = [np.load(src / "training" / f"episode_{j:07d}.npz") for j in range(2, 7)]
    assert np.array_equal(d.actions, np.stack([z["rel_actions"] for z in frames]).astype(np.float64))
    assert np.array_equal(d.states, full_state(np.stack([np.r_[z["robot_obs"], z["scene_obs"]] for z in frames])))
    assert np.array_equal(d.agentview, np.stack([z["rgb_static"] for z in frames]))
    assert d.wrist.shape == (5, 200, 200, 3) and d.states.shape == (5, 47)
    assert np.allclose(d.proprio, np.stack([z["robot_obs"][[0, 1, 2, 3, 4, 5, 6, 14]] for z in frames]))
    assert np.allclose(d.states[:, 39], d.states[:, 6] / 2) and np.array_equal(d.states[:, 41:47], d.states[:, 0:6])
    # a rerun keeps complete files; a smaller image size resizes both cameras
    generate(DemosConfig(suite="calvin", tasks="open_drawer", n=2, source=str(src), data=str(out)))
    small = generate(DemosConfig(suite="calvin", tasks="turn_on_led", n=1, source=str(src / "training"),
                                 data=str(tmp_path / "small"), image_size=64))
    with DemoFile(small["turn_on_led"]["file"]) as f:
        assert f.demo(0).wrist.shape == (4, 64, 64, 3) and f.demo(0).agentview.shape == (4, 64, 64, 3)


def test_official_dataset_errors_name_the_file_and_key(tmp_path):
    from pipeline.demos import DemosConfig, generate
    with pytest.raises(FileNotFoundError, match="no lang_annotations/auto_lang_ann.npy"):
        generate(DemosConfig(suite="calvin", source=str(tmp_path), data=str(tmp_path / "o")))
    write_split(tmp_path / "s", [(0, 3)], [("open_drawer", (0, 3), "x")], drop_key="scene_obs")
    with pytest.raises(ValueError, match=r"episode_0000000.npz: missing key 'scene_obs'"):
        generate(DemosConfig(suite="calvin", tasks="open_drawer", source=str(tmp_path / "s"), data=str(tmp_path / "o")))
    with pytest.raises(ValueError, match=r"no annotated window .* for task\(s\) turn_off_led"):
        generate(DemosConfig(suite="calvin", tasks="turn_off_led", source=str(tmp_path / "s"), data=str(tmp_path / "o")))
    with pytest.raises(ValueError, match="suite 'object' \\(LIBERO\\) has no dataset importer"):
        generate(DemosConfig(suite="object", source=str(tmp_path / "s"), data=str(tmp_path / "o")))


def test_learn_check_runs_on_calvin(tmp_path):
    """`make learn-check SUITE=calvin`: the same chain on CALVIN (wide scenes, noise-free demos by
    default), tiny settings."""
    from pipeline.learn_check import LearnCheckConfig, run_check
    cfg = LearnCheckConfig(suite="calvin", tasks=TASK, n=1, policies="blind,geoaware", steps=2,
                           state_steps=2, batch=2, views="original", episodes=1, max_steps=3, workers=1,
                           artifacts=str(tmp_path))
    text = run_check(cfg, [], progress=False).read_text()
    assert (cfg.protocol, cfg.noise) == ("wide", 0.0)                           # CALVIN's defaults
    root = tmp_path / "learn-check" / "calvin_wide"
    summary = json.loads((root / "summary.json").read_text())
    assert set(summary["policies"]) == {"blind", "geoaware"} and "CALVIN env D tasks" in text
    eps = json.loads((root / summary["policies"]["geoaware"]["eval"] / "eval.json").read_text())
    assert eps["meta"]["suite"] == "calvin" and eps["meta"]["placement"] == "wide"
    assert [e["episode"] for e in eps["episodes"].values()] == [100000]        # held-out scene


def test_analyze_on_calvin_gives_cosine_one_at_the_training_view(ckpt, demos, tmp_path):
    from pipeline.analyze import AnalyzeConfig, analyze
    out = analyze(AnalyzeConfig(suite="calvin", ckpt=str(ckpt), data=str(demos.parent), views="original,unseen_high",
                                frames=4, tsne=False, artifacts=str(tmp_path)), progress=False)
    runs = json.loads((out / "analysis.json").read_text())["runs"]
    for name, r in runs.items():
        assert r["views"]["original"]["cosine"] == pytest.approx(1.0, abs=1e-6), name
        assert r["views"]["unseen_high"]["cosine"] < 1 - 1e-5, name


def test_oracle_backbone_on_calvin_stored_equals_live_and_evaluates(demos, root):
    """make features BACKBONE=oracle on a CALVIN demo (both cameras' depth and TinyRenderer segmentation
    re-rendered from the stored states) equals the rollout policy's live tokens to the bit; the task's
    target link (the button) is in view; make eval runs the oracle policy through the worker pool."""
    import torch

    from cache.reader import TokenReader
    from cache.store import FeatureStore
    from pipeline.eval import EvalConfig, evaluate
    from pipeline.features import FeaturesConfig, run
    from pipeline.train import TrainStageConfig, run as train
    from policy.backbones.oracle import CHANNELS
    from policy.checkpoint import load_checkpoint
    from policy.rollout import RolloutPolicy
    from sims.calvin.env import CalvinEnv
    store_path = run(FeaturesConfig(suite="calvin", backbone="oracle", image_size=SIZE, artifacts=str(root)),
                     progress=False).path
    store = FeatureStore(store_path)
    assert store_path.name == f"oracle-v3_{SIZE}px_fp16.zarr" and (store.V, store.L, store.P, store.C) == (2, 1, 16, 37)
    ck = train(TrainStageConfig(suite="calvin", store=str(store_path), steps=2, batch=4, val_every=100, ckpt_every=100,
                                log_every=1, threads=2, run_name="oracle_calvin", artifacts=str(root)), progress=False)
    policy = RolloutPolicy(load_checkpoint(ck), torch.device("cpu"))
    d = DemoFile(demos).demo(0)
    T = len(d.states)
    raw, _ = TokenReader(store, threads=1).read(np.array([0, 0]), np.array([0, T - 1]))
    assert raw[:, :, 0, :, CHANNELS.index("frac_target")].max() > 0     # the button's link is seen
    with CalvinEnv(TASK, image_size=SIZE, **dict(policy.env_options())) as env:
        env.reset(0)
        for j, t in enumerate((0, T - 1)):
            live = policy.observe([env.render_state(d.states[t])], [TASK])["tokens"][0].numpy()
            np.testing.assert_array_equal(live, raw[j].astype(np.float32))
    out = evaluate(EvalConfig(suite="calvin", ckpt=str(ck), views="original,unseen_left", episodes=1, max_steps=2,
                              workers=1), progress=False)
    eps = json.loads((out / "eval.json").read_text())["episodes"]
    assert sorted(e["steps"] for e in eps.values()) == [2, 2]


def test_calvin_gymnasium_environment_spaces_and_seeded_resets():
    """geoaware/CALVIN-D-v0 (sims/gym_env.py) with a moved static camera and wide placements: observations and
    steps lie in the declared spaces, a seed gives the same first observation twice, and gymnasium's full
    check_env passes (a same-seed reset then step is bit-identical: CalvinEnv.reset empties the contact
    manifolds restoreState keeps, and overlapping pairs are sorted; sims/calvin/env.py)."""
    import gymnasium
    from gymnasium.utils.env_checker import check_env

    import sims.gym_env  # noqa: F401 - registers the ids
    env = gymnasium.make("geoaware/CALVIN-D-v0", task=TASK, view="unseen_left", placement="wide", image_size=SIZE)
    a, info = env.reset(seed=3)
    b, _ = env.reset(seed=3)
    assert env.observation_space.contains(a)
    assert np.array_equal(a["agentview"], b["agentview"]) and np.array_equal(a["state"], b["state"])
    assert a["agentview"].shape == (SIZE, SIZE, 3) and info["placement"] == "wide"
    assert info["instruction"] == "press the button to turn on the led light"
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs) and reward == 0.0 and not (terminated or truncated)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # its notes on the unbounded proprio / state boxes
        check_env(env.unwrapped, skip_render_check=False)
    env.close()
