"""Suites and tasks by short name; init states; max-steps convention."""
import numpy as np
import pytest

from sims.suites import SUITES, get_suite, get_task, list_tasks, parse_tasks


@pytest.mark.parametrize("short,libero,n_tasks,max_steps", [
    ("spatial", "libero_spatial", 10, 220), ("object", "libero_object", 10, 280),
    ("goal", "libero_goal", 10, 300), ("long", "libero_10", 10, 520), ("90", "libero_90", 90, 400),
])
def test_suite_registry(short, libero, n_tasks, max_steps):
    s = get_suite(short)
    assert (s.libero_name, s.max_steps) == (libero, max_steps)
    assert get_suite(libero) is s
    tasks = list_tasks(short)
    assert len(tasks) == n_tasks
    assert all(t.bddl_file.is_file() and t.language for t in tasks)


def test_task_has_language_bddl_family_and_50_init_states():
    t = get_task("object", 0)
    assert t.name == "pick_up_the_alphabet_soup_and_place_it_in_the_basket"
    assert t.language == "pick up the alphabet soup and place it in the basket"
    assert t.family == "floor" and get_task("spatial", 0).family == "tabletop"
    states = t.init_states()
    assert states.shape[0] == 50 and states.ndim == 2 and np.isfinite(states).all()
    assert get_task("object", t.name) == t
    assert [x.index for x in parse_tasks("object", "0,3")] == [0, 3]


@pytest.mark.parametrize("call,needle", [
    (lambda: get_suite("libero_100"), "unknown suite 'libero_100'; valid: spatial, object, goal, long, 90"),
    (lambda: get_task("object", 10), "task index 10 out of range for suite 'object'; valid: 0..9"),
    (lambda: get_task("object", "pick_up_the_moon"), "unknown task 'pick_up_the_moon' in suite 'object'"),
])
def test_unknown_names_list_the_valid_ones(call, needle):
    with pytest.raises(ValueError) as e:
        call()
    assert needle in str(e.value) and "\n" not in str(e.value)
    assert len(SUITES) == 5
