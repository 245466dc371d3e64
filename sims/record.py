"""What both simulators' recorders share: a rollout's per-step rows, stacked into arrays at the end.

`sims.libero.record.Recorder` records a LIBERO rollout and `sims.calvin.record.CalvinRecorder` a CALVIN
one, each into a `formats.demos.Demo` (the official LIBERO layout: obs t is seen before action t).
"""
from __future__ import annotations

import numpy as np


class StepRows:
    """Per-step rows of a rollout, stacked into arrays at the end (the part both recorders share)."""

    def __init__(self, keys: tuple[str, ...]):
        self._rows: dict[str, list] = {k: [] for k in keys}

    def _clear(self) -> None:
        for v in self._rows.values():
            v.clear()

    def __len__(self) -> int:
        return len(self._rows["actions"])

    def _stacked(self) -> dict[str, np.ndarray]:
        if not len(self):
            raise ValueError("no steps recorded")
        return {k: np.stack(v) for k, v in self._rows.items()}
