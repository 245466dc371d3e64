"""The privileged-state control and the learn-check path (one task, a handful of steps)."""
import dataclasses
import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from cache.store import FeatureStore
from conftest import train_run
from policy.checkpoint import build_from_checkpoint, load_checkpoint
from formats.demos import DemoFile, list_demo_files
from sims.libero.privileged import object_state, object_state_layout, position_offsets


def test_object_state_layout_reads_object_poses_from_the_flat_state(object_env):
    env = object_env
    index, names = object_state_layout(env.sim.model)
    # LIBERO-Object task 0: 7 free objects x (pos 3 + quat 4), no robot joint among them
    assert len(index) == 49 and not any(n.startswith(("robot0_", "gripper0_")) for n in names)
    assert position_offsets(names) == [0, 7, 14, 21, 28, 35, 42]
    state = env.sim_state()
    obj = object_state(state[None], index, 52)[0]
    body = env.sim.model.body_name2id("alphabet_soup_1_main")
    assert np.allclose(obj[:3], env.sim.data.body_xpos[body], atol=1e-6)        # first object's position
    assert np.allclose(obj[3:7], env.sim.data.body_xquat[body], atol=1e-6)      # and orientation (wxyz)
    assert np.all(obj[49:] == 0)                                                 # zero padding


def test_state_layout_keeps_the_objects_of_interest_in_their_order(object_env):
    env = object_env
    assert env.objects_of_interest == ("alphabet_soup_1", "basket_1")
    index, names = object_state_layout(env.sim.model, ["basket_1", "alphabet_soup_1"])
    assert len(index) == 14 and names[0] == "basket_1_joint0[0]" and names[7] == "alphabet_soup_1_joint0[0]"
    assert position_offsets(names) == [0, 7]
    obj = object_state(env.sim_state()[None], index, 14)[0]
    for k, body in ((0, "basket_1_main"), (7, "alphabet_soup_1_main")):
        assert np.allclose(obj[k:k + 3], env.sim.data.body_xpos[env.sim.model.body_name2id(body)], atol=1e-6)
    assert object_state_layout(env.sim.model, ["no_such_object"]) == ([], [])


def test_store_holds_the_object_state_of_every_step(tiny_store, cache_demo_dir):
    store = FeatureStore(tiny_store)
    assert store.state_dim == 14                  # task 0's objects of interest: alphabet soup, basket
    index = store.tasks[0]["object_state_index"]
    with DemoFile(list_demo_files(cache_demo_dir)[0]) as df:
        d = df.demo(store.demos[2].key)
    got = np.asarray(store.root["object_state"][2, :store.lengths[2]])
    assert np.allclose(got, d.states[:, index].astype(np.float32))
    assert np.all(np.asarray(store.root["object_state"][2, store.lengths[2]:]) == 0)


def test_state_policy_trains_without_tokens_and_normalises_its_input(tiny_store, tmp_path):
    ckpt = train_run(tiny_store, tmp_path / "st", policy="state", steps=150, batch=16, val_frac=0.0, log_every=10,
                     val_every=1000, ckpt_every=1000, threads=2)
    rows = [json.loads(x) for x in (ckpt.parent / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["train_loss"] < rows[0]["train_loss"] / 5, (rows[0], rows[-1])
    ck = load_checkpoint(ckpt)
    assert ck["inputs"] == ["state"]
    assert ck["policy_config"]["name"] == "state" and ck["policy_config"]["state_dim"] == 14
    assert ck["policy_config"]["state_pos_offsets"] == [0, 7]
    model = build_from_checkpoint(ck)
    # + each object's offset to the hand, coarse (/ 10 cm) and fine (tanh of / 1 cm)
    assert ck["policy_config"]["state_fine_scale"] == 0.01
    assert model.state_encoder[0].in_features == 14 + 2 * 3 * 2
    fs = FeatureStore(tiny_store)                 # val_frac 0: the statistics are over every demo's real steps
    st = np.concatenate([np.asarray(fs.root["object_state"][i, :n]) for i, n in enumerate(fs.lengths)])
    assert len(st) == sum(fs.lengths) < fs.T_max * len(fs.lengths)    # the padding would shift a mean over all rows
    assert torch.allclose(model.state_mean, torch.tensor(ck["normalization"]["state_mean"]))
    assert float(model.state_std.min()) >= model.STATE_STD_FLOOR * 0.999  # constant coordinates are not blown up
    assert np.allclose(ck["normalization"]["state_mean"], st.mean(0), atol=1e-5)
    assert np.allclose(ck["normalization"]["state_std"], st.std(0), atol=1e-5)


def test_fine_offsets_resolve_millimetres_that_the_coarse_copy_hardly_shows():
    from policy.controls import StatePolicy
    from policy.trunk_policy import PolicyConfig
    torch.manual_seed(0)
    coarse, fine = (StatePolicy(PolicyConfig(name="state", state_dim=7, state_pos_offsets=[0], state_fine_scale=s))
                    for s in (0.0, 0.01))
    assert coarse.state_encoder[0].in_features == 10 and fine.state_encoder[0].in_features == 13
    proprio = torch.zeros(2, 8)
    state = torch.zeros(2, 7)
    state[1, 1] = 0.003                                     # the object 3 mm off the hand in y
    seen = {}

    def grab(module, inputs, output):
        seen["x"] = inputs[0]
    fine.state_encoder[0].register_forward_hook(grab)
    fine.observation({"state": state}, torch.zeros(2, 384), proprio)
    d = (seen["x"][1] - seen["x"][0]).abs()
    assert abs(float(d[7 + 1]) - 0.03) < 1e-5                       # coarse copy: 3 mm / 10 cm
    assert abs(float(d[10 + 1]) - np.tanh(0.3)) < 1e-5              # fine copy: tanh(3 mm / 1 cm)
    assert float(torch.tanh(torch.tensor(0.5 / 0.01))) > 0.999      # and saturates far away (50 cm)
    # checkpoints written before the fine copy existed load as before (the config field defaults to 0)
    assert PolicyConfig.from_dict({k: v for k, v in fine.cfg.to_dict().items() if k != "state_fine_scale"}).state_fine_scale == 0.0


def test_learn_check_end_to_end_small(cache_demo_dir, tmp_path):
    from pipeline.learn_check import LearnCheckConfig, run_check
    root = tmp_path / "learn-check" / "fixed"
    shutil.copytree(cache_demo_dir, root / "demos" / "object")   # six short real demos of task 0: reused
    cfg = LearnCheckConfig(protocol="fixed", tasks="0", n=6, steps=3, state_steps=3, batch=4, episodes=2,
                           random_weight_episodes=1, max_steps=3, workers=1, analyze_frames=4, artifacts=str(tmp_path))
    report = run_check(cfg, ["--tasks", "0"], progress=False)
    text = report.read_text()
    assert "RANDOM WEIGHTS" in text and "DIAGNOSTIC" in text
    summary = json.loads((root / "summary.json").read_text())
    assert set(summary["policies"]) == {"geoaware", "state", "blind"}
    # make analyze of the vision policy (not of the controls): its numbers in the report and summary.json
    emb = summary["policies"]["geoaware"]["embedding"]
    assert set(emb["views"]) == {"unseen_left"} and "embedding" not in summary["policies"]["state"]
    a = json.loads((root / emb["analysis"] / "analysis.json").read_text())
    (run,) = a["runs"].values()
    assert a["meta"]["frames"] == 4 and run["views"]["unseen_left"]["cosine"] == emb["views"]["unseen_left"]["cosine"]
    assert run["views"]["original"]["cosine"] > 0.9999 and -1 <= emb["views"]["unseen_left"]["cosine"] < 0.9999
    row = next(ln for ln in text.splitlines() if ln.startswith("| GeoAware") and "`unseen_left`" in ln)
    assert f"{emb['views']['unseen_left']['cosine']:.3f}" in row and "make analyze" in text
    for p in summary["policies"].values():                                             # the check's loss: L1
        assert p["run"].endswith("_mlp-l1_s0_3")
        assert load_checkpoint(root / p["run"] / "last.pt")["policy_config"]["head_config"] == {"loss": "l1"}
    assert "MLP head (L1 loss)" in text
    for name, p in summary["policies"].items():
        assert p["steps"] == 3 and set(p["success"]) == {"original", "unseen_left"}
        data = json.loads((root / p["eval"] / "eval.json").read_text())               # paths relative to the root
        eps = data["episodes"]
        assert all(e["steps"] == 3 for e in eps.values())                             # step limit 3
        # controls: view-independent, 2 episodes; the random-weight policy: its first 1 episode at each of 2 views
        assert len(eps) == 2 and ({e["episode"] for e in eps.values()} == ({0, 1} if name in ("state", "blind") else {0}))
        for view, rate in p["success"].items():                                       # the report's rates are the episodes'
            got = [e["success"] for e in eps.values() if data["meta"]["view_independent"] or e["view"] == view]
            assert rate == sum(got) / len(got) == 0.0                                 # 3 steps cannot succeed
    assert (root / "curves.png").stat().st_size > 1000
    assert text.count("| GeoAware") == 2 and text.count("| **GeoAware") == 1   # a task row, the all row, the embedding row
    assert text.count("| state control") == 1 and text.count("| blind control") == 1
    assert "does NOT beat the blind control" in text and "Protocol: state control - blind control = +0.0" in text
    assert "0% (0/1, 0-79)" in text and "0% (0/2, 0-66)" in text                     # geoaware 1 episode, controls 2
    assert "2 episodes per task and view (geoaware: the first 1 of each task, `--random-weight-episodes`)" in text
    assert "vs blind over 1 paired episodes" in text and "+0.0 points (2 paired episodes" in text
    assert "no target (random weights)" in text and "target >= 50%" not in text   # the state control keeps its 80%
    assert "`original` - `unseen_left` = +0.0 points over 1 paired episodes" in text and len(summary["view_drops"]) == 1
    # a rerun finds every stage complete and keeps the times of the run that did the work
    first = json.loads((root / "times.json").read_text())
    run_check(cfg, ["--tasks", "0"], progress=False)
    assert json.loads((root / "times.json").read_text()) == first
    # digests of what the trainings read: equal on the rerun, changed by one action moved 1e-3
    from formats.demos import demo_path, trajectory_digest
    digests = json.loads((root / "summary.json").read_text())["digests"]
    assert digests == summary["digests"] and "Digests (two runs with equal digests" in text
    (task, digest), = digests["demos"].items()
    f = demo_path(root / "demos" / "object", task)
    assert trajectory_digest(f) == digest and len(digest) == len(digests["store"]) == 16
    with h5py.File(f, "r+") as h:
        h["data/demo_0/actions"][0, 0] += 1e-3
    assert trajectory_digest(f) != digest
    store = FeatureStore(root / summary["store"], mode="r+")
    store.root["actions"][0, 0, 0] += 1e-3
    assert FeatureStore(root / summary["store"]).inputs_digest() != digests["store"]
    # --controls-from: a second check on the same demos reuses the state and blind episodes (nothing trained),
    # and is refused once its demos differ from those the controls trained on
    other = tmp_path / "other"
    shutil.copytree(cache_demo_dir, other / "learn-check" / "fixed" / "demos" / "object")
    reuse = dataclasses.replace(cfg, artifacts=str(other), policies="state,blind", controls_from=str(root))
    text2 = run_check(reuse, [], progress=False).read_text()
    assert "**Controls reused**" in text2 and not (other / "learn-check" / "fixed" / "runs").exists()
    s2 = json.loads((other / "learn-check" / "fixed" / "summary.json").read_text())
    assert s2["policies"]["state"]["success"] == summary["policies"]["state"]["success"]
    assert s2["policies"]["blind"]["train_loss_last"] == summary["policies"]["blind"]["train_loss_last"]
    with pytest.raises(ValueError, match=r"its state control trained 3 steps, this run's budget is 5"):
        run_check(dataclasses.replace(reuse, state_steps=5), [], progress=False)
    with h5py.File(demo_path(other / "learn-check" / "fixed" / "demos" / "object", task), "r+") as h:
        h["data/demo_0/actions"][0, 0] += 1e-3
    with pytest.raises(ValueError, match="the controls must have trained on the same demos"):
        run_check(reuse, [], progress=False)


def test_learn_check_refuses_an_unknown_loss_and_names_runs_by_it():
    from pipeline.learn_check import LearnCheckConfig, check_config, head_tag
    with pytest.raises(ValueError, match="unknown loss 'huber'; valid: mse, nll, l1"):
        check_config(LearnCheckConfig(loss="huber"))
    with pytest.raises(ValueError, match="random_weight_episodes must be >= 1, got 0"):
        check_config(LearnCheckConfig(random_weight_episodes=0))
    with pytest.raises(ValueError, match="unknown baku_aug 'crop'; valid: none, shift"):
        check_config(LearnCheckConfig(baku_aug="crop"))
    with pytest.raises(ValueError, match="unknown baku_schedule 'step'; valid: constant, cosine"):
        check_config(LearnCheckConfig(baku_schedule="step"))
    with pytest.raises(ValueError, match="baku_lr must be > 0, got 0.0"):
        check_config(LearnCheckConfig(baku_lr=0.0))
    with pytest.raises(ValueError, match=r"baku_warmup must be in \[0, baku_steps=100\), got 100"):
        check_config(LearnCheckConfig(baku_schedule="cosine", baku_steps=100, baku_warmup=100))
    check_config(LearnCheckConfig(baku_steps=100, baku_warmup=100))        # warm-up unused by the constant schedule
    from pipeline.learn_check import recipe_tag
    assert recipe_tag("none", 1e-4, 1e-4, 0, False) == ""
    assert recipe_tag("shift", 3e-4, 1e-4, 500, True) == "_shift_lr0.0003_cos500"
    assert recipe_tag("none", 1e-4, 1e-4, 0, False, 64, 32) == ""                  # the frame policies' defaults
    assert recipe_tag("none", 1e-4, 1e-4, 0, False, 128, 32) == "_128px"           # never resumes a 64 px run
    assert recipe_tag("none", 1e-4, 1e-4, 0, False, 128, 16) == "_128px_b16"
    assert head_tag(LearnCheckConfig(loss="mse")) == "mlp" and head_tag(LearnCheckConfig(loss="l1")) == "mlp-l1"


def test_learn_check_trains_baku_and_evo0_on_their_own_stores(cache_demo_dir, tmp_path):
    from pipeline.learn_check import LearnCheckConfig, run_check
    root = tmp_path / "learn-check" / "fixed"
    shutil.copytree(cache_demo_dir, root / "demos" / "object")
    cfg = LearnCheckConfig(protocol="fixed", tasks="0", n=6, policies="blind,baku,evo0", state_steps=2, baku_steps=2,
                           baku_batch=2, baku_image_size=32, baku_aug="shift", baku_lr=3e-4, baku_schedule="cosine",
                           baku_warmup=1, views="original", episodes=1, max_steps=2, workers=1, artifacts=str(tmp_path))
    text = run_check(cfg, [], progress=False).read_text()
    summary = json.loads((root / "summary.json").read_text())
    assert set(summary["policies"]) == {"blind", "baku", "evo0"} and summary["policies"]["baku"]["steps"] == 2
    assert not (root / "analysis").exists() and "Visual embedding" not in text      # one view: no analysis to make
    ck = load_checkpoint(root / summary["policies"]["baku"]["run"] / "last.pt")
    assert summary["policies"]["baku"]["run"].endswith("learncheck_baku_mlp-l1_shift_lr0.0003_cos1_32px_b2_s0_2")
    assert summary["policies"]["blind"]["run"].endswith("learncheck_blind_mlp-l1_s0_2")   # the control's recipe is untouched
    tc = ck["train_config"]
    assert (tc["lr"], tc["warmup"], tc["cosine"], tc["aug"]) == (3e-4, 1, True, "shift")
    blind_tc = load_checkpoint(root / summary["policies"]["blind"]["run"] / "last.pt")["train_config"]
    assert (blind_tc["lr"], blind_tc["warmup"], blind_tc["cosine"]) == (1e-4, 0, False)
    from policy.training import TrainConfig, lr_at                                    # the schedule the recipe trains with
    recipe = TrainConfig(**{**tc, "steps": 8000, "warmup": 500})
    assert lr_at(0, recipe) == pytest.approx(3e-4 / 500) and lr_at(500, recipe) == pytest.approx(3e-4)
    assert lr_at(7999, recipe) < 1e-9
    assert "lr 0.0003 (warm-up 1, cosine to 0), augmentation shift" in text
    assert ck["inputs"] == ["images"] and FeatureStore(ck["store"]).image_size == 32 and not FeatureStore(ck["store"]).has_tokens
    assert "| **BAKU" in text and "BAKU (ResNet-18 + FiLM trained from scratch on frames) on `original`" in text
    evo = load_checkpoint(root / summary["policies"]["evo0"]["run"] / "last.pt")     # tokens of the last layer + frames
    fused = FeatureStore(evo["store"])
    assert sorted(evo["inputs"]) == ["images", "tokens"] and fused.has_tokens and fused.image_size == 32
    assert list(evo["layers"]) == [3]                                                  # vggt-tiny's final layer (depth 4)
    assert summary["policies"]["evo0"]["steps"] == 2 and "Evo-0 BAKU" in text and "no target (random weights)" in text


def test_baku_views_trains_baku_on_the_demos_seen_from_drawn_cameras_too(cache_demo_dir, tmp_path, object_env):
    """POLICY=baku_views: the extra cameras are drawn once (extra_views.json, kept for reruns) by the pretraining
    cameras' rule, none within 10 degrees of an evaluation view; the demos are re-rendered there (make render's
    files, next to the demos), and BAKU's recipe trains on a store of the demos at `original` and at each drawn
    camera (twice the demos for one camera), then evaluates as BAKU does. Suites without LIBERO's orbit family
    and baku_extra_views < 1 are refused."""
    from formats.demos import view_path
    from pipeline.learn_check import LearnCheckConfig, check_config, run_check
    from sims.libero.multiview import check_camera_held_out, reference_angles
    from sims.views import View
    root = tmp_path / "learn-check" / "fixed"
    shutil.copytree(cache_demo_dir, root / "demos" / "object")
    cfg = LearnCheckConfig(protocol="fixed", tasks="0", n=6, policies="blind,baku_views", baku_extra_views=1, state_steps=2,
                           baku_steps=2, baku_batch=2, baku_image_size=32, views="original", episodes=1, max_steps=2,
                           workers=1, artifacts=str(tmp_path))
    text = run_check(cfg, [], progress=False).read_text()
    summary = json.loads((root / "summary.json").read_text())
    drawn = json.loads((root / "extra_views.json").read_text())["views"]
    assert len(drawn) == 1 and summary["policies"]["baku_views"]["extra_views"] == [drawn[0]["name"]]
    view = View(**drawn[0])
    assert check_camera_held_out(object_env, view, reference_angles(object_env)) is None
    assert view_path(next((root / "demos" / "object").glob("*_demo.hdf5")), view.name).is_file()
    ck = load_checkpoint(root / summary["policies"]["baku_views"]["run"] / "last.pt")
    store = FeatureStore(ck["store"])
    assert ck["inputs"] == ["images"] and ck["train_config"]["policy"] == "baku" and "_xv1-" in store.path.name
    assert [d.view for d in store.demos] == [""] * 6 + [view.name] * 6
    assert summary["policies"]["baku_views"]["run"].endswith("learncheck_baku_views_mlp-l1_32px_b2_s0_2")
    assert "BAKU trained on the demos seen from extra drawn cameras too" in text and f"`{view.name}`" in text
    assert "render views" in summary["minutes"] and "frames views" in summary["minutes"]
    run_check(cfg, [], progress=False)                                   # a rerun: the same cameras, nothing redrawn
    assert json.loads((root / "extra_views.json").read_text())["views"] == drawn
    with pytest.raises(ValueError, match="policy baku_views draws its cameras from LIBERO's orbit family"):
        check_config(LearnCheckConfig(suite="calvin", policies="blind,baku_views"))
    with pytest.raises(ValueError, match="baku_extra_views must be >= 1 for policy baku_views, got 0"):
        check_config(LearnCheckConfig(policies="blind,baku_views", baku_extra_views=0))


def test_state_control_refuses_a_store_without_finite_object_states(tiny_store, tmp_path):
    """Demos without simulator states (imported from LeRobot: NaN placeholders) cannot train POLICY=state."""
    import zarr
    copy = tmp_path / "nan.zarr"
    shutil.copytree(tiny_store, copy)
    arr = zarr.open_array(str(copy / "object_state"), mode="r+")
    arr[1, 0, 0] = np.nan
    with pytest.raises(ValueError, match="object state of 1 demo file.* is not finite"):
        train_run(copy, tmp_path / "st", policy="state", steps=2, batch=4, val_frac=0.0, threads=2)


def test_make_demo_smoke_run_end_to_end_small(cache_demo_dir, tmp_path):
    """`make demo` (pipeline/smoke.py) runs its chain: demos (found complete), features, training, eval, report."""
    from pipeline.smoke import SmokeConfig, run_smoke
    root = tmp_path / "smoke"
    shutil.copytree(cache_demo_dir, root / "demos" / "object")
    report = run_smoke(SmokeConfig(tasks="0", n=6, steps=2, batch=4, views="original", episodes=1, max_steps=2,
                                   workers=1, artifacts=str(tmp_path)), progress=False)
    text = report.read_text()
    assert "RANDOM WEIGHTS" in text and "2 steps, batch 4" in text
    data = json.loads(next((root / "runs").glob("smoke_tiny_2/eval/*/eval.json")).read_text())
    assert len(data["episodes"]) == 1 and all(e["steps"] == 2 for e in data["episodes"].values())


def test_an_interrupted_stage_keeps_its_time_and_the_run_that_completes_it_adds_it(tmp_path, monkeypatch):
    import pipeline.learn_check as lc
    clock = iter([0.0, 300.0, 1000.0, 1600.0, 2000.0, 2001.0])    # perf_counter at each stage's start and end
    monkeypatch.setattr(lc.time, "perf_counter", lambda: next(clock))

    def interrupted():
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        lc.Stages("t", tmp_path)("demos", interrupted)                 # ran 300 s, then Ctrl-C
    assert json.loads((tmp_path / "times_partial.json").read_text()) == {"demos": 300.0}
    assert not (tmp_path / "times.json").exists()
    lc.Stages("t", tmp_path)("demos", lambda: None)                     # a new run finishes it in 600 s
    assert json.loads((tmp_path / "times.json").read_text()) == {"demos": 900.0}
    assert json.loads((tmp_path / "times_partial.json").read_text()) == {}
    lc.Stages("t", tmp_path)("demos", lambda: None)                     # found complete (1 s): keeps 900
    assert json.loads((tmp_path / "times.json").read_text()) == {"demos": 900.0}


def test_demo_size_reaches_the_demos_stage_and_make_maps_image_size_onto_it(tmp_path, monkeypatch):
    """learn-check --demo-size 182 renders the demos at 182 px (the default: the simulator's, None here);
    `make learn-check IMAGE_SIZE=182` passes --demo-size 182."""
    import subprocess

    import pipeline.demos as demos
    import pipeline.learn_check as lc
    seen = []
    monkeypatch.setattr(demos, "generate", lambda cfg: seen.append(cfg.image_size))
    stages = lc.Stages("t", tmp_path, "wide")
    stages.demos("0,1", 2, 0.1, 1, 182)
    stages.demos("0,1", 2, 0.1, 1)
    assert seen == [182, None]
    dry = subprocess.run(["make", "-n", "--no-print-directory", "learn-check", "IMAGE_SIZE=182"],
                         cwd=Path(__file__).resolve().parent.parent, capture_output=True, text=True).stdout
    line = [x for x in dry.splitlines() if "-m pipeline learn-check" in x]   # make test runs it inside make
    assert len(line) == 1 and "--demo-size 182" in line[0], dry


def test_fit_diagnostic_sets_training_placements_against_held_out_with_an_unpaired_interval(tmp_path):
    from pipeline.learn_check import LearnCheckConfig, check_config, fit_diagnostic
    from pipeline.stats import unpaired_difference

    def eval_dir(name, wins):          # wins: {task: successes out of len}, episodes 0..n-1
        out = tmp_path / "runs" / "r" / "eval" / name
        out.mkdir(parents=True)
        eps = {f"{t}/original/{e}": {"task": t, "view": "original", "episode": e, "success": e < k}
               for t, (k, n) in wins.items() for e in range(n)}
        (out / "eval.json").write_text(json.dumps({"meta": {"view_independent": False}, "episodes": eps}))
        return out
    fit = eval_dir("fit", {"soup": (9, 10), "cheese": (7, 10)})          # 16/20 on the demos' own scenes
    held = eval_dir("held", {"soup": (1, 20), "cheese": (11, 20)})       # 12/40 held out
    from pipeline.learn_check import outcomes
    res = {"baku": outcomes(held, ["original"])}
    summary = {"policies": {"baku": {}}}
    line, = fit_diagnostic(res, {"baku": fit}, "original", summary, tmp_path)
    d, lo, hi = unpaired_difference(16, 20, 12, 40)
    assert (d, lo, hi) == pytest.approx((0.5, 0.2345, 0.6687), abs=1e-4)  # Wilson (.584, .919), (.181, .455)
    assert "training placements 80% (16/20, 58-92) vs held-out 30% (12/40, 18-45): +50.0 points" in line
    assert f"(95% interval {100 * lo:+.1f} to {100 * hi:+.1f}); per task: cheese 70% (7/10" in line and "soup 90% (9/10" in line
    f = summary["policies"]["baku"]["fit"]
    assert (f["success"], f["episodes"], f["minus_held_out"]) == (0.8, 20, pytest.approx(0.5)) and f["eval"].endswith("fit")
    with pytest.raises(ValueError, match="fit_episodes must be in 0..n=50"):
        check_config(LearnCheckConfig(fit_episodes=51))
    with pytest.raises(ValueError, match="fit_episodes needs a seeded protocol"):
        check_config(LearnCheckConfig(protocol="fixed", fit_episodes=5))


def test_banner_says_random_weights_only_where_a_policy_runs_on_them():
    from pipeline.learn_check import banner
    assert banner("vggt-tiny", ["state", "blind", "geoaware"]).startswith("RANDOM WEIGHTS: the backbone of geoaware is vggt-tiny")
    assert banner("random:vggt-s", ["evo0"]).startswith("RANDOM WEIGHTS: the backbone of evo0 is random:vggt-s")
    assert "RANDOM" not in banner("vggt-tiny", ["state", "blind", "oracle"])
    pre = banner("artifacts/backbones/vggt-s-sim/aggregator.safetensors", ["geoaware", "evo0"])
    assert "RANDOM" not in pre and "vggt-s-sim/aggregator.safetensors" in pre and "geoaware, evo0" in pre


def test_geoaware_random_is_the_random_init_twin_of_a_pretrained_backbone(tmp_path):
    """geoaware_random trains on `random:<config of --backbone>`: refused on a random backbone; its verdict
    pairs GeoAware with it; the labels and RANDOM WEIGHTS follow the backbone."""
    from pipeline.learn_check import LearnCheckConfig, check_config, policy_label, random_weight_policies, verdicts
    from policy.backbones.loading import load_backbone, random_twin
    from safetensors.torch import save_file
    with pytest.raises(ValueError, match="geoaware_random .* needs a pretrained --backbone"):
        check_config(LearnCheckConfig(policies="blind,geoaware,geoaware_random"))
    model = load_backbone("random:vggt-s", device="cpu")
    f = tmp_path / "vggt-s-sim" / "aggregator.safetensors"
    f.parent.mkdir()
    save_file({f"aggregator.{k}": v.contiguous() for k, v in model.aggregator.state_dict().items()}, str(f))
    assert random_twin(f) == "random:vggt-s" and random_twin("vggt-tiny") == "random:vggt-tiny"
    with pytest.raises(FileNotFoundError, match="needs the pretrained file"):
        random_twin(tmp_path / "missing.safetensors")
    cfg = LearnCheckConfig(policies="blind,geoaware,geoaware_random", backbone=str(f))
    assert check_config(cfg) == ["blind", "geoaware", "geoaware_random"]
    assert random_weight_policies(cfg) == ("geoaware_random",)
    assert policy_label("geoaware", str(f)) == "GeoAware (vision, pretrained vggt-s-sim)"
    assert "random-weight vggt-tiny" in policy_label("geoaware", "vggt-tiny")
    keys = [("t", i) for i in range(20)]
    res = {"blind": {"original": {k: False for k in keys}},
           "geoaware": {"original": {k: i < 12 for i, k in enumerate(keys)}},
           "geoaware_random": {"original": {k: i < 2 for i, k in enumerate(keys)}}}
    line = next(x for x in verdicts(res, ["original"], str(f)) if "pretrained backbone - on its random-init twin" in x)
    assert "+50.0 points over 20 paired episodes" in line and "the pretraining helps" in line


def test_the_policies_on_a_pretrained_backbone_file_evaluate_with_that_file(tmp_path):
    """A checkpoint records its backbone's weights hash, not the file: make eval of geoaware and evo0 gets the
    --backbone file (without it eval looked for vggt-1b in the hub cache and stopped the check); the oracle,
    the random twin, the controls and BAKU get none, and on a random-weight backbone nobody does; so for make analyze."""
    from pipeline.learn_check import LearnCheckConfig, eval_config
    f = str(tmp_path / "vggt-s-dpt" / "aggregator.safetensors")
    cfg = LearnCheckConfig(backbone=f, workers=1, protocol="wide")
    got = {p: eval_config(cfg, p, tmp_path / "last.pt", 20).backbone
           for p in ("state", "blind", "geoaware", "geoaware_random", "oracle", "baku", "evo0")}
    assert got == {"state": None, "blind": None, "geoaware": f, "geoaware_random": None, "oracle": None,
                   "baku": None, "evo0": f}
    ec = eval_config(cfg, "geoaware", tmp_path / "last.pt", 20)
    assert (ec.episodes, ec.placement, ec.workers, ec.name) == (20, "wide", 1, "learncheck_wide_20ep")
    assert eval_config(LearnCheckConfig(), "geoaware", tmp_path / "last.pt", 2).backbone is None   # vggt-tiny
    from pipeline.learn_check import analyze_config                      # make analyze of the policies: the same
    assert {p: analyze_config(cfg, p, tmp_path / "last.pt", tmp_path).backbone for p in got} == got
