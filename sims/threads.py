"""Thread settings, the one place they are made (no torch import here: the first must run before it).

    passive_openmp()              # a process's first line: idle OpenMP threads sleep instead of spinning
    simulator_process()           # a simulator worker: one OpenMP / torch thread, passive waiters
    with torch_threads(1): ...    # torch's thread count for a block, the caller's restored after
    run_alone(fn, *args)          # fn in a fresh process whose OpenMP threads spin (training alone)
    GEOAWARE_INLINE=1             # run_alone and one-worker SimPools run in the calling process instead

OpenMP threads that busy-wait at every barrier stall for whole time slices when another process (a
simulator worker, a renderer) holds a core: a tiny-model training step measured 3x slower here, and
a learn-check training step beside a busy process 366 ms spinning vs 224 ms passive. When nothing
else runs, sleeping waiters cost their wake-ups: the same step alone took 155 ms passive vs 103 ms
with libgomp's default (spin a while, then sleep; README, "Learning check"). So every process is
passive, except a call made through `run_alone` (the learn-check's trainings), which has the cores
to itself. libgomp reads OMP_WAIT_POLICY once, when torch loads it: hence a fresh process.
An OMP_WAIT_POLICY the user set is kept everywhere.

`GEOAWARE_INLINE=1` (set by tests/conftest.py for the test suite, and useful under a debugger) makes
`run_alone` call fn in this process and a one-worker SimPool (sims/pool.py) run its simulator here: no
spawn, no second import of torch and the simulators, at the cost of the isolation those processes give
(their thread settings; a native crash takes the caller down). Tests of the process boundary unset it.
"""
from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator


WAIT = "OMP_WAIT_POLICY"
CHOSEN = "GEOAWARE_OMP_WAIT"   # set beside WAIT when this module chose it: "passive", or "spin" (run_alone)
INLINE = "GEOAWARE_INLINE"     # "1": run_alone and one-worker pools stay in the calling process (module docstring)


class WorkerDied(RuntimeError):
    """A worker process (a SimPool simulator worker, or a function run alone in its own process) ended
    while the caller waited for its reply."""


def inline_processes() -> bool:
    """Whether GEOAWARE_INLINE asks for in-process run_alone calls and one-worker pools."""
    return os.environ.get(INLINE, "").strip().lower() in ("1", "true", "yes", "on")


def passive_openmp() -> None:
    """OMP_WAIT_POLICY=PASSIVE (before torch is imported), unless the user set OMP_WAIT_POLICY or this
    process was started by `run_alone`."""
    if os.environ.get(CHOSEN) == "spin" or (WAIT in os.environ and CHOSEN not in os.environ):
        return
    os.environ[WAIT], os.environ[CHOSEN] = "PASSIVE", "passive"


def spinning_environ(environ: dict[str, str] | None = None) -> dict[str, str]:
    """The environment (default: this process's) for a process that computes alone: libgomp's default
    wait policy (spin a while, then sleep) in place of the PASSIVE this module set; a user's
    OMP_WAIT_POLICY is kept."""
    env = dict(os.environ if environ is None else environ)
    if env.get(CHOSEN) == "passive":
        env.pop(WAIT)
        env[CHOSEN] = "spin"
    return env


def run_alone(fn, *args, **kwargs):
    """fn(*args, **kwargs) in a fresh (spawned) process with `spinning_environ()`; returns its result and
    re-raises its exception; interrupted while it waits (Ctrl-C, or a SIGTERM the CLI turns into one), it sends
    the process a SIGTERM and waits for it to end. For work that has the cores to itself (a training between simulator stages):
    its torch threads spin instead of sleeping at every barrier. fn and its arguments must pickle."""
    if inline_processes():
        return fn(*args, **kwargs)
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    saved = dict(os.environ)
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        try:
            os.environ.clear()
            os.environ.update(spinning_environ(saved))
            future = pool.submit(fn, *args, **kwargs)   # the process starts here, with this environment
        finally:
            os.environ.clear()
            os.environ.update(saved)
        try:
            return future.result()
        except BrokenProcessPool as e:
            raise WorkerDied(f"{getattr(fn, '__name__', fn)} ran in its own process, which ended before it returned "
                             f"(killed, or out of memory?): {e}") from None
        except BaseException:
            if not future.done():      # interrupted while waiting: pass a SIGTERM on (a training checkpoints and stops)
                for proc in list(pool._processes.values()):
                    proc.terminate()
            raise


def simulator_process() -> None:
    """A process that renders and steps simulators and never computes with torch: one thread."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    passive_openmp()
    try:
        import torch
        torch.set_num_threads(1)
    except ImportError:
        pass


def torch_thread_count() -> int | None:
    """torch's intra-op thread count, or None when torch is not imported (nothing to save)."""
    return sys.modules["torch"].get_num_threads() if "torch" in sys.modules else None


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """torch's intra-op thread count set to `n` for the block (None: left as it is); the count the
    caller had is restored afterwards, so a library call leaves no global change."""
    import torch
    saved = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(saved)
