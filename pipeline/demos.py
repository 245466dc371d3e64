"""`make demos SUITE=object [TASKS=0,3] [N=50] [SEED=0] [WORKERS=2] [NOISE=0.0]`: N successful
scripted-expert demos per task, in the official LIBERO HDF5 layout with the simulator states.

    $ARTIFACTS/demos/<suite>/<task_name>_demo.hdf5        (or --data DIR)
    $ARTIFACTS/demos/<suite>/.parts/<task_name>/          work folder: ledger.jsonl, try_<k>.hdf5

Try k of a task starts from init state k mod 50 (init states are cycled) with its own random stream
(seed, task index, k) for the optional Gaussian action noise, so every try is reproducible. Failed
tries are discarded and counted. Worker processes (spawn) each write one finished try as a part
file; the task's file is assembled from the first N successful tries (in try order, only once every
earlier try has finished) under a temp name and renamed into place. The ledger records every finished
try, so a rerun keeps finished demos and only adds the missing ones; a complete file (>= N demos) is
skipped. A task the expert cannot solve ends with an error naming it and how many tries failed.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from tqdm import tqdm

from sims.demos import Demo, DemoFile, DemoWriter, demo_path
from sims.suites import Task, get_suite, parse_tasks

from .config import parse
from .coverage import _worker_init
from .paths import demos_dir

N_INIT_STATES = 50
GIVE_UP_AFTER = 10   # tries without a single success: the expert cannot do this task


@dataclass
class DemosConfig:
    """Generate scripted-expert demos (official LIBERO HDF5 layout, states included)."""
    suite: str = field(default="object", metadata={"help": "suite: spatial, object, goal, long, 90"})
    tasks: str = field(default="all", metadata={"help": "task indices or names, comma-separated, or all"})
    n: int = field(default=50, metadata={"help": "successful demos per task"})
    seed: int = field(default=0, metadata={"help": "seed of the action noise streams"})
    workers: int = field(default=2, metadata={"help": "parallel simulator processes (1 = in this process)"})
    noise: float = field(default=0.0, metadata={"help": "std of Gaussian noise on the executed xyz/rotation actions; the expert's own action is recorded (DART)"})
    data: str | None = field(default=None, metadata={"help": "output folder (default $ARTIFACTS/demos/<suite>)"})
    artifacts: str | None = field(default=None, metadata={"help": "data root (default $ARTIFACTS or ./artifacts)"})
    # Optional[...] rather than `int | None`: pipeline.config casts only typing.Union optionals to int
    max_tries: Optional[int] = field(default=None, metadata={"help": "tries per task before giving up (default 3*n)"})
    image_size: int = field(default=128, metadata={"help": "camera resolution"})


# ---- worker side -------------------------------------------------------------------------------
_ENV: dict = {}


def _attempt(job: dict) -> dict:
    """One expert try, run where it is called; a success is written to job['part'] (atomically)."""
    import numpy as np

    from sims.env import LiberoEnv
    from sims.expert import run_episode
    key = (job["suite"], job["task"], job["image_size"])
    if _ENV.get("key") != key:
        if "env" in _ENV:
            _ENV.pop("env").close()
        _ENV["env"] = LiberoEnv(job["suite"], job["task"], image_size=job["image_size"], render=True,
                                hard_reset=False)
        _ENV["key"] = key
    env = _ENV["env"]
    t0 = time.perf_counter()
    rng = np.random.default_rng([job["seed"], job["task"], job["try"]])
    ok, steps, demo, reason = run_episode(env, job["init_state"], noise=job["noise"], rng=rng, record=True)
    sim_s = time.perf_counter() - t0
    if ok:
        demo.extra_attrs.update(expert_try=job["try"], expert_init_state=job["init_state"],
                                expert_seed=job["seed"], expert_noise=job["noise"])
        with DemoWriter(job["part"], env.task, image_size=job["image_size"]) as w:
            w.add(demo)
    return {"try": job["try"], "init_state": job["init_state"], "success": bool(ok), "steps": int(steps),
            "reason": reason, "seconds": time.perf_counter() - t0, "episode_seconds": sim_s}


class _Inline:
    """Executor stand-in that runs each job at submit time, in this process (workers <= 1)."""

    def submit(self, fn, *args) -> Future:
        f: Future = Future()
        try:
            f.set_result(fn(*args))
        except BaseException as e:  # noqa: BLE001 - handed to the caller through the future
            f.set_exception(e)
        return f

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass


# ---- per-task bookkeeping ----------------------------------------------------------------------
class TaskRun:
    """Finished tries of one task (from the ledger and the existing file) and what is still needed."""

    def __init__(self, task: Task, out: Path, cfg: DemosConfig):
        self.task, self.out, self.cfg = task, out, cfg
        self.n = cfg.n
        self.max_tries = cfg.max_tries if cfg.max_tries is not None else 3 * cfg.n
        self.parts = out.parent / ".parts" / task.name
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
                if self.existing >= self.n:
                    self.complete = True
                    return
                for key in df.keys:
                    attrs = df._group(key).attrs
                    if "expert_try" not in attrs:
                        raise ValueError(f"{self.out}: holds {self.existing} demos not written by this stage "
                                         f"(no 'expert_try' attribute); delete it or pass --n {self.existing}")
                    self._check_settings(attrs, key)
                    self.in_file[int(attrs["expert_try"])] = key
        if self.ledger.is_file():
            for line in self.ledger.read_text().splitlines():
                if line.strip():
                    r = json.loads(line)
                    if r.get("seed", self.cfg.seed) != self.cfg.seed or r.get("noise", self.cfg.noise) != self.cfg.noise:
                        raise ValueError(f"{self.ledger}: earlier tries used seed {r.get('seed')} / noise "
                                         f"{r.get('noise')}, this run {self.cfg.seed} / {self.cfg.noise}; "
                                         f"rerun with those or delete {self.out.name} and {self.parts}")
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
        if seed != self.cfg.seed or noise != self.cfg.noise:
            raise ValueError(f"{self.out}: data/{key} was made with seed {seed} / noise {noise}, this run asks "
                             f"for {self.cfg.seed} / {self.cfg.noise}; rerun with those or delete the file")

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
        return {"suite": self.task.suite, "task": self.task.index, "try": k, "init_state": k % N_INIT_STATES,
                "seed": self.cfg.seed, "noise": self.cfg.noise, "image_size": self.cfg.image_size,
                "part": str(self.part(k))}

    def record(self, r: dict) -> None:
        self.inflight.discard(r["try"])
        r = {**r, "seed": self.cfg.seed, "noise": self.cfg.noise}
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
    attrs = df._group(key).attrs
    demo.extra_attrs = {k: attrs[k] for k in attrs if k.startswith("expert_")}
    return demo


# ---- driver ------------------------------------------------------------------------------------
def generate(cfg: DemosConfig) -> dict[str, dict]:
    suite = get_suite(cfg.suite).name
    if cfg.n < 1:
        raise ValueError(f"--n must be at least 1, got {cfg.n}")
    if cfg.noise < 0:
        raise ValueError(f"--noise must be >= 0, got {cfg.noise}")
    if cfg.max_tries is not None and cfg.max_tries < cfg.n:
        raise ValueError(f"--max-tries ({cfg.max_tries}) must be at least --n ({cfg.n})")
    out_dir = Path(cfg.data) if cfg.data else demos_dir(suite, cfg.artifacts)
    runs = [TaskRun(t, demo_path(out_dir, t.name), cfg) for t in parse_tasks(suite, cfg.tasks)]
    for r in runs:
        if r.complete and r.existing >= cfg.n:
            print(f"{r.task.name}: complete ({r.existing} demos), skipped")
        elif r.selected() is not None:   # enough finished tries already (interrupted before assembly)
            r.assemble()
    todo = [r for r in runs if not r.complete]
    total = sum(max(0, cfg.n - r.successes) for r in todo)
    bar = tqdm(total=total, desc=f"demos {suite}", unit="demo", dynamic_ncols=True)
    tries = [0, 0]
    t0 = time.perf_counter()
    executor = (ProcessPoolExecutor(max_workers=cfg.workers, mp_context=mp.get_context("spawn"),
                                    initializer=_worker_init) if cfg.workers > 1 else _Inline())
    try:
        with executor as ex:
            pending: dict[Future, TaskRun] = {}

            def fill() -> None:
                for r in todo:
                    while len(pending) < max(1, cfg.workers) and r.needs_more():
                        pending[ex.submit(_attempt, r.next_job())] = r
                    if len(pending) >= max(1, cfg.workers):
                        return

            fill()
            while pending:
                finished, _ = wait(list(pending), return_when=FIRST_COMPLETED)
                for f in finished:
                    run = pending.pop(f)
                    res = f.result()
                    run.record(res)
                    tries[0] += 1
                    tries[1] += res["success"]
                    if res["success"]:
                        bar.update()
                    bar.set_postfix_str(f"tries {tries[0]}, success {100 * tries[1] / tries[0]:.0f}%, "
                                        f"{run.task.name[:32]}")
                    # assemble once no try of this task is still running (the file then holds the
                    # first n successes in try order, the same set any later rerun would pick)
                    if not run.complete and not run.inflight and run.selected() is not None:
                        run.assemble()
                        tqdm.write(f"{run.task.name}: {cfg.n} demos -> {run.out} "
                                   f"({run.successes}/{len(run.done)} tries succeeded)")
                    had_error = run.error
                    run.check_hopeless()
                    if run.error and not had_error:
                        tqdm.write(f"error: {run.error}")
                fill()
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    summary = {}
    for r in runs:
        summary[r.task.name] = {"complete": r.complete, "tries": len(r.done), "successes": r.successes,
                                "failures": r.failures, "error": r.error, "file": str(r.out)}
    made = tries[1]
    if tries[0]:
        steps = sum(r.new_steps for r in runs)
        print(f"{tries[0]} tries, {tries[1]} successful ({100 * tries[1] / tries[0]:.0f}%), {wall:.0f} s: "
              f"{60 * made / wall:.1f} demos/min, {steps / wall:.1f} recorded steps/s with {cfg.workers} worker(s)")
    errors = [r.error for r in runs if r.error] + [
        f"task {r.task.name!r}: stopped with {r.successes} of {cfg.n} demos after {len(r.done)} tries"
        for r in runs if not r.complete and not r.error]
    if errors:
        raise ValueError("; ".join(errors))
    return summary


def main(argv: list[str] | None = None) -> None:
    generate(parse(DemosConfig, argv, prog="make demos"))
