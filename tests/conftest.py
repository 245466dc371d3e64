"""Shared fixtures. Simulator fixtures are session-scoped: creating a LIBERO scene costs seconds."""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("HF_HUB_OFFLINE", "1")
from sims.threads import passive_openmp  # noqa: E402 - light (no torch); before torch is imported

passive_openmp()  # as pipeline/__main__.py: see there
if int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")) > 1:   # make test: `-n 2`, one core per worker process
    os.environ["OMP_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))
torch_threads = os.environ.setdefault("OMP_NUM_THREADS", "2")
# one-worker simulator pools and run_alone trainings stay in the test's process (sims/threads.py): a spawn
# re-imports torch and the simulators (seconds each time); tests of the process boundary unset it
os.environ.setdefault("GEOAWARE_INLINE", "1")


@pytest.fixture(scope="session")
def object_env():
    """LIBERO-Object task 0, both cameras at 128x128; tests restore the original view when done."""
    from sims.libero.env import LiberoEnv
    env = LiberoEnv("object", 0, image_size=128)
    env.reset(0)
    yield env
    env.close()


@pytest.fixture()
def env(object_env):
    object_env.set_view("original")
    yield object_env
    object_env.set_view("original")


@pytest.fixture(scope="session")
def recorded_demo(object_env):
    """A short real rollout (random actions) recorded from init state 1 of LIBERO-Object task 0."""
    from sims.libero.record import Recorder
    env = object_env
    env.set_view("original")
    obs = env.reset(1)
    rec = Recorder(env)
    rec.start(obs)
    rng = np.random.default_rng(0)
    for t in range(12):
        action = np.r_[rng.uniform(-0.5, 0.5, 6), 1.0 if t > 6 else -1.0]
        rec.add(obs, action)
        obs, _, _ = env.step(action)
    return rec.demo()


@pytest.fixture()
def demo_file(tmp_path, recorded_demo, object_env):
    from formats.demos import DemoWriter, demo_path
    path = demo_path(tmp_path / "demos", object_env.task.name)
    with DemoWriter(path, object_env.task, image_size=128) as w:
        w.add(recorded_demo)
        w.add(recorded_demo)
    return path


LENGTHS = (12, 11, 10, 9, 8, 7)


@pytest.fixture(scope="session")
def cache_demo_dir(tmp_path_factory, recorded_demo, object_env):
    """Six real demos of different lengths (prefixes of one recorded rollout), one task."""
    from dataclasses import replace
    from formats.demos import DemoWriter, demo_path
    folder = tmp_path_factory.mktemp("cache_demos")
    with DemoWriter(demo_path(folder, object_env.task.name), object_env.task, image_size=128) as w:
        for T in LENGTHS:
            w.add(replace(recorded_demo, **{k: getattr(recorded_demo, k)[:T] for k in (
                "actions", "states", "agentview", "wrist", "ee_states", "gripper_states", "joint_states", "robot_states")}))
    return folder


@pytest.fixture(scope="session")
def tiny_store(cache_demo_dir, tmp_path_factory):
    """fp16 feature store of `cache_demo_dir` with the vggt-tiny random-weight backbone."""
    from pipeline.features import FeaturesConfig, run
    out = tmp_path_factory.mktemp("store") / "fp16.zarr"
    return run(FeaturesConfig(suite="object", data=str(cache_demo_dir), backbone="vggt-tiny", out=str(out), batch=5),
               progress=False).path


# ---- small policies and training runs (policy/training.py) ---------------------------------------
def train_config(**kw):
    """TrainConfig for tests: few steps, small batches, logging every step."""
    from policy.training import TrainConfig
    base = dict(steps=12, batch=8, log_every=1, val_every=6, ckpt_every=6, val_batches=1, threads=4)
    base.update(kw)
    return TrainConfig(**base)


def train_run(store, run_dir, **kw):
    """Train a run into `run_dir` from `store` with train_config(**kw); returns last.pt."""
    from policy.training import train
    return train(train_config(**kw), store, run_dir, progress=False)


def metrics_rows(run_dir):
    return [json.loads(x) for x in (Path(run_dir) / "metrics.jsonl").read_text().splitlines()]


def small_policy(**kw):
    """A GeoAware policy sized for vggt-tiny tokens (4 layers x 128 channels), no dropout, seed 0, eval mode."""
    import torch
    from policy.factory import build_policy
    from policy.trunk_policy import PolicyConfig
    cfg = PolicyConfig(**kw)
    cfg.projector.in_dim, cfg.projector.num_layers = 128, 4
    cfg.trunk.dropout = 0.0
    torch.manual_seed(0)
    return build_policy(cfg).eval()


@pytest.fixture(scope="session")
def tiny_ckpt(tiny_store, tmp_path_factory):
    """A 4-step GeoAware (MLP head) run on the tiny store."""
    return train_run(tiny_store, tmp_path_factory.mktemp("runs") / "tiny", steps=4, batch=4, val_every=100,
                     ckpt_every=100)


def calvin_or_skip() -> None:
    """At a CALVIN test module's top: skip it only where calvin_env cannot be installed (no copy of it in
    shared/third_party, nothing at CALVIN_ENV). Where a copy exists, `make setup` installs it, so a broken
    install or a missing dependency is an error here, never a silent skip."""
    from sims.calvin import install as calvin_install
    if calvin_install.default_src() is None and not os.environ.get("CALVIN_ENV") and calvin_install.locate() is None:
        pytest.skip("calvin_env is not available (no shared/third_party copy, no CALVIN_ENV): "
                    "`python -m sims.calvin.install --src <calvin_env checkout>`", allow_module_level=True)
    calvin_install.require()    # raises with a one-line fix when anything is missing
    import calvin_env  # noqa: F401


# ---- test tiers: markers assigned here, in one place --------------------------------------------------
# `make test` runs everything (CI); `make test-fast` runs `-m "not sim and not slow and not subprocess"`.
#   sim        builds a LIBERO or CALVIN simulator (itself, or through a fixture: seconds per scene)
#   subprocess starts other processes (SimPool workers, `python -m pipeline`, `python -c`, torchrun, run_alone)
#   slow       trains, renders or evaluates for tens of seconds or more
# A test gets a marker from (1) its fixtures, transitively (every fixture it uses, directly or through
# other fixtures), and (2) the per-test table MARKS for what its body does. Tests in neither are pure logic
# and belong to the fast tier. A new test that builds a simulator or starts a process in its body needs
# an entry in MARKS; a renamed or removed test's entry is reported as a warning at collection.

# Fixtures that build a simulator (conftest's; each one below object_env is built on it).
SIM_FIXTURES = {"object_env", "env", "recorded_demo", "demo_file", "cache_demo_dir", "tiny_store", "tiny_ckpt"}

# Module fixtures: {module: {fixture: markers}} (names such as `env`, `demos` mean other things elsewhere).
MODULE_FIXTURES = {
    "test_calvin": {"env": "sim", "headless": "sim"},                # CalvinEnv, rendering / not rendering
    "test_calvin_stages": {"demos": "sim", "ckpt": "sim"},           # the demos stage's expert; features + train on them
    "test_library": {"gym_env": "sim"},                              # a LIBERO scene behind gymnasium
    "test_expert": {"two_demos": "sim subprocess slow"},             # the demos stage with 2 worker processes
    "test_placement": {"env": "sim"},                                # a non-rendering LiberoEnv
    "test_pretrain": {"mv_env": "sim", "sets_dir": "sim slow"},      # a LIBERO scene; the pretrain-data stage
}

# What test bodies do: {module: {test function (parameters ignored): markers}}. Tests whose fixtures are
# already `sim` appear here only for `slow` / `subprocess` (eval() runs its episodes in SimPool worker
# processes, even with workers=1; `make features` builds a non-rendering LiberoEnv for the object-state layout).
MARKS = {
    "test_analysis": {
        "test_analyze_gives_cosine_one_at_the_training_view_and_less_at_a_moved_view": "slow",   # renders, t-SNE
        "test_analyze_embeds_baku_and_evo0_with_cosine_one_at_the_training_view": "slow",        # store + 2 trainings
    },
    "test_baselines": {
        "test_baku_evaluates_and_an_unfeedable_checkpoint_is_refused": "subprocess",
    },
    "test_cache": {
        "test_sigkill_then_rerun_gives_the_uninterrupted_store": "subprocess slow",
        "test_two_shards_written_concurrently_verify": "subprocess slow",
        "test_missing_data_and_missing_weights_give_clear_errors": "subprocess",
        "test_rerun_on_a_finished_store_stops_early_without_torch": "subprocess",
    },
    "test_calvin": {
        "test_default_image_size_and_pool_constructor": "sim",
        "test_expert_solves_and_zero_actions_do_not": "slow",            # whole episodes
        "test_wide_placement_spreads_the_tasks_own_fixture_and_keeps_the_rest": "slow",
        "test_installer_cli_skips_a_missing_source": "subprocess",
    },
    "test_calvin_stages": {
        "test_coverage_stage_runs_the_calvin_expert": "sim",
        "test_train_and_eval_on_calvin_original_and_unseen": "subprocess slow",
        "test_learn_check_runs_on_calvin": "sim subprocess slow",
        "test_oracle_backbone_on_calvin_stored_equals_live_and_evaluates": "subprocess slow",
        "test_calvin_gymnasium_environment_spaces_and_seeded_resets": "sim",
    },
    "test_cli": {
        "test_render_writes_views_next_to_the_demos_and_is_resumable": "slow",
        "test_bad_input_gives_one_line_error_and_nonzero_exit": "subprocess",   # python -m pipeline
    },
    "test_env": {
        "test_soft_reset_forgets_the_previous_episodes_grip": "sim",
    },
    "test_eval": {
        "test_eval_json_names_the_checkpoint_relative_to_the_data_root": "subprocess",
        "test_rollout_loop_schema_resume_and_failures": "subprocess slow",
        "test_video_records_the_runs_first_episode_whatever_its_index": "subprocess",
        "test_rerun_of_a_finished_evaluation_builds_nothing": "subprocess",
    },
    "test_experiment": {
        "test_one_ablation_run_end_to_end_then_resumes_as_done": "subprocess slow",
    },
    "test_expert": {
        "test_expert_solves_object_task_without_rendering": "sim slow",
        "test_noisy_demos_execute_the_noise_and_record_the_expert_label": "slow",
        "test_placing_on_a_fixture_region_aims_at_its_top_and_centre": "sim",
        "test_mug_goes_into_the_microwave_by_its_handle_and_the_door_is_pushed_shut": "sim slow",
        "test_a_carry_out_of_reach_sets_the_object_back_and_regrasps_from_another_side": "sim slow",
        "test_an_object_already_in_the_basket_is_not_a_roof_over_it": "sim slow",
    },
    "test_gpu_check": {
        "test_dry_run_measures_every_part_with_finite_positive_numbers": "sim subprocess slow",   # the whole dry run
    },
    "test_images": {
        "test_rerun_on_a_finished_image_store_is_quick_and_imports_no_torch": "subprocess",
    },
    "test_learn_check": {
        "test_state_policy_trains_without_tokens_and_normalises_its_input": "slow",
        "test_learn_check_end_to_end_small": "subprocess slow",             # run_alone trainings, eval
        "test_learn_check_trains_baku_and_evo0_on_their_own_stores": "subprocess slow",
        "test_baku_views_trains_baku_on_the_demos_seen_from_drawn_cameras_too": "subprocess slow",
        "test_make_demo_smoke_run_end_to_end_small": "subprocess slow",
    },
    "test_lerobot": {
        "test_features_stage_reads_imported_demos": "sim",                # make features: the object-state layout
        "test_download_links_files_where_features_look": "sim",          # ditto (suite long, one task)
    },
    "test_oracle": {
        "test_the_projector_reads_where_the_can_is_from_oracle_tokens": "slow",   # 24 placements, features, 2 fits
    },
    "test_library": {
        "test_select_action_replays_make_evals_rollout_exactly": "subprocess slow",   # make eval + a gym episode
        "test_bad_library_input_is_refused_in_one_line": "sim",                       # gymnasium.make builds a scene
    },
    "test_pool": {name: "subprocess" for name in (
        "test_a_dead_worker_is_an_error_naming_it_not_a_hang", "test_wait_any_wakes_on_a_dead_worker",
        "test_ready_returns_the_workers_that_replied_without_waiting_for_the_slowest",
        "test_the_cli_reports_a_dead_worker_in_one_line")},
    "test_protocol": {
        "test_blind_control_has_no_observation_and_is_evaluated_once": "subprocess",
    },
    "test_report": {
        "test_eval_views_levels_records_every_level_view_and_the_report_draws_them": "subprocess slow",
        "test_weights_ids_parse_without_torch_and_name_backbones": "subprocess",   # python -c import
    },
    "test_threads": {name: "subprocess" for name in (
        "test_run_alone_child_spins_parent_stays_passive", "test_run_alone_errors_reach_the_caller",
        "test_run_alone_interrupted_while_it_waits_passes_a_sigterm_on")},
    "test_train": {
        "test_policy_overfits_a_handful_of_demos": "slow",
        "test_torchrun_two_ranks_train_with_ddp": "subprocess slow",
        "test_peek_reads_a_checkpoint_without_torch_as_load_does": "subprocess",
        "test_rerun_on_a_finished_run_stops_before_building_anything": "subprocess",
        "test_sigterm_to_the_cli_or_to_one_ddp_rank_stops_every_rank_at_one_checkpointed_step": "subprocess slow",
    },
    "test_vqbet_train": {
        "test_eval_runs_a_vqbet_checkpoint_unchanged": "subprocess",
    },
}


def tier_markers(module: str, function: str, fixtures) -> set[str]:
    """The tier markers of test `function` of `module` that uses `fixtures` (its whole fixture closure)."""
    local = MODULE_FIXTURES.get(module, {})
    marks = {"sim"} if SIM_FIXTURES & set(fixtures) else set()
    for f in fixtures:
        marks.update(local.get(f, "").split())
    marks.update(MARKS.get(module, {}).get(function, "").split())
    return marks


@pytest.hookimpl(tryfirst=True)     # before `-m` deselects by these markers
def pytest_collection_modifyitems(config, items):
    seen = {}
    for item in items:
        module = Path(str(item.fspath)).stem
        seen.setdefault(module, getattr(item, "module", None))
        for name in sorted(tier_markers(module, getattr(item, "originalname", item.name), item.fixturenames)):
            item.add_marker(getattr(pytest.mark, name))
    for module, mod in seen.items():    # entries naming no test (renamed, removed) would mark nothing
        stale = [n for n in {**MARKS.get(module, {}), **MODULE_FIXTURES.get(module, {})}
                 if mod is not None and not hasattr(mod, n)]
        if stale:
            import warnings
            warnings.warn(f"tests/conftest.py: {module} has no test or fixture named {', '.join(sorted(stale))}")
