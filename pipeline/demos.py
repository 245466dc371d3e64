"""`make demos SUITE=object [TASKS=0,3] [N=50] [SEED=0] [WORKERS=2] [NOISE=0.0] [PLACEMENT=..]`: N successful
scripted-expert demos per task, in the official LIBERO HDF5 layout with the simulator states.
`SUITE=calvin`: CALVIN env D's expert (sims/calvin/expert.py), try k on the seeded scene k, the same
layout with CALVIN's values (sims/calvin/record.py: calvin_demo). `SRC=<dir>` (`--source`, `make import-calvin`)
imports the official CALVIN dataset's annotated windows instead (sims/calvin/dataset.py).

    $ARTIFACTS/demos/<suite>/<task_name>_demo.hdf5        (or --data DIR)
    $ARTIFACTS/demos/<suite>/.parts/<task_name>/          work folder: ledger.jsonl, try_<k>.hdf5

Try k of a task starts from init state k mod 50 (init states are cycled; PLACEMENT=sampled|wide: from
placement seed k, the objects' poses recorded with the demo) with its own random stream
(seed, task index, k) for the optional Gaussian action noise, so every try is reproducible. Failed
tries are discarded and counted. Worker processes (spawn) each write one finished try as a part
file; the task's file is assembled from the first N successful tries (in try order, only once every
earlier try has finished) under a temp name and renamed into place. The ledger records every finished
try, so a rerun keeps finished demos and only adds the missing ones; a complete file (>= N demos) is
skipped. A task the expert cannot solve ends with an error naming it and how many tries failed.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from tqdm import tqdm

from formats.demos import Demo, DemoFile, DemoWriter, demo_path
from common.conventions import EVAL_SEED_START
from sims.pool import EnvSpec, SimPool
from sims.pool import env as pool_env
from sims.suites import (N_FIXED_INIT_STATES, Task, check_placement as check_suite_placement, default_placement,
                         get_suite, load, parse_tasks, scenes, simulator)

from .config import parse
from .paths import demo_parts_dir, demos_dir

GIVE_UP_AFTER = 10   # tries without a single success: the expert cannot do this task


@dataclass
class DemosConfig:
    """Generate scripted-expert demos (official LIBERO HDF5 layout, states included)."""
    suite: str = field(default="object", metadata={"help": "suite: spatial, object, goal, long, 90, calvin"})
    tasks: str = field(default="all", metadata={"help": "task indices or names, comma-separated, or all"})
    n: int = field(default=50, metadata={"help": "successful demos per task"})
    seed: int = field(default=0, metadata={"help": "seed of the action noise streams"})
    workers: int = field(default=2, metadata={"help": "parallel simulator processes (1 = in this process)"})
    noise: float = field(default=0.0, metadata={"help": "std of Gaussian noise on the executed xyz/rotation actions; the expert's own action is recorded (DART)"})
    placement: str | None = field(default=None, metadata={"help": "initial scenes: fixed (try k starts from LIBERO's init state k mod 50; LIBERO's default), sampled or wide (try k from placement seed k; sims/libero/placement.py); CALVIN: seeded (try k on the scene of seed k; its default) or wide (the same scene, the task's fixture anywhere in its travel; sims/calvin/env.py)"})
    data: str | None = field(default=None, metadata={"help": "output folder (default $ARTIFACTS/demos/<suite>)"})
    artifacts: str | None = field(default=None, metadata={"help": "data root (default $ARTIFACTS or ./artifacts)"})
    # Optional[...] rather than `int | None`: pipeline.config casts only typing.Union optionals to int
    max_tries: Optional[int] = field(default=None, metadata={"help": "tries per task before giving up (default 3*n)"})
    image_size: Optional[int] = field(default=None, metadata={"help": "camera resolution (default: the simulator's, LIBERO 128, CALVIN 200)"})
    source: str | None = field(default=None, metadata={"help": "official dataset folder to import instead of running the expert (CALVIN: a task_D_D split, e.g. task_D_D/training; sims/calvin/dataset.py)"})


# ---- worker side -------------------------------------------------------------------------------
def attempt(job: dict) -> dict:
    """One expert try, in a pool worker; a success is written to job['part'] (atomically)."""
    import json as _json

    import numpy as np

    run_episode = load(simulator(job["suite"]).expert)
    env = pool_env(EnvSpec(job["suite"], job["task"], image_size=job["image_size"], render=True, hard_reset=False))
    t0 = time.perf_counter()
    rng = np.random.default_rng([job["seed"], job["task"], job["try"]])
    poses = None
    if job["placement"] == "fixed":
        start = job["init_state"]
    else:   # the placement's scene, and where it put the objects (recorded with the demo)
        sc = scenes(job["suite"])
        start = sc.initial_state(env, job["placement"], job["try"])
        poses = sc.object_poses(env)
    ok, steps, demo, reason = run_episode(env, start, noise=job["noise"], rng=rng, record=True)
    sim_s = time.perf_counter() - t0
    if ok:
        demo.extra_attrs.update(expert_try=job["try"], expert_seed=job["seed"], expert_noise=job["noise"],
                                expert_placement=job["placement"])
        if job["placement"] == "fixed":
            demo.extra_attrs["expert_init_state"] = job["init_state"]
        else:
            demo.extra_attrs.update(expert_placement_seed=job["try"], expert_poses=_json.dumps(poses))
        with DemoWriter(job["part"], env.task, image_size=job["image_size"]) as w:
            w.add(demo)
    return {"try": job["try"], "init_state": job["init_state"], "success": bool(ok), "steps": int(steps),
            "reason": reason, "seconds": time.perf_counter() - t0, "episode_seconds": sim_s,
            "placement": job["placement"]}


# ---- per-task bookkeeping ----------------------------------------------------------------------
class TaskRun:
    """Finished tries of one task (from the ledger and the existing file) and what is still needed."""

    def __init__(self, task: Task, out: Path, cfg: DemosConfig):
        self.task, self.out, self.cfg = task, out, cfg
        self.n = cfg.n
        self.max_tries = cfg.max_tries if cfg.max_tries is not None else 3 * cfg.n
        self.parts = demo_parts_dir(out.parent, task.name)
        self.ledger = self.parts / "ledger.jsonl"
        self.done: dict[int, dict] = {}      # try -> result
        self.in_file: dict[int, str] = {}    # try -> demo key in the existing task file
        self.inflight: set[int] = set()
        self.existing = 0
        self.error: str | None = None
        self.complete = False
        self.t0 = time.perf_counter()
        self.new_steps = 0
        self._load()

    def _load(self) -> None:
        if self.out.is_file():
            with DemoFile(self.out) as df:
                self.existing = len(df)
                if df.keys:
                    self._check_size(df.frame_shape(df.keys[0])[0])
                if self.existing >= self.n:
                    self.complete = True
                    return
                for key in df.keys:
                    attrs = df.attrs(key)
                    if "expert_try" not in attrs:
                        raise ValueError(f"{self.out}: holds {self.existing} demos not written by this stage "
                                         f"(no 'expert_try' attribute); delete it or pass --n {self.existing}")
                    self._check_settings(attrs, key)
                    self.in_file[int(attrs["expert_try"])] = key
        if self.ledger.is_file():
            for line in self.ledger.read_text().splitlines():
                if line.strip():
                    r = json.loads(line)
                    earlier = (r.get("seed", self.cfg.seed), r.get("noise", self.cfg.noise), r.get("placement", "fixed"))
                    if earlier != (self.cfg.seed, self.cfg.noise, self.cfg.placement):
                        raise ValueError(f"{self.ledger}: earlier tries used seed / noise / placement {earlier}, this "
                                         f"run {(self.cfg.seed, self.cfg.noise, self.cfg.placement)}; rerun with those "
                                         f"or delete {self.out.name} and {self.parts}")
                    self.done[int(r["try"])] = r
        for k in self.in_file:   # the file's demos are successes even if the ledger is gone
            self.done.setdefault(k, {"try": k, "success": True})
        if self.in_file:         # tries before the last one in the file that it skipped had failed
            for k in range(max(self.in_file)):
                self.done.setdefault(k, {"try": k, "success": False, "reason": "unknown (ledger missing)"})
        lost = [k for k, r in self.done.items()   # a success whose part file is gone is redone
                if r["success"] and k not in self.in_file and not self.part(k).is_file()]
        for k in lost:
            self.done.pop(k)

    def _check_settings(self, attrs, key: str) -> None:
        seed, noise = int(attrs.get("expert_seed", self.cfg.seed)), float(attrs.get("expert_noise", self.cfg.noise))
        placement = str(attrs.get("expert_placement", "fixed"))
        if (seed, noise, placement) != (self.cfg.seed, self.cfg.noise, self.cfg.placement):
            raise ValueError(f"{self.out}: data/{key} was made with seed / noise / placement {(seed, noise, placement)}, "
                             f"this run asks for {(self.cfg.seed, self.cfg.noise, self.cfg.placement)}; rerun with those "
                             f"or delete the file")

    def _check_size(self, size: int) -> None:
        """A task file is rendered at one size: asking for another is refused, never skipped as complete."""
        if size != self.cfg.image_size:
            raise ValueError(f"{self.out}: its demos are rendered at {size} px, this run asks for {self.cfg.image_size} px; "
                             f"write them to another folder (--data) or delete the file")

    def part(self, k: int) -> Path:
        return self.parts / f"try_{k:05d}.hdf5"

    @property
    def successes(self) -> int:
        return sum(r["success"] for r in self.done.values())

    @property
    def failures(self) -> int:
        return sum(not r["success"] for r in self.done.values())

    def needs_more(self) -> bool:
        if self.complete or self.error:
            return False
        started = len(self.done) + len(self.inflight)
        if self.successes == 0 and started >= min(GIVE_UP_AFTER, self.max_tries):
            return False
        return self.successes + len(self.inflight) < self.n and started < self.max_tries

    def next_job(self) -> dict:
        k = 0
        while k in self.done or k in self.inflight:
            k += 1
        self.inflight.add(k)
        self.parts.mkdir(parents=True, exist_ok=True)
        return {"suite": self.task.suite, "task": self.task.index, "try": k, "init_state": k % N_FIXED_INIT_STATES,
                "seed": self.cfg.seed, "noise": self.cfg.noise, "placement": self.cfg.placement,
                "image_size": self.cfg.image_size,
                "part": str(self.part(k))}

    def record(self, r: dict) -> None:
        self.inflight.discard(r["try"])
        r = {**r, "seed": self.cfg.seed, "noise": self.cfg.noise, "placement": self.cfg.placement}
        self.done[r["try"]] = r
        self.new_steps += r["steps"] if r["success"] else 0
        with self.ledger.open("a") as f:
            f.write(json.dumps(r) + "\n")

    def selected(self) -> list[int] | None:
        """The first n successful tries, once every earlier try has finished; else None."""
        chosen = []
        k = 0
        while k in self.done and len(chosen) < self.n:
            if self.done[k]["success"]:
                chosen.append(k)
            k += 1
        return chosen if len(chosen) == self.n else None

    def check_hopeless(self) -> None:
        if self.complete or self.error or self.inflight:
            return
        tried = len(self.done)
        if self.successes == 0 and tried >= min(GIVE_UP_AFTER, self.max_tries):
            self.error = f"task {self.task.name!r}: the expert failed all {tried} tries"
        elif tried >= self.max_tries and self.selected() is None:
            self.error = (f"task {self.task.name!r}: the expert failed {self.failures} of {tried} tries "
                          f"({self.successes} demos, {self.n} needed; --max-tries {self.max_tries})")
        if self.error:
            reasons = [r.get("reason") for r in self.done.values() if not r["success"] and r.get("reason")]
            if reasons:
                self.error += f"; last failure: {reasons[-1]}"

    def assemble(self) -> Path:
        """Write the task file from the selected tries (temp name + rename); drop the used parts."""
        chosen = self.selected()
        assert chosen is not None
        src = DemoFile(self.out) if self.in_file else None
        try:
            with DemoWriter(self.out, self.task, image_size=self.cfg.image_size) as w:
                for k in chosen:
                    if k in self.in_file:
                        w.add(_with_attrs(src, self.in_file[k]))
                    else:
                        with DemoFile(self.part(k)) as pf:
                            w.add(_with_attrs(pf, pf.keys[0]))
        finally:
            if src is not None:
                src.close()
        for k in chosen:
            self.part(k).unlink(missing_ok=True)
        self.complete = True
        return self.out


def _with_attrs(df: DemoFile, key: str) -> Demo:
    demo = df.demo(key)
    attrs = df.attrs(key)
    demo.extra_attrs = {k: attrs[k] for k in attrs if k.startswith("expert_")}
    return demo


# ---- driver ------------------------------------------------------------------------------------
def resolved(cfg: DemosConfig) -> DemosConfig:
    """The config with the suite's defaults filled in (placement, image size)."""
    import dataclasses
    sim = simulator(cfg.suite)
    return dataclasses.replace(cfg, placement=default_placement(cfg.suite, cfg.placement),
                               image_size=sim.render_size if cfg.image_size is None else cfg.image_size)


def check_config(cfg: DemosConfig) -> None:
    check_suite_placement(cfg.suite, cfg.placement)
    if cfg.n < 1:
        raise ValueError(f"--n must be at least 1, got {cfg.n}")
    if cfg.noise < 0:
        raise ValueError(f"--noise must be >= 0, got {cfg.noise}")
    if cfg.max_tries is not None and cfg.max_tries < cfg.n:
        raise ValueError(f"--max-tries ({cfg.max_tries}) must be at least --n ({cfg.n})")
    if cfg.placement != "fixed" and (cfg.max_tries or 3 * cfg.n) > EVAL_SEED_START:
        raise ValueError(f"--max-tries: demo placement seeds must stay below {EVAL_SEED_START} (evaluation seeds start there)")
    if cfg.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {cfg.workers}")


class Progress:
    """The progress bar and the counts of tries."""

    def __init__(self, total: int, suite: str):
        self.bar = tqdm(total=total, desc=f"demos {suite}", unit="demo", dynamic_ncols=True)
        self.tries = self.wins = 0

    def update(self, run: TaskRun, res: dict) -> None:
        self.tries += 1
        self.wins += res["success"]
        if res["success"]:
            self.bar.update()
        self.bar.set_postfix_str(f"tries {self.tries}, success {100 * self.wins / self.tries:.0f}%, {run.task.name[:32]}")


def finish_try(run: TaskRun, res: dict, n: int) -> None:
    """Record a finished try; assemble the task's file once no try of it is still running (the file then
    holds the first n successes in try order, the same set any later rerun would pick)."""
    run.record(res)
    if not run.complete and not run.inflight and run.selected() is not None:
        run.assemble()
        tqdm.write(f"{run.task.name}: {n} demos -> {run.out} ({run.successes}/{len(run.done)} tries succeeded)")
    had_error = run.error
    run.check_hopeless()
    if run.error and not had_error:
        tqdm.write(f"error: {run.error}")


def run_tries(todo: list[TaskRun], cfg: DemosConfig, progress: Progress) -> None:
    """Keep every worker busy with the next try any task still needs, until none needs more."""
    with SimPool(cfg.workers, inline=cfg.workers <= 1) as pool:
        busy: dict[int, TaskRun] = {}

        def fill() -> None:
            for w in range(pool.size):
                if w in busy:
                    continue
                run = next((r for r in todo if r.needs_more()), None)
                if run is None:
                    return
                pool.send(w, attempt, run.next_job())
                busy[w] = run

        fill()
        while busy:
            w = pool.wait_any(busy)
            kind, res = pool.recv(w)
            run = busy.pop(w)
            if kind == "error":
                raise RuntimeError(f"demos: a try of task {run.task.name!r} crashed: {res}")
            progress.update(run, res)
            finish_try(run, res, cfg.n)
            fill()


def generate(cfg: DemosConfig) -> dict[str, dict]:
    suite = get_suite(cfg.suite).name
    cfg = resolved(cfg)
    out_dir = Path(cfg.data) if cfg.data else demos_dir(suite, cfg.artifacts)
    if cfg.source:
        return import_official(cfg, suite, out_dir)
    check_config(cfg)
    runs = [TaskRun(t, demo_path(out_dir, t.name), cfg) for t in parse_tasks(suite, cfg.tasks)]
    for r in runs:
        if r.complete and r.existing >= cfg.n:
            print(f"{r.task.name}: complete ({r.existing} demos), skipped")
        elif r.selected() is not None:   # enough finished tries already (interrupted before assembly)
            r.assemble()
    todo = [r for r in runs if not r.complete]
    progress = Progress(sum(max(0, cfg.n - r.successes) for r in todo), suite)
    t0 = time.perf_counter()
    try:
        run_tries(todo, cfg, progress)
    finally:
        progress.bar.close()
    wall = time.perf_counter() - t0
    if progress.tries:
        steps = sum(r.new_steps for r in runs)
        print(f"{progress.tries} tries, {progress.wins} successful ({100 * progress.wins / progress.tries:.0f}%), "
              f"{wall:.0f} s: {60 * progress.wins / wall:.1f} demos/min, {steps / wall:.1f} recorded steps/s "
              f"with {cfg.workers} worker(s)")
    errors = [r.error for r in runs if r.error] + [
        f"task {r.task.name!r}: stopped with {r.successes} of {cfg.n} demos after {len(r.done)} tries"
        for r in runs if not r.complete and not r.error]
    if errors:
        raise ValueError("; ".join(errors))
    return {r.task.name: {"complete": r.complete, "tries": len(r.done), "successes": r.successes,
                          "failures": r.failures, "error": r.error, "file": str(r.out)} for r in runs}


def import_official(cfg: DemosConfig, suite: str, out_dir: Path) -> dict[str, dict]:
    """`--source DIR`: the suite's official dataset -> demo files (at most n per task), no simulator."""
    sim = simulator(suite)
    if sim.importer is None:
        raise ValueError(f"--source: suite {suite!r} ({sim.title}) has no dataset importer; point DATA= at the "
                         f"official *_demo.hdf5 files instead (make features DATA=<dir>)")
    return load(sim.importer)(Path(cfg.source), out_dir, parse_tasks(suite, cfg.tasks), cfg.n, cfg.image_size)


def main(argv: list[str] | None = None) -> None:
    generate(parse(DemosConfig, argv, prog="make demos"))
