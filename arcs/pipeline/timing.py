"""Wall and CPU seconds per stage of ``arcs process`` (quality.json
``timings``: ``name`` and ``cpu_<name>``).
"""

from __future__ import annotations

import time


def _now():
    return time.perf_counter(), time.process_time()


class _Timer:
    """Wall and CPU seconds per stage (``name`` and ``cpu_<name>``): on a
    shared machine the CPU time is the one that measures the code."""

    def __init__(self):
        self.t = {}

    def add(self, name, t0):
        wall, cpu = _now()
        self.t[name] = self.t.get(name, 0.0) + wall - t0[0]
        self.t["cpu_" + name] = self.t.get("cpu_" + name, 0.0) + cpu - t0[1]
