"""Which hidden agents an episode gets: ONE seeded choice that both protocols use.

``choose_hidden_agents(scenario, ego, seed, config, fov, ...)`` draws the episode's generated hidden agents
(initial states in the blind zones of the run's sensor ``fov`` and their futures, from a generator of
``scenarios.generators``) from ``seed``. The open loop replays them as extra agents (``with_hidden_tracks``);
the closed loop inserts them into SUMO where the ego cannot see them. Because both call this one function with
the same (scene, ego, seed, config, fov), an open and a closed episode of one key share their hidden agents.

With ``generator="none"`` no agent is generated: the scene's logged occluded agents (the ego
set-up's ``hidden_indices``) are the hidden agents, and in the log replay the seed then drives
nothing (``seed_drives``).
"""

from __future__ import annotations

import dataclasses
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


@dataclass(frozen=True)
class HiddenChoice:
    """An episode's hidden agents: the generated ones, each one realised future on the episode window
    (``scenarios.hidden.HiddenAgent`` with S = 1, ``HiddenAgent.on_window``), and what drew them."""

    generator: str
    seed: int
    agents: tuple[HiddenAgent, ...] = field(default_factory=tuple)


def seed_drives(config: HiddenAgentConfig) -> tuple[str, ...]:
    """What an episode seed drives through the hidden-agent choice (empty: nothing)."""
    return (f"hidden-agent samples ({config.generator})",) if config.generates else ()


def choose_hidden_agents(scenario: Scenario, ego: EgoSetup, seed: int, config: HiddenAgentConfig, fov: FovConfig,
                         first_step: int, num_steps: int) -> HiddenChoice:
    """The episode's generated hidden agents, drawn from ``seed`` (the same in every protocol).

    Args:
        scenario: the scene.
        ego: its ego set-up (the agents are hidden from this ego).
        seed: the episode seed; the draw is ``np.random.default_rng([seed, crc32(scene id)])``.
        config: the hidden agents (``RunConfig.hidden``); a ``horizon_s`` of None is the window's span.
        fov: the ego's sensor (``RunConfig.fov``): the agents start hidden from it.
        first_step: scene step the episode window starts at.
        num_steps: T, steps of the window.
    """
    if not config.generates:
        return HiddenChoice(config.generator, int(seed))
    from scenarios.generators import make_hidden_generator
    from scenarios.hidden import sample_initial_states

    # 1. Initial states in the ego's blind zones at the window's first step (its logged pose and path).
    rng = np.random.default_rng([int(seed), zlib.crc32(scenario.scenario_id.encode()), 7])
    window_s = (num_steps - 1) * scenario.dt_s
    if config.horizon_s is None:
        config = dataclasses.replace(config, horizon_s=window_s)
    states = sample_initial_states(scenario, ego.ego_index, first_step, config, rng, fov=fov)
    # 2. Their futures from the generator over the window; one future per agent, drawn by the futures' weights.
    generator = make_hidden_generator(config.generator, fov, config.checkpoint, horizon_s=window_s)
    agents = []
    for k, hidden in enumerate(generator.generate(scenario, ego.ego_index, states, config.futures, rng)):
        s = int(rng.choice(hidden.num_samples, p=hidden.weights)) if hidden.num_samples > 1 else 0
        realised = hidden.on_window(s, first_step, num_steps, scenario.dt_s, HIDDEN_ID_BASE + k)
        if realised is not None:
            agents.append(realised)
    return HiddenChoice(config.generator, int(seed), tuple(agents))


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
