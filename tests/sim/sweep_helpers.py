"""Planners and scenes for the sweep tests; a module of its own so that worker processes (local or Ray) import it.

``test-dies-once`` kills its own process (SIGKILL, as the OOM killer or a libsumo segfault would) the first
time it plans for a given marker file, and plans as NOAP afterwards; ``test-kills-scene`` kills it at every episode
of one scene; ``test-slow`` is NOAP that sleeps at
every step, so that a sweep is still running when a test kills it.
"""

from __future__ import annotations

import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

from scenarios.womd import write_scenarios
from sim.planning.methods import PLANNERS, register_planner
from sim.planning.methods.noap import NoapPlanner
from tests.sim.test_open_loop import _scene, _track


@dataclass(frozen=True)
class DiesOnceConfig:
    """Attributes:
        marker: file created just before the first kill; while it exists the planner plans normally.
    """

    marker: str = ""


class _DiesOnce(NoapPlanner):
    """NOAP, except that its first plan for a missing marker file kills its process with SIGKILL."""

    config_class = DiesOnceConfig

    def _plan(self, planner_input):
        marker = Path(self.config.marker)
        if self.config.marker and not marker.exists():
            marker.write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
        return super()._plan(planner_input)


@dataclass(frozen=True)
class KillsSceneConfig:
    """Attributes:
        scene: the scenario id whose every episode kills its worker process (SIGKILL at its first plan).
    """

    scene: str = ""


class _KillsScene(NoapPlanner):
    """NOAP, except that it kills its process with SIGKILL whenever it plans for scene ``config.scene``."""

    config_class = KillsSceneConfig

    def _plan(self, planner_input):
        if planner_input.scenario_id == self.config.scene:
            os.kill(os.getpid(), signal.SIGKILL)
        return super()._plan(planner_input)


class _Slow(NoapPlanner):
    """NOAP that takes 50 ms more per step."""

    def _plan(self, planner_input):
        time.sleep(0.05)
        return super()._plan(planner_input)


if "test-dies-once" not in PLANNERS:
    register_planner("test-dies-once")(_DiesOnce)
if "test-kills-scene" not in PLANNERS:
    register_planner("test-kills-scene")(_KillsScene)
if "test-slow" not in PLANNERS:
    register_planner("test-slow")(_Slow)


def hand_shard(path: Path, n: int = 2, parked: bool = False) -> Path:
    """``n`` tiny hand-made scenes (an ego behind a slow car) in one shard; ``parked`` adds one without an ego."""
    scenes = [_scene([_track(0.0, 0.0, 8.0 + i, 0.0), _track(70.0, 0.0, 1.0, 0.0)], scenario_id=f"hand-{i}")
              for i in range(n)]
    if parked:
        scenes.append(_scene([_track(0.0, 0.0, 0.0, 0.0)], scenario_id="hand-parked"))
    write_scenarios(path, scenes)
    return path


def worker_state(_task) -> dict:
    """What a worker process holds (for the warm-up tests): its kept planners' methods, its thread settings, whether
    it has imported what the first row needs (``FIRST_ROW_MODULES``), and its parent's (the forkserver's) threads."""
    import sys

    from sim.engine import runner, worker_modules

    return {"planners": sorted(planner.name for planner in runner._PLANNERS.values()),
            "threads": {name: os.environ.get(name) for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")},
            "first_row_modules": all(name in sys.modules for name in worker_modules.FIRST_ROW_MODULES),
            "parent_threads": len(os.listdir(f"/proc/{os.getppid()}/task"))}
