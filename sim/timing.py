"""Where a closed-loop step's time goes: lap timers that ``riskmap bench closed-loop`` turns on.

The step's code calls ``lap(phase)`` at the end of each piece of work: the time since the previous lap (or since
``start_step``) is charged to ``phase``. ``end_step`` charges the rest to ``glue`` and keeps the step's split, so
a step's phases sum to its wall time exactly (the timers' own cost included, some microseconds a step). Each lap
also charges this thread's CPU time (``time.thread_time``: SUMO and a one-thread torch run in it) to the phase,
under ``cpu:<phase>``: on a busy machine the wall time holds the waits for a core, the CPU time does not. Off
(the default) ``lap`` returns at once: one call and one test per lap, nothing recorded.

Phases (``PHASES``):

- ``sumo_step``: ``libsumo.simulationStep``;
- ``libsumo``: every other libsumo call of the step (the subscription read, the ego's speed, odometer, collisions,
  subscribing departed vehicles, placements);
- ``perception``: the field-of-view rays and visibility (``sim.planning.perception.perceive``);
- ``risk``: the method's risk model (``Planner.estimate_risk``; the learned model's forward pass);
- ``obstacles``: the visible agents' occupancy of the path (``path_occupancy_s``), the QP's obstacle input;
- ``qp_setup``: the speed problem and the QP's numbers (``SpeedProblem``, CasADi evaluations, warm start, the
  profile checks and the solution);
- ``qp_solve``: OSQP's update, warm start and solve;
- ``glue``: everything else (the loop, the record, placement checks, the plan's checks).

An episode's set-up has its own laps (``episode_lap``, phases ``EPISODE_PHASES``): the hidden agents' draw, the
network (conversion or cache), SUMO's start, the lights, the traffic and the ego, the loop itself, the log (the
ground-truth labels) and SUMO's close.

Not thread-safe (one closed loop per process, as libsumo).
"""

from __future__ import annotations

import time

PHASES = ("sumo_step", "libsumo", "perception", "risk", "obstacles", "qp_setup", "qp_solve", "glue")

EPISODE_PHASES = ("hidden_agents", "network", "sumo_start", "signals", "traffic", "loop", "log", "sumo_close")

_on = False
_last = 0.0
_last_cpu = 0.0
_current: dict[str, float] = {}
_steps: list[dict[str, float]] = []
_episode_last = 0.0
_episode: dict[str, float] = {}
_episodes: list[dict[str, float]] = []


def enable() -> None:
    """Turn the timers on and forget every recorded step and episode."""
    global _on
    _on = True
    _steps.clear()
    _episodes.clear()


def disable() -> tuple[list[dict[str, float]], list[dict[str, float]]]:
    """Turn the timers off; the recorded splits ([s] per phase, and ``cpu:<phase>`` for a step's CPU time):
    one dict per step, one per episode."""
    global _on
    _on = False
    steps, episodes = list(_steps), list(_episodes)
    _steps.clear()
    _episodes.clear()
    return steps, episodes


def start_step(now: float) -> None:
    """A step starts at ``now`` (``time.perf_counter()``, the same reading as the step's own clock)."""
    global _last, _last_cpu
    if _on:
        _current.clear()
        _last, _last_cpu = now, time.thread_time()


def lap(phase: str) -> None:
    """Charge the time since the previous lap to ``phase``."""
    global _last, _last_cpu
    if _on:
        now, cpu = time.perf_counter(), time.thread_time()
        _current[phase] = _current.get(phase, 0.0) + now - _last
        key = "cpu:" + phase
        _current[key] = _current.get(key, 0.0) + cpu - _last_cpu
        _last, _last_cpu = now, cpu


def end_step(now: float) -> None:
    """The step ends at ``now``: the rest since the last lap is glue; keep the step's split."""
    if _on:
        _current["glue"] = _current.get("glue", 0.0) + now - _last
        _current["cpu:glue"] = _current.get("cpu:glue", 0.0) + time.thread_time() - _last_cpu
        _steps.append({key: _current.get(key, 0.0) for phase in PHASES for key in (phase, "cpu:" + phase)})


def start_episode() -> None:
    """An episode starts now."""
    global _episode_last
    if _on:
        _episode.clear()
        _episode_last = time.perf_counter()


def episode_lap(phase: str) -> None:
    """Charge the episode's time since its previous lap to ``phase``."""
    global _episode_last
    if _on:
        now = time.perf_counter()
        _episode[phase] = _episode.get(phase, 0.0) + now - _episode_last
        _episode_last = now


def end_episode() -> None:
    """The episode ends now (its last phase lapped): keep its split."""
    if _on:
        _episodes.append({phase: _episode.get(phase, 0.0) for phase in EPISODE_PHASES})
