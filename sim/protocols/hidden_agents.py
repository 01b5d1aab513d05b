"""Which hidden agents an episode gets: ONE seeded choice that both protocols use.

``choose_hidden_agents(scenario, ego, seed, config, fov, ...)`` draws the episode's generated hidden agents
(initial states in the blind zones of the run's sensor ``fov`` and their futures, from a generator of
``scenarios.generators``) from ``seed``. The open loop replays them as extra agents (``with_hidden_tracks``);
the closed loop inserts them into SUMO where the ego cannot see them. Because both call this one function with
the same (scene, ego, seed, config, fov), an open and a closed episode of one key share their hidden agents.

Every requested agent is accounted for: the choice holds the agents it found and, for each one it did not,
a ``MissingAgent`` with the reason (``scenarios.hidden.SamplingReport``). The paper's draw at the window's first
step comes first, unchanged (an episode it fills is the same as before); where it finds fewer than requested,
more draws follow at that step (rejection sampling's own distribution, only with more tries) and then at later
steps of the window every ``FILL_STRIDE_STEPS``, from the ego's logged pose there, each agent placed at the step
it was found hidden at (it enters the episode then). Real scenes' blind zones mostly form as the ego nears the
junction (behind queued and parked vehicles), not at its first step.

With ``generator="none"`` no agent is generated: the scene's logged occluded agents (the ego
set-up's ``hidden_indices``) are the hidden agents, and in the log replay the seed then drives
nothing (``seed_drives``).
"""

from __future__ import annotations

import dataclasses
import json
import zlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from scenarios.hidden import HiddenAgent, HiddenAgentConfig
from scenarios.model import ObjectType, Scenario, Tracks
from scenarios.visibility import FovConfig

if TYPE_CHECKING:
    from sim.protocols.episode import EgoSetup

HIDDEN_ID_BASE = 2_000_000
"""Generated hidden agent k gets track id ``HIDDEN_ID_BASE + k`` (WOMD ids are far below)."""

FILL_STRIDE_STEPS = 5
"""[steps] later steps of the window a short draw is continued at (0.5 s apart at 10 Hz)."""
FILL_ATTEMPTS_PER_AGENT = 300
"""Rejection draws per missing agent at each fill step (the paper's draw makes 30)."""
MIN_REMAINING_S = 1.0
"""[s] no agent is placed later than this before the window's end (it could not reach the ego's path)."""


@dataclass(frozen=True)
class MissingAgent:
    """A requested hidden agent that no blind zone gave: its id and why."""

    agent_id: int
    reason: str


@dataclass(frozen=True)
class HiddenChoice:
    """An episode's hidden agents: the generated ones, each one realised future on the episode window
    (``scenarios.hidden.HiddenAgent`` with S = 1, ``HiddenAgent.on_window``), what drew them, how many were
    requested and, for each requested one not found, why (``missing``); ``spares``, drawn after them where a
    protocol asked, stand in for one it cannot insert (``sim.protocols.closed_loop``)."""

    generator: str
    seed: int
    agents: tuple[HiddenAgent, ...] = field(default_factory=tuple)
    requested: int = 0
    missing: tuple[MissingAgent, ...] = field(default_factory=tuple)
    spares: tuple[HiddenAgent, ...] = field(default_factory=tuple)


def seed_drives(config: HiddenAgentConfig) -> tuple[str, ...]:
    """What an episode seed drives through the hidden-agent choice (empty: nothing)."""
    return (f"hidden-agent samples ({config.generator})",) if config.generates else ()


_GENERATORS: dict[tuple[Any, ...], Any] = {}  # this process's generators, models loaded (``_kept_generator``)
_KEPT_GENERATORS = 8


def _kept_generator(name: str, fov: FovConfig, checkpoint: str, horizon_s: float) -> Any:
    """``make_hidden_generator`` once per process and arguments: a generator draws from the rng it is handed and
    keeps nothing of a draw, so the episodes after the first reuse it (and its loaded checkpoint)."""
    from scenarios.generators import make_hidden_generator

    key = (name, repr(fov), checkpoint, float(horizon_s))
    generator = _GENERATORS.get(key)
    if generator is None:
        generator = make_hidden_generator(name, fov, checkpoint, horizon_s=horizon_s)
        while len(_GENERATORS) >= _KEPT_GENERATORS:
            _GENERATORS.pop(next(iter(_GENERATORS)))
        _GENERATORS[key] = generator
    return generator


def forget_generators() -> None:
    """Drop this process's kept generators."""
    _GENERATORS.clear()


def choose_hidden_agents(scenario: Scenario, ego: EgoSetup, seed: int, config: HiddenAgentConfig, fov: FovConfig,
                         first_step: int, num_steps: int, spares: int = 0) -> HiddenChoice:
    """The episode's generated hidden agents, drawn from ``seed`` (the same in every protocol).

    Args:
        scenario: the scene.
        ego: its ego set-up (the agents are hidden from this ego).
        seed: the episode seed; the draw is ``np.random.default_rng([seed, crc32(scene id)])``.
        config: the hidden agents (``RunConfig.hidden``); a ``horizon_s`` of None is the window's span.
        fov: the ego's sensor (``RunConfig.fov``): the agents start hidden from it.
        first_step: scene step the episode window starts at.
        num_steps: T, steps of the window.
        spares: agents drawn after the requested ones (``HiddenChoice.spares``), for a protocol that may fail to
            insert one (the closed loop); they come after every draw of the requested agents, which they
            therefore leave as they are.
    """
    if not config.generates:
        return HiddenChoice(config.generator, int(seed))
    from scenarios.hidden import sample_initial_states_report

    # 1. Initial states in the ego's blind zones at the window's first step (its logged pose and path).
    rng = np.random.default_rng([int(seed), zlib.crc32(scenario.scenario_id.encode()), 7])
    window_s = (num_steps - 1) * scenario.dt_s
    if config.horizon_s is None:
        config = dataclasses.replace(config, horizon_s=window_s)
    states, report = sample_initial_states_report(scenario, ego.ego_index, first_step, config, rng, fov=fov)
    # 2. Their futures from the generator over the window; one future per agent, drawn by the futures' weights.
    generator = _kept_generator(config.generator, fov, config.checkpoint, window_s)
    found: list[HiddenAgent] = []  # the requested agents, then the spares
    lost = 0  # generated futures that miss the window (their ids stay unused)

    def realise(states: tuple) -> None:
        nonlocal lost
        for hidden in generator.generate(scenario, ego.ego_index, states, config.futures, rng):
            s = int(rng.choice(hidden.num_samples, p=hidden.weights)) if hidden.num_samples > 1 else 0
            realised = hidden.on_window(s, first_step, num_steps, scenario.dt_s, HIDDEN_ID_BASE + len(found) + lost)
            if realised is not None:
                found.append(realised)
            else:
                lost += 1

    realise(states)
    # 3. Short: more draws at the first step, then at later steps of the window (module docstring).
    reports = [report]
    tracks = scenario.tracks
    last_step = min(first_step + num_steps - 1, tracks.num_steps - 1)
    fill_steps = [first_step, *range(first_step + FILL_STRIDE_STEPS, last_step + 1, FILL_STRIDE_STEPS)]

    def fill(total: int, reports: list) -> None:
        for step in fill_steps:
            need = total - len(found)
            remaining_s = (first_step + num_steps - 1 - step) * scenario.dt_s
            if need <= 0 or remaining_s < MIN_REMAINING_S:
                return
            if not tracks.valid[ego.ego_index, step]:
                continue
            k = step - first_step
            avoid = np.array([[*a.xy_m[0, k], a.yaw_rad[0, k], a.length_m, a.width_m] for a in found
                              if a.valid[0, k]]).reshape(-1, 5)  # (M, 5) the agents found so far, at this step
            wanted = dataclasses.replace(config, num_agents=need, horizon_s=min(float(config.horizon_s), remaining_s))
            states, report = sample_initial_states_report(scenario, ego.ego_index, step, wanted, rng, fov=fov,
                                                          avoid_boxes=avoid, max_draws=need * FILL_ATTEMPTS_PER_AGENT)
            reports.append(report)
            if states:
                realise(states)

    if len(found) < config.num_agents:
        fill(config.num_agents, reports)
    agents = tuple(found)
    reason = _missing_reason(reports, fov, lost)
    missing = tuple(MissingAgent(HIDDEN_ID_BASE + len(agents) + lost + k, reason)
                    for k in range(config.num_agents - len(agents)))
    if spares > 0:  # ids after the missing ones'
        lost += len(missing)
        fill(len(agents) + spares, [])
    return HiddenChoice(config.generator, int(seed), agents, int(config.num_agents), missing,
                        tuple(found[len(agents):]))


def _missing_reason(reports: list, fov: FovConfig, lost: int) -> str:
    """Why an agent was not found, from the draws' reports (the first is the paper's draw at the first step)."""
    first = reports[0]
    later = reports[1:]
    steps = sorted({r.step for r in reports})
    no_zone = sum(r.blind_segments == 0 for r in later)
    no_reach = sum(r.blind_segments > 0 and r.reachable_segments == 0 for r in later)
    rejected = len(later) - no_zone - no_reach
    text = f"not found in the ego's blind zones: {first.reason(fov.range_m)}"
    if later:
        text += (f"; then at steps {steps[0]}-{steps[-1]} ({len(later)} tries, {FILL_STRIDE_STEPS} steps apart): "
                 f"{no_zone} with no blind zone, {no_reach} with none reaching the ego's path in the time left, "
                 f"{rejected} where every draw was rejected")
    if lost:
        text += f"; {lost} generated future(s) outside the episode's window"
    return text


class HiddenAgentShortfall(ValueError):
    """An episode placed fewer generated hidden agents than its config requires (``HiddenAgentConfig.required``)."""


def check_placed(columns: dict[str, Any], config: HiddenAgentConfig) -> None:
    """Refuses an episode whose protocol columns (``hidden_agents_placed``, ``hidden_agents_json``) show fewer
    placed agents than ``config.required``, naming each unplaced agent's reason.

    Raises:
        HiddenAgentShortfall: the row becomes a failed one (``sim.engine.runner.run_episode``), its hidden-agent
            columns kept.
    """
    required = config.required
    placed = int(columns.get("hidden_agents_placed", 0))
    if placed >= required:
        return
    entries = [e for e in json.loads(columns.get("hidden_agents_json", "[]"))
               if e.get("kind") == "hidden" and not e.get("placed", False)]
    rule = (f"min_placed {config.min_placed}" if config.min_placed is not None
            else "every requested agent must be placed; [hidden] min_placed accepts fewer")
    grouped: dict[tuple[str, str], list[str]] = {}  # the same reason once, with every agent it holds for
    for e in entries:
        grouped.setdefault((str(e.get("status")), e.get("reason") or "no reason recorded"), []).append(str(e["id"]))
    why = "; ".join(f"agent {', '.join(ids)}: {status}: {reason}" for (status, reason), ids in grouped.items())
    raise HiddenAgentShortfall(f"placed {placed} of {int(columns.get('hidden_agents_requested', 0))} requested "
                               f"hidden agents, {required} required ({rule}); {why}")


def with_hidden_tracks(scenario: Scenario, choice: HiddenChoice, first_step: int) -> Scenario:
    """The scene with the generated agents appended as vehicle tracks (their window placed from ``first_step``)."""
    if not choice.agents:
        return scenario
    tracks = scenario.tracks
    t = tracks.num_steps
    n = len(choice.agents)
    xy = np.zeros((n, t, 2))
    yaw = np.zeros((n, t))
    vel = np.zeros((n, t, 2))
    valid = np.zeros((n, t), bool)
    length = np.zeros((n, t))
    width = np.zeros((n, t))
    for k, agent in enumerate(choice.agents):  # each realises one future (scenarios.hidden.HiddenAgent.on_window)
        window = min(agent.num_steps, t - first_step)
        sl = slice(first_step, first_step + window)
        xy[k, sl], yaw[k, sl] = agent.xy_m[0, :window], agent.yaw_rad[0, :window]
        vel[k, sl], valid[k, sl] = agent.vel_mps[0, :window], agent.valid[0, :window]
        length[k], width[k] = agent.length_m, agent.width_m
    extra = Tracks(ids=np.array([a.agent_id for a in choice.agents], np.int64),
                   object_type=np.full(n, int(ObjectType.VEHICLE), np.int8), xy_m=xy, z_m=np.zeros((n, t)),
                   yaw_rad=yaw, vel_mps=vel, length_m=length, width_m=width, height_m=np.full((n, t), 1.5),
                   valid=valid)
    merged = Tracks(**{name: np.concatenate([getattr(tracks, name), getattr(extra, name)])
                       for name in ("ids", "object_type", "xy_m", "z_m", "yaw_rad", "vel_mps", "length_m",
                                    "width_m", "height_m", "valid")})
    return scenario.replace(tracks=merged)


def first_visible_s(log: Any) -> dict[str, float | None]:
    """Per hidden agent of an ``EpisodeLog`` (by id): [s] the first step time the ego saw it, None if never."""
    out: dict[str, float | None] = {}
    for row in np.flatnonzero(log.agent_hidden):
        seen = np.flatnonzero(log.agent_visible[row])
        out[str(int(log.agent_ids[row]))] = round(float(log.t_s[seen[0]] - log.t_s[0]), 3) if seen.size else None
    return out
