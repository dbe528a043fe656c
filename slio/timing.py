"""Wall and CPU seconds of named stages, for benchmarks and run records.

    stages = Stages()
    with stages("render"):
        ...
    stages.seconds  # {"render": {"wall_s": 1.2, "cpu_s": 2.3}}

CPU time is the whole process's (all threads), so a stage that runs on two cores shows ~2x its
wall time. A stage entered twice adds up.
"""
from __future__ import annotations

import contextlib
import time
from typing import Iterator

__all__ = ["Stages", "NO_STAGES"]


class Stages:
    """A record of stage timings (module docstring)."""

    def __init__(self) -> None:
        self.seconds: dict[str, dict[str, float]] = {}

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        wall, cpu = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            entry = self.seconds.setdefault(name, {"wall_s": 0.0, "cpu_s": 0.0})
            entry["wall_s"] += time.perf_counter() - wall
            entry["cpu_s"] += time.process_time() - cpu


class _NoStages(Stages):
    """A Stages that records nothing, for callers that do not ask for timings."""

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        yield


NO_STAGES = _NoStages()
