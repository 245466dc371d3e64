"""Thread settings, the one place they are made (no torch import here: the first must run before it).

    passive_openmp()              # a process's first line: idle OpenMP threads sleep instead of spinning
    simulator_process()           # a simulator worker: one OpenMP / torch thread, passive waiters
    with torch_threads(1): ...    # torch's thread count for a block, the caller's restored after

OpenMP threads that busy-wait at every barrier stall for whole time slices when another process (a
simulator worker, a renderer) holds a core: a tiny-model training step measured 3x slower here;
sleeping waiters cost little when the machine is idle. The environment variables only take effect
if set before torch (and its OpenMP runtime) is imported.
"""
from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator


def passive_openmp() -> None:
    """OMP_WAIT_POLICY=PASSIVE unless the environment says otherwise (before torch is imported)."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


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
