"""LIBERO suites and tasks by short name, with the project's max-steps convention.

Max steps per episode follow the convention most LIBERO results use (OpenVLA and followers):
spatial 220, object 280, goal 300, long (libero_10) 520, 90 400. LIBERO's own scripts use 600 for
everything; pass `max_steps` explicitly to reproduce that.
"""
from __future__ import annotations

import contextlib
import io
import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np


N_FIXED_INIT_STATES = 50   # every LIBERO task ships 50 fixed initial states (the benchmark protocol)


@dataclass(frozen=True)
class Suite:
    name: str          # short name used on the command line
    libero_name: str   # LIBERO's benchmark name
    max_steps: int


SUITES: dict[str, Suite] = {s.name: s for s in (
    Suite("spatial", "libero_spatial", 220),
    Suite("object", "libero_object", 280),
    Suite("goal", "libero_goal", 300),
    Suite("long", "libero_10", 520),
    Suite("90", "libero_90", 400),
)}

# BDDL problem name -> scene family (families share a default agentview pose; see sims/views.py).
FAMILIES = {
    "LIBERO_Floor_Manipulation": "floor",
    "LIBERO_Tabletop_Manipulation": "tabletop",
    "LIBERO_Kitchen_Tabletop_Manipulation": "kitchen",
    "LIBERO_Living_Room_Tabletop_Manipulation": "living_room",
    "LIBERO_Study_Tabletop_Manipulation": "study",
    "LIBERO_Coffee_Table_Manipulation": "coffee_table",
}


@dataclass(frozen=True)
class Task:
    suite: str
    index: int
    name: str
    language: str
    bddl_file: Path
    init_states_file: str

    @property
    def problem(self) -> str:
        """BDDL problem name, e.g. 'LIBERO_Floor_Manipulation'."""
        m = re.search(r"\(problem\s+([A-Za-z0-9_]+)\)", self.bddl_file.read_text())
        if not m:
            raise ValueError(f"{self.bddl_file}: no '(problem ...)' line in the BDDL file")
        return m.group(1)

    @property
    def family(self) -> str:
        return FAMILIES.get(self.problem, self.problem.lower())

    def init_states(self) -> np.ndarray:
        """The task's fixed initial simulator states, `[N_FIXED_INIT_STATES, state_dim]` float64."""
        return _benchmark(self.suite).get_task_init_states(self.index)


def get_suite(name: str) -> Suite:
    key = str(name).strip()
    if key == "calvin":
        raise ValueError("suite 'calvin': CALVIN env D, its 8 tasks, views and scripted expert exist (sims/calvin.py, "
                         "`python -m sims.calvin_expert`), but the stages do not run it yet; LIBERO suites: "
                         + ", ".join(SUITES))
    for s in SUITES.values():  # accept LIBERO's own names too
        if key == s.libero_name:
            return s
    if key not in SUITES:
        valid = ", ".join(SUITES)
        raise ValueError(f"unknown suite {name!r}; valid: {valid} (or LIBERO names: "
                         + ", ".join(s.libero_name for s in SUITES.values()) + ")")
    return SUITES[key]


@lru_cache(maxsize=None)
def _benchmark(suite: str):
    from .gl import configure_gl
    configure_gl()   # LIBERO imports robosuite, which imports MuJoCo
    from libero.libero import benchmark
    with contextlib.redirect_stdout(io.StringIO()):  # LIBERO prints a task-order banner
        return benchmark.get_benchmark_dict()[get_suite(suite).libero_name]()


def list_tasks(suite: str) -> list[Task]:
    s = get_suite(suite)
    b = _benchmark(s.name)
    out = []
    for i in range(b.get_num_tasks()):
        t = b.get_task(i)
        out.append(Task(suite=s.name, index=i, name=t.name, language=t.language,
                        bddl_file=Path(b.get_task_bddl_file_path(i)).resolve(),
                        init_states_file=t.init_states_file))
    return out


def get_task(suite: str, task: int | str) -> Task:
    """A task by index (int or digit string) or by name."""
    tasks = list_tasks(suite)
    key = str(task).strip()
    if key.lstrip("-").isdigit():
        i = int(key)
        if not 0 <= i < len(tasks):
            raise ValueError(f"task index {i} out of range for suite {get_suite(suite).name!r}; "
                             f"valid: 0..{len(tasks) - 1}")
        return tasks[i]
    for t in tasks:
        if t.name == key:
            return t
    names = ", ".join(t.name for t in tasks[:12]) + (", ..." if len(tasks) > 12 else "")
    raise ValueError(f"unknown task {task!r} in suite {get_suite(suite).name!r}; valid: 0..{len(tasks) - 1} or a name ({names})")


def parse_tasks(suite: str, spec: str | None) -> list[Task]:
    """'0,3' / 'all' / None (= all) / task names -> tasks."""
    if spec is None or str(spec).strip() in ("", "all"):
        return list_tasks(suite)
    return [get_task(suite, part) for part in str(spec).split(",") if part.strip()]
