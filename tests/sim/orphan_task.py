"""A task for the orphan tests, in a module that imports nothing heavy (each worker imports it)."""

from __future__ import annotations

import os
import time


def write_ticks(path: str) -> int:
    """Append a line to ``path`` every 20 ms for 30 s; the worker's pid."""
    for tick in range(1500):
        with open(path, "a") as handle:
            handle.write(f"{tick}\n")
        time.sleep(0.02)
    return os.getpid()
