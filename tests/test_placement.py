"""Placement modes (sims/libero/placement.py) on LIBERO-Object task 0: determinism, spread, bounds, rest.

One non-rendering, soft-reset env for the module (building one costs ~10 s here; a soft reset is
what the demo and coverage stages use and takes ~0.1 s instead of ~5 s for a hard one).
"""
import itertools
import json

import numpy as np
import pytest

from sims.libero import placement as P

TARGET, BASKET = "alphabet_soup_1", "basket_1"
WIDE_SEEDS = range(8)


CTOR_SEED = 11


@pytest.fixture(scope="module")
def env():
    """Built with numpy's RNG seeded: constructing the env compiles the model from the XML and runs
    LIBERO's reset once, which gives test_soft_reset_draws_what_a_hard_reset_draws a model-rebuild
    draw for free (`env.ctor_state`)."""
    from sims.libero.env import LiberoEnv
    with P._numpy_seeded(CTOR_SEED):
        env = LiberoEnv("object", 0, render=False, hard_reset=False)
    env.ctor_state = env.sim_state()
    env.reset(0)
    yield env
    env.close()


@pytest.fixture(scope="module")
def wide(env):
    """Placement of each seed in WIDE_SEEDS (drawn once for the module)."""
    return {s: P.sample_placement(env, "wide", s) for s in WIDE_SEEDS}


def _pairwise(points) -> np.ndarray:
    return np.array([np.linalg.norm(np.subtract(a, b)) for a, b in itertools.combinations(points, 2)])


def test_fixed_is_the_benchmark_init_state(env):
    states = env.task.init_states()
    for i in (0, 17, 49):
        assert np.array_equal(P.initial_state(env, "fixed", i), states[i])


def test_bad_arguments_name_the_valid_values(env):
    with pytest.raises(ValueError, match=r"unknown placement 'random'; valid: fixed, sampled, wide"):
        P.initial_state(env, "random", 0)
    for seed in (50, -1):
        with pytest.raises(ValueError, match=r"fixed placement: seed .* valid: 0\.\.49"):
            P.initial_state(env, "fixed", seed)
    with pytest.raises(ValueError, match=r"seed must be an integer in 0\.\.4294967295"):
        P.initial_state(env, "wide", -3)
    with pytest.raises(ValueError, match=r"half_width"):
        P.initial_state(env, "wide", 0, half_width=0.0)


def test_same_seed_same_state_whatever_ran_before(env, wide):
    # an episode in between (robot moved, objects disturbed) and a different global RNG state
    np.random.seed(12345)
    env.reset(3)
    for _ in range(5):
        env.step(np.array([0.5, 0.0, -0.5, 0.0, 0.0, 0.0, 1.0]))
    before = np.random.get_state()
    again = P.initial_state(env, "wide", 3)
    after = np.random.get_state()
    assert np.array_equal(again, wide[3].state)
    assert np.array_equal(P.initial_state(env, "sampled", 3), P.initial_state(env, "sampled", 3))
    # the caller's RNG state is restored
    assert before[0] == after[0] and np.array_equal(before[1], after[1]) and before[2:] == after[2:]
    assert not np.array_equal(wide[3].state, wide[4].state)


def test_soft_reset_draws_what_a_hard_reset_draws(env):
    """The fact _libero_reset relies on to skip the ~5 s model rebuild: from the same RNG state, its
    soft reset draws exactly the layout that building the model from the XML and resetting draws."""
    env.reset(5)                           # some other history first
    with P._numpy_seeded(CTOR_SEED):
        P._libero_reset(env)
    assert np.array_equal(env.sim_state(), env.ctor_state)


def test_wide_moves_target_and_basket_sampled_does_not(env, wide):
    target = [p.poses[TARGET][:2] for p in wide.values()]
    basket = [p.poses[BASKET][:2] for p in wide.values()]
    d_target, d_basket = _pairwise(target), _pairwise(basket)
    assert d_target.max() > 0.10 and np.median(d_target) > 0.05       # cm-scale: >10 cm apart at most
    assert np.std(np.array(target), axis=0).max() > 0.03
    assert d_basket.max() > 0.08
    # LIBERO's own sampler: its 5 cm target region minus the object's 2.5 cm radius leaves no room
    sampled = [P.sample_placement(env, "sampled", s).poses[TARGET][:2] for s in range(4)]
    assert _pairwise(sampled).max() < 0.01


def test_wide_layouts_stay_in_the_workspace_and_do_not_overlap(env, wide):
    ws = P.workspace(env)
    assert ws.support == "floor" and ws.support_z == 0.0
    (x0, x1), (y0, y1) = ws.regions
    assert (x0, x1, y0, y1) == pytest.approx((-0.225, 0.175, -0.265, 0.27))   # the BDDL regions' box
    for name, (xr, yr) in P.wide_regions(env).items():
        assert all(x0 <= lo <= hi <= x1 for lo, hi in xr) and all(y0 <= lo <= hi <= y1 for lo, hi in yr), name
    objects = list(env._env.env.objects_dict)
    for s, p in wide.items():
        for name in objects:
            x, y, _ = p.poses[name]
            assert x0 - 1e-9 <= x <= x1 + 1e-9 and y0 - 1e-9 <= y <= y1 + 1e-9, (s, name)
    # the last one drawn is loaded: every object a REST_GAP above the floor, nothing touching
    env.sim.set_state_from_flattened(wide[max(WIDE_SEEDS)].state)
    env.sim.forward()
    layout = P._Layout.read(env)
    for name in objects:
        assert layout.scene.shape(name).lo[2] == pytest.approx(P.REST_GAP, abs=1e-6), name
    assert P._overlaps(layout) == []


def test_objects_are_at_rest_after_reset(env, wide):
    for s in (1, 6):
        obs, p = P.reset(env, "wide", s)
        assert np.array_equal(p.state, wide[s].state)
        assert P.check_at_rest(env, p.poses, max_shift=0.004, max_speed=0.005) == []
    # LIBERO's own z for its fixed states is off by centimetres (what the rest step corrects)
    fixed = P.sample_placement(env, "fixed", 0)
    env.reset(0)
    assert P.check_at_rest(env, fixed.poses, max_shift=0.02) != []


def test_measured_radii_are_what_the_sampler_check_needs(env, wide):
    """LIBERO's horizontal_radius of the basket (2.5 cm) is far below its footprint (~11 cm)."""
    layout = P._Layout.read(env)
    _, fp = layout.footprint(BASKET)
    assert env._env.env.objects_dict[BASKET].horizontal_radius == pytest.approx(0.025)
    assert fp.horizontal_radius > 0.10
    # wide layouts keep measured footprints CLEARANCE apart: basket vs target
    for p in wide.values():
        gap = np.linalg.norm(np.subtract(p.poses[BASKET][:2], p.poses[TARGET][:2]))
        assert gap > fp.horizontal_radius + layout.footprint(TARGET)[1].horizontal_radius


def test_record_for_a_demo(env, wide):
    p = wide[2]
    a = p.attrs()
    assert (a["placement"], a["placement_seed"], a["placement_half_width"]) == ("wide", 2, P.DEFAULT_HALF_WIDTH)
    poses = json.loads(a["placement_poses"])
    assert set(poses) == set(env._env.env.objects_dict) | set(env._env.env.fixtures_dict)
    assert np.allclose(poses[TARGET], p.poses[TARGET], atol=1e-5)
    assert P.sample_placement(env, "fixed", 4).attrs()["placement_half_width"] == 0.0


def test_a_wide_demo_records_its_placement_seed_and_poses_and_training_reads_them(env, wide, tmp_path):
    """One real expert try from wide placement seed 2 (pipeline.demos.attempt, in this process): the demo
    file names the seed and the poses it started from, the same as sample_placement draws for seed 2, and
    the features stage collects the seed that evaluation then keeps clear of."""
    from pipeline.demos import attempt
    from pipeline.features import demo_placements
    from formats.demos import DemoFile
    part = tmp_path / f"{env.task.name}_demo.hdf5"
    from sims.pool import drop_env
    try:
        r = attempt({"suite": "object", "task": 0, "image_size": 32, "seed": 0, "try": 2, "placement": "wide",
                     "init_state": None, "noise": 0.0, "part": str(part)})
    finally:
        drop_env()
    assert r["success"] and r["placement"] == "wide"
    with DemoFile(part) as f:
        a = f.attrs(f.keys[0])
        assert (a["expert_placement"], int(a["expert_placement_seed"])) == ("wide", 2)
        poses = json.loads(a["expert_poses"])
        assert demo_placements(f) == {"placement": "wide", "placement_seeds": [2]}
    assert np.allclose(poses[TARGET], wide[2].poses[TARGET], atol=1e-4)
    assert np.allclose(poses[BASKET], wide[2].poses[BASKET], atol=1e-4)
