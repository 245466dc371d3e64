"""OpenMP wait policy per process (sims/threads.py): passive everywhere, spinning in `run_alone`."""
from __future__ import annotations

import os

import pytest

from sims import threads
from sims.threads import WorkerDied


@pytest.fixture()
def environ(monkeypatch):
    """A clean slate: neither the user nor this module has chosen a wait policy; run_alone spawns (the suite's
    GEOAWARE_INLINE unset)."""
    monkeypatch.delenv(threads.INLINE, raising=False)
    monkeypatch.delenv(threads.WAIT, raising=False)
    monkeypatch.delenv(threads.CHOSEN, raising=False)
    return monkeypatch


def test_passive_unless_the_user_chose(environ):
    threads.passive_openmp()
    assert os.environ[threads.WAIT] == "PASSIVE" and os.environ[threads.CHOSEN] == "passive"
    env = threads.spinning_environ()
    assert threads.WAIT not in env and env[threads.CHOSEN] == "spin"
    environ.setenv(threads.WAIT, "PASSIVE")          # spinning_environ changed nothing here
    assert os.environ[threads.CHOSEN] == "passive"

    environ.delenv(threads.CHOSEN)                     # the user's own choice is kept everywhere
    environ.setenv(threads.WAIT, "ACTIVE")
    threads.passive_openmp()
    assert os.environ[threads.WAIT] == "ACTIVE" and threads.spinning_environ()[threads.WAIT] == "ACTIVE"

    environ.delenv(threads.WAIT)                       # a process started by run_alone stays spinning
    environ.setenv(threads.CHOSEN, "spin")
    threads.passive_openmp()
    assert threads.WAIT not in os.environ


def test_run_alone_child_spins_parent_stays_passive(environ):
    threads.passive_openmp()
    assert threads.run_alone(os.getenv, threads.WAIT) is None      # libgomp's default in the child
    assert threads.run_alone(os.getenv, threads.CHOSEN) == "spin"
    assert os.environ[threads.WAIT] == "PASSIVE"                   # the parent's environment is restored
    assert threads.run_alone(os.getpid) != os.getpid()
    environ.delenv(threads.CHOSEN)
    environ.setenv(threads.WAIT, "PASSIVE")                        # the user's PASSIVE reaches the child
    assert threads.run_alone(os.getenv, threads.WAIT) == "PASSIVE"


def test_run_alone_errors_reach_the_caller(environ):
    with pytest.raises(ValueError, match="invalid literal"):
        threads.run_alone(int, "x")
    with pytest.raises(WorkerDied, match="_exit ran in its own process"):
        threads.run_alone(os._exit, 3)


def test_run_alone_interrupted_while_it_waits_passes_a_sigterm_on(environ):
    import signal
    import time

    def ctrl_c(signum, frame):
        raise KeyboardInterrupt
    before = signal.signal(signal.SIGALRM, ctrl_c)
    t = time.perf_counter()
    try:
        signal.setitimer(signal.ITIMER_REAL, 3.0)                   # Ctrl-C in the parent while the child sleeps
        with pytest.raises(KeyboardInterrupt):
            threads.run_alone(time.sleep, 60)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, before)
    assert time.perf_counter() - t < 30                              # the child got the SIGTERM: not its 60 s
