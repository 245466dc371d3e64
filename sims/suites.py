"""Suites and tasks by short name, the simulator each suite runs on, and the project's max-steps convention.

LIBERO's suites (`SUITES`) and CALVIN env D (`calvin`, sims/calvin/env.py) are all suites here:
`get_suite`, `list_tasks`, `get_task` and `parse_tasks` serve both (CALVIN's tasks are
`sims.calvin.env.CalvinTask`s: name, language, index, family "calvin"). A suite's `simulator` names its
`Simulator` (`SIMULATORS`): the one place that says, per simulator, which environment class, scripted
expert, initial-scene functions, privileged-state layout and default image sizes the stages use, so
no stage asks which simulator it runs.

Max steps per episode follow the convention most LIBERO results use (OpenVLA and followers):
spatial 220, object 280, goal 300, long (libero_10) 520, 90 400. LIBERO's own scripts use 600 for
everything; pass `max_steps` explicitly to reproduce that. CALVIN: 360 (its evaluation's limit).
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
    name: str                  # short name used on the command line
    libero_name: str | None    # LIBERO's benchmark name (None: not a LIBERO suite)
    max_steps: int
    simulator: str = "libero"  # key of SIMULATORS: which simulator the stages run it on


SUITES: dict[str, Suite] = {s.name: s for s in (   # LIBERO's suites
    Suite("spatial", "libero_spatial", 220),
    Suite("object", "libero_object", 280),
    Suite("goal", "libero_goal", 300),
    Suite("long", "libero_10", 520),
    Suite("90", "libero_90", 400),
)}
CALVIN = Suite("calvin", None, 360, simulator="calvin")   # CALVIN env D, its 8 tasks (sims/calvin/env.py)
ALL_SUITES: dict[str, Suite] = {**SUITES, CALVIN.name: CALVIN}


@dataclass(frozen=True)
class Simulator:
    """What the stages need to know about one simulator. Functions are "module:attribute" strings,
    imported when used (a LIBERO run never imports pybullet, a CALVIN run never imports robosuite)."""
    name: str
    title: str                 # for messages: "LIBERO", "CALVIN env D"
    env: str                   # environment class: (suite, task, image_size=, render=, max_steps=, hard_reset=)
    tasks: str                 # (suite) -> the suite's tasks
    expert: str                # run_episode(env, start, noise=, rng=, record=) -> (success, steps, Demo | None, reason)
    scenes: str                # module with PLACEMENTS, check_placement, initial_state(env, placement, seed), object_poses(env)
    layout: str                # (suite, task index) -> (object-state index, state length, block/object xyz offsets)
    placement: str             # the default placement (initial scenes) of demos, coverage and eval
    fixed_starts: int | None   # how many scenes placement "fixed" holds (LIBERO's 50 init states); None: no "fixed"
    render_size: int           # camera resolution of demos and evaluation
    backbone_size: int         # backbone input of make features (the largest multiple of 14 <= render_size)
    frame_size: int            # stored frames of policies with their own image encoder (IMAGES=1)
    eval_episodes: int         # default rollouts per task and view
    importer: str | None = None   # (source folder, output folder, tasks, n, image_size) -> demo files from an official dataset


SIMULATORS: dict[str, Simulator] = {s.name: s for s in (
    Simulator("libero", "LIBERO", env="sims.libero.env:LiberoEnv", tasks="sims.suites:_libero_tasks",
              expert="sims.libero.expert:run_episode", scenes="sims.libero.placement", layout="sims.libero.privileged:task_layout",
              placement="fixed", fixed_starts=N_FIXED_INIT_STATES, render_size=128, backbone_size=126,
              frame_size=128, eval_episodes=10),
    # CALVIN renders its static camera at 200 px (BAKU's CALVIN input: frames stay 200); the paper's
    # backbone input, 198 px, is not a multiple of VGGT's patch size 14 (docs/vggt.md): 196 = 14 x 14 is
    # what LIBERO's rule (126 from 128) gives here.
    Simulator("calvin", "CALVIN env D", env="sims.calvin.env:make_env", tasks="sims.calvin.env:suite_tasks",
              expert="sims.calvin.expert:run_episode", scenes="sims.calvin.env", layout="sims.calvin.env:task_layout",
              placement="seeded", fixed_starts=None, render_size=200, backbone_size=196, frame_size=200,
              eval_episodes=50, importer="sims.calvin.dataset:import_demos"),
)}


def load(spec: str):
    """A "module:attribute" string -> the object ("module" alone: the module)."""
    import importlib
    module, _, attr = spec.partition(":")
    mod = importlib.import_module(module)
    return getattr(mod, attr) if attr else mod


def simulator(suite: str | Suite) -> Simulator:
    """The simulator a suite runs on."""
    return SIMULATORS[(suite if isinstance(suite, Suite) else get_suite(suite)).simulator]


def scenes(suite: str | Suite):
    """The module of the suite's initial scenes: PLACEMENTS, check_placement, initial_state, object_poses."""
    return load(simulator(suite).scenes)


def check_placement(suite: str | Suite, placement: str) -> str:
    return scenes(suite).check_placement(placement)


def default_placement(suite: str | Suite, placement: str | None = None) -> str:
    """`placement`, or the suite's default when None or empty."""
    return placement if placement else simulator(suite).placement


def task_layout(suite: str, task: int) -> tuple[tuple[int, ...], int, tuple[int, ...]]:
    """(object-state index, flat state length, object xyz offsets) of a task, for the POLICY=state control."""
    return load(simulator(suite).layout)(get_suite(suite).name, task)


def make_env(suite: str, task, **options):
    """An environment of the suite's simulator (LiberoEnv / CalvinEnv) for `task` (index, name or task)."""
    return load(simulator(suite).env)(get_suite(suite).name, task, **options)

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

    def file_attrs(self, image_size: int | None = None) -> dict:
        """The `data` attributes of this task's demo file (formats/demos.py), as LIBERO writes them."""
        import json
        bddl = Path(self.bddl_file)
        env_kwargs = {"bddl_file_name": str(bddl), "camera_heights": image_size, "camera_widths": image_size,
                      "controller": "OSC_POSE", "control_freq": 20}
        return {"env_name": self.problem,
                "problem_info": json.dumps({"problem_name": self.problem.lower(), "domain_name": "robosuite",
                                            "language_instruction": self.language}),
                "bddl_file_name": str(bddl), "bddl_file_content": bddl.read_text(),
                "env_args": json.dumps({"type": 1, "env_name": self.problem, "problem_name": self.problem.lower(),
                                        "bddl_file": str(bddl), "env_kwargs": env_kwargs})}

    def init_states(self) -> np.ndarray:
        """The task's fixed initial simulator states, `[N_FIXED_INIT_STATES, state_dim]` float64."""
        return _benchmark(self.suite).get_task_init_states(self.index)


def get_suite(name: str | Suite) -> Suite:
    if isinstance(name, Suite):
        return name
    key = str(name).strip()
    for s in SUITES.values():  # accept LIBERO's own names too
        if key == s.libero_name:
            return s
    if key not in ALL_SUITES:
        valid = ", ".join(ALL_SUITES)
        raise ValueError(f"unknown suite {name!r}; valid: {valid} (or LIBERO names: "
                         + ", ".join(s.libero_name for s in SUITES.values()) + ")")
    return ALL_SUITES[key]


@lru_cache(maxsize=None)
def _benchmark(suite: str):
    from sims.gl import configure_gl
    configure_gl()   # LIBERO imports robosuite, which imports MuJoCo
    from libero.libero import benchmark
    with contextlib.redirect_stdout(io.StringIO()):  # LIBERO prints a task-order banner
        return benchmark.get_benchmark_dict()[get_suite(suite).libero_name]()


def list_tasks(suite: str | Suite) -> list[Task]:
    """The suite's tasks, in its order (LIBERO's Task, or CALVIN's CalvinTask)."""
    s = get_suite(suite)
    return load(simulator(s).tasks)(s.name)


def _libero_tasks(suite: str) -> list[Task]:
    s = get_suite(suite)
    b = _benchmark(s.name)
    out = []
    for i in range(b.get_num_tasks()):
        t = b.get_task(i)
        out.append(Task(suite=s.name, index=i, name=t.name, language=t.language,
                        bddl_file=Path(b.get_task_bddl_file_path(i)).resolve(),
                        init_states_file=t.init_states_file))
    return out


def get_task(suite: str | Suite, task: int | str) -> Task:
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


def parse_tasks(suite: str | Suite, spec: str | None) -> list[Task]:
    """'0,3' / 'all' / None (= all) / task names -> tasks."""
    if spec is None or str(spec).strip() in ("", "all"):
        return list_tasks(suite)
    return [get_task(suite, part) for part in str(spec).split(",") if part.strip()]
