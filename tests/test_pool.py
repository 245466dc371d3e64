"""The simulator pool survives what its workers do: a job that raises is reported, a worker process that
dies is an error naming it (never a driver waiting forever)."""
from __future__ import annotations

import os
import sys
import time

import pytest

from sims.pool import SimPool, WorkerDied


def echo(x):
    return x


def boom(x):
    raise ValueError(f"bad job {x}")


def die(code):
    os._exit(code)   # as a kill or a native crash: no reply, no exception


def test_a_dead_worker_is_an_error_naming_it_not_a_hang():
    with SimPool(2) as pool:
        pool.send(0, echo, 7)
        assert pool.recv(0) == ("ok", 7)
        pool.send(1, boom, 3)
        assert pool.recv(1) == ("error", "ValueError: bad job 3")   # a failed job: reported, worker kept
        pool.send(1, echo, 8)
        assert pool.recv(1) == ("ok", 8)
        pool.send(0, die, 3)
        t = time.perf_counter()
        with pytest.raises(WorkerDied, match=r"simulator worker 0 \(pid \d+\) died with exit code 3"):
            pool.recv(0)
        assert time.perf_counter() - t < 10
        pool.send(1, echo, 9)            # the other worker still serves
        assert pool.recv(1) == ("ok", 9)


def test_wait_any_wakes_on_a_dead_worker():
    with SimPool(2) as pool:
        pool.send(0, time.sleep, 6)
        pool.send(1, die, 5)
        assert pool.wait_any([0, 1]) == 1   # without the death wake-up: worker 0, once its sleep ends
        with pytest.raises(WorkerDied, match="exit code 5"):
            pool.recv(1)


def test_ready_returns_the_workers_that_replied_without_waiting_for_the_slowest():
    with SimPool(3) as pool:
        for w in range(3):                  # started and warm: the timing below is the jobs', not the spawns'
            pool.send(w, echo, w)
            assert pool.recv(w) == ("ok", w)
        pool.send(0, echo, 10)
        pool.send(1, time.sleep, 4)
        pool.send(2, echo, 12)
        t, seen = time.perf_counter(), {}
        while len(seen) < 2:
            got = pool.ready([w for w in range(3) if w not in seen])
            assert got and 1 not in got      # the sleeping worker is never "ready" before its reply
            seen.update({w: pool.recv(w) for w in got})
        assert time.perf_counter() - t < 3.0 and seen == {0: ("ok", 10), 2: ("ok", 12)}
        assert pool.ready([1]) == [1] and pool.recv(1) == ("ok", None)   # blocks until the slow one replies
        assert time.perf_counter() - t >= 3.9


def test_the_cli_reports_a_dead_worker_in_one_line(monkeypatch, capsys):
    import pipeline.__main__ as cli

    class Stage:
        @staticmethod
        def main(argv):
            with SimPool(1) as pool:
                pool.send(0, die, 9)
                pool.recv(0)
    monkeypatch.setitem(sys.modules, "fake_stage", Stage)
    monkeypatch.setitem(cli.STAGES, "fake", ("fake_stage", "a stage whose worker dies"))
    monkeypatch.delenv("GEOAWARE_DEBUG", raising=False)
    monkeypatch.delenv("GEOAWARE_INLINE", raising=False)      # the worker is a process of its own
    assert cli.main(["fake"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: simulator worker 0") and "exit code 9" in err[0]


def test_an_inline_pool_leaves_the_callers_torch_threads_even_when_torch_was_not_imported():
    """An inline pool makes its process the simulator (1 torch thread) and restores the count on close,
    also when torch is first imported by the pool itself: it once left 1 thread behind, so every later
    training in the process computed differently (test_library's exact replay caught it). In a fresh
    interpreter with 2 threads asked for: 2 before, 1 inside, 2 after."""
    import subprocess
    code = ("import sys; from sims.pool import SimPool; assert 'torch' not in sys.modules\n"
            "p = SimPool(1, inline=True); import torch; inside = torch.get_num_threads(); p.close()\n"
            "print(inside, torch.get_num_threads())")
    env = {**os.environ, "OMP_NUM_THREADS": "2"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[-2:] == ["1", "2"], out.stdout
