"""One pool of simulator worker processes for every stage that runs episodes (demos, coverage, eval).

Each worker is a spawned process with its own environment cache (one live environment, rebuilt only
when the job asks for another simulator, suite, task or build option) and the thread settings a
simulator process wants (one OpenMP thread, quiet robosuite). Work is a module-level function plus
picklable arguments; the function runs in the worker and gets the cached environment with `env(...)`.

    with SimPool(workers=2) as pool:
        for result in pool.map_unordered(run_one, jobs):       # coverage, demos: independent jobs
            ...
        pool.send(0, reset_episode, spec, view, init)          # eval: worker 0 keeps its episode
        kind, payload = pool.recv(0)

`workers <= 1` with `inline=True`, or with GEOAWARE_INLINE=1 (sims/threads.py; the test suite sets it), runs
everything in this process (no spawn; tests and debugging). This process then keeps the environment cache
after the pool closes, as a worker keeps it between jobs: the next inline pool that asks for the same
environment finds it built (seconds for a LIBERO scene) instead of building it again.
A job that raises is reported as ("error", "<Type>: message") and the worker drops its environment;
the pool keeps running.

Simulators plug in by name: `SIMULATORS` maps a name to the environment class ("module:Class"), from
sims/suites.py's simulator registry, and `simulator_of(suite)` says which one a suite runs on (its
`Suite.simulator`). An `EnvSpec` names everything needed to build an environment, so the cache key is
the spec itself.
"""
from __future__ import annotations

import atexit
import importlib
import logging
import multiprocessing as mp
import os
import queue
import traceback
import warnings
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

from sims import suites as _suites
from sims.threads import WorkerDied, inline_processes, simulator_process, torch_thread_count

LIVENESS_POLL_S = 1.0   # how often a waiting driver checks that its worker process is still alive


# name -> environment class ("module:callable" taking (suite, task, **build options))
SIMULATORS = {name: sim.env for name, sim in _suites.SIMULATORS.items()}


def simulator_of(suite: str) -> str:
    """The simulator a suite runs on: `calvin` (env D, sims/calvin/env.py) or `libero` (LIBERO's suites)."""
    return _suites.get_suite(suite).simulator


@dataclass(frozen=True)
class EnvSpec:
    """Everything that decides which environment object a job needs (the cache key)."""
    suite: str
    task: int
    image_size: int = 128
    render: bool = True
    max_steps: int | None = None
    hard_reset: bool = True
    factory: str | None = None          # "module:Class" overriding the simulator's class (tests)
    options: tuple = field(default=())  # further keyword arguments, as sorted (key, value) pairs

    def build(self):
        cls = _import(self.factory or SIMULATORS[simulator_of(self.suite)])
        return cls(self.suite, self.task, image_size=self.image_size, render=self.render, max_steps=self.max_steps,
                   hard_reset=self.hard_reset, **dict(self.options))


def _import(spec: str):
    module, _, attr = spec.partition(":")
    return getattr(importlib.import_module(module), attr)


# ---- worker side --------------------------------------------------------------------------------
_CACHE: dict = {"spec": None, "env": None, "atexit": False}


def env(spec: EnvSpec):
    """The worker's environment for `spec`: the cached one, or a new one (closing the previous)."""
    if _CACHE["spec"] != spec:
        drop_env()
        _CACHE["env"], _CACHE["spec"] = spec.build(), spec
    return _CACHE["env"]


def current_env():
    """The environment the last `env(...)` call returned (None after an error or before any job)."""
    return _CACHE["env"]


def drop_env() -> None:
    e, _CACHE["env"], _CACHE["spec"] = _CACHE["env"], None, None
    if e is not None:
        try:
            e.close()
        except Exception:  # noqa: BLE001 - a broken env must not take the worker down
            pass


def _drop_at_exit() -> None:
    """Close the environment an inline pool left cached when this process ends (its GL context still alive)."""
    if not _CACHE.get("atexit"):
        atexit.register(drop_env)
        _CACHE["atexit"] = True


def configure_worker() -> None:
    """Thread (sims/threads.py) and logging settings of a simulator process."""
    simulator_process()   # simulators render and step; they never compute with torch
    warnings.filterwarnings("ignore")
    logging.getLogger("robosuite_logs").setLevel(logging.ERROR)


def _call(fn: Callable, args: tuple):
    try:
        return "ok", fn(*args)
    except Exception as e:  # noqa: BLE001 - a job's failure, reported and survived
        traceback.print_exc()
        drop_env()
        return "error", f"{type(e).__name__}: {e}"


def _worker_loop(inbox, outbox, parent: int) -> None:
    """Serve calls until told to stop, or until the driver process is gone (killed drivers leave no
    orphaned simulators behind: the parent is checked every few seconds while idle)."""
    configure_worker()
    while True:
        try:
            msg = inbox.get(timeout=5.0)
        except queue.Empty:
            if os.getppid() != parent:
                break
            continue
        if msg is None:
            break
        outbox.put(_call(*msg))
    drop_env()


# ---- driver side --------------------------------------------------------------------------------
class SimPool:
    """`workers` simulator processes with a queue pair each (see the module docstring)."""

    def __init__(self, workers: int, inline: bool = False):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.inline = (inline or inline_processes()) and workers == 1
        self.size = workers
        self._pending: list = [None] * workers   # inline: the call waiting for recv()
        self._procs, self._queues = [], []
        self._saved_threads = None
        if self.inline:   # this process becomes the simulator: its settings, restored by close()
            try:   # configure_worker imports torch: read the count it has before (else 1 thread would stay)
                import torch  # noqa: F401
            except ImportError:
                pass
            self._saved_threads = torch_thread_count()
            configure_worker()
            return
        ctx = mp.get_context("spawn")
        for _ in range(workers):
            inbox, outbox = ctx.Queue(), ctx.Queue()
            p = ctx.Process(target=_worker_loop, args=(inbox, outbox, os.getpid()), daemon=True)
            p.start()
            self._procs.append(p)
            self._queues.append((inbox, outbox))

    def send(self, worker: int, fn: Callable, *args) -> None:
        """Start fn(*args) on `worker` (fn: a module-level function; args: picklable)."""
        if self.inline:
            self._pending[worker] = (fn, args)
        else:
            self._queues[worker][0].put((fn, args))

    def recv(self, worker: int) -> tuple[str, object]:
        """Wait for `worker`'s reply: ("ok", result) or ("error", message). A worker process that died
        (killed, out of memory, a crash in native code) raises WorkerDied instead of waiting forever."""
        if self.inline:
            call, self._pending[worker] = self._pending[worker], None
            return _call(*call)
        outbox, proc = self._queues[worker][1], self._procs[worker]
        while True:
            try:
                return outbox.get(timeout=LIVENESS_POLL_S)
            except queue.Empty:
                if proc.is_alive():
                    continue
            try:   # a reply sent just before the process ended may still be in the pipe
                return outbox.get(timeout=LIVENESS_POLL_S)
            except queue.Empty:
                raise WorkerDied(f"simulator worker {worker} (pid {proc.pid}) died with exit code {proc.exitcode} "
                                 f"before replying; its episode is lost (killed, out of memory, or a native crash)") from None

    def map_unordered(self, fn: Callable, jobs: Iterable) -> Iterator[tuple[object, str, object]]:
        """Yield (job, kind, result) as the jobs finish, keeping every worker busy; more jobs may be fed
        while iterating if `jobs` is a generator (it is read lazily, one job per idle worker)."""
        it = iter(jobs)
        busy: dict[int, object] = {}
        for w in range(self.size):
            job = next(it, None)
            if job is None:
                break
            self.send(w, fn, job)
            busy[w] = job
        while busy:
            w = self.wait_any(busy)
            kind, result = self.recv(w)
            job = busy.pop(w)
            yield job, kind, result
            nxt = next(it, None)
            if nxt is not None:
                self.send(w, fn, nxt)
                busy[w] = nxt

    def wait_any(self, busy: Iterable[int]) -> int:
        """Block until one of the `busy` workers has a reply ready; returns that worker."""
        return self.ready(busy)[0]

    def ready(self, busy: Iterable[int]) -> list[int]:
        """Block until at least one of the `busy` workers has a reply; returns every one that has one now
        (in worker order). Evaluation acts on these at once instead of waiting for the slowest worker, so
        the model runs for some episodes while the others' simulators render (inline: all of them)."""
        busy = sorted(busy)
        if self.inline or not busy:
            return busy
        from multiprocessing.connection import wait
        readers = {self._queues[w][1]._reader: w for w in busy}   # noqa: SLF001 - Queue exposes no wait()
        readers.update({self._procs[w].sentinel: w for w in busy})   # a dead worker is "ready": recv() raises
        return sorted({readers[r] for r in wait(list(readers))})

    def close(self) -> None:
        if self.inline:   # the environment stays cached, as in a worker between jobs (module docstring)
            _drop_at_exit()
            if self._saved_threads:
                import torch
                torch.set_num_threads(self._saved_threads)
            return
        for inbox, _ in self._queues:
            inbox.put(None)
        for p in self._procs:
            p.join(timeout=30)
            if p.is_alive():
                p.terminate()
        self._procs, self._queues = [], []

    def __enter__(self) -> "SimPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---- episode stepping, for drivers that choose every action (evaluation) -------------------------
def reset_episode(spec: EnvSpec, view, init, placement: str = "fixed") -> tuple[dict, bool, bool, dict]:
    """Build or reuse the env, set the view, reset to `init`: a fixed init-state index or flat state, or,
    with placement sampled / wide, the placement seed (sims/libero/placement.py). Returns what a step returns:
    (obs, success False, done False, timings: the reset's seconds)."""
    import time
    t0 = time.perf_counter()
    e = env(spec)
    obs = start_episode(e, view, init, placement)
    e.timings = {"sim": 0.0, "render": 0.0, "reset": time.perf_counter() - t0}
    return obs, False, False, dict(e.timings)


def start_episode(e, view, init, placement: str = "fixed") -> dict:
    """Set the view and reset `e` to `init` (a fixed init-state index or flat state; with placement sampled /
    wide / seeded, the placement seed): how every episode starts, in `make eval` and in the gymnasium
    environments (sims/gym_env.py). Returns the first observation."""
    e.set_view(view)
    if placement != "fixed":   # a seed: the suite's simulator draws the scene (sims/libero/placement.py, sims/calvin/env.py)
        init = _suites.scenes(e.suite if isinstance(e.suite, str) else e.suite.name).initial_state(e, placement, int(init))
    return e.reset(init)


def step_episode(action) -> tuple[dict, bool, bool, dict]:
    """One step of the worker's current episode: (obs, success, done, timings)."""
    e = current_env()
    if e is None:
        raise RuntimeError("step before reset: the worker has no environment")
    obs, success, done = e.step(action)
    return obs, success, done, dict(e.timings)
