"""Hidden agents for whole scenes: seeded per scene, and written back into the scene as flagged tracks.

``generate_hidden`` runs one generator on one scene from its ego's point of view (the ego the scene
stored, else ``choose_ego``): initial states from ``sample_initial_states`` at ``step``, then the
generator. Its random generator is seeded from ``(seed, scenario id)``, so a scene's agents do not depend
on which other scenes are processed or in what order.

``with_hidden_tracks`` adds every future of every generated agent as one track (``ObjectType.VEHICLE``,
valid over the future's steps inside the scene) and flags it in the scene's metadata, which travels in
the ``RiskmapExtension`` field of the WOMD record (``scenarios.womd``): readers that do not know the flag
see ordinary tracks. ``metadata["hidden_agents"]``::

    {"generator": "rule", "seed": 0, "step": 0, "ego_id": 12,
     "tracks": [{"track_id": 1001, "agent_id": 1001, "sample_index": 0, "weight": 1.0,
                 "first_visible_step": 37, "generated": true, "initial": {...} | null}, ...]}

For ``log`` no track is added: the logged hidden agents are flagged in place (``generated: false``).
"""

from __future__ import annotations

import json
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from scenarios.generators import Generator
from scenarios.hidden import HiddenAgent, HiddenAgentConfig, InitialState, sample_initial_states
from scenarios.model import ObjectType, Scenario, Tracks
from scenarios.selection import choose_ego, stored_choice

METADATA_KEY = "hidden_agents"


def scene_rng(seed: int, scenario_id: str) -> np.random.Generator:
    """The random generator of one scene: seeded by ``seed`` and the scenario id (CRC-32)."""
    return np.random.default_rng([int(seed), zlib.crc32(scenario_id.encode("utf-8"))])


def pick_ego(scenario: Scenario) -> int | None:
    """The scene's stored ego, else the vehicle ``choose_ego`` picks (an occluded interaction not required)."""
    choice = stored_choice(scenario) or choose_ego(scenario, require_occlusion=False)
    return None if choice is None else choice.ego_index


@dataclass(frozen=True, eq=False)
class SceneHidden:
    """One scene's hidden agents from one generator.

    Attributes:
        ego_index: the ego's track index.
        step: the step the agents start at.
        initial_states: the sampled initial states (also for ``log``, which ignores them).
        agents: the generator's agents.
    """

    ego_index: int
    step: int
    initial_states: tuple[InitialState, ...]
    agents: tuple[HiddenAgent, ...]


def generate_hidden(scenario: Scenario, generator: Generator, num_samples: int, seed: int,
                    config: HiddenAgentConfig | None = None, step: int = 0,
                    ego_index: int | None = None) -> SceneHidden | None:
    """Initial states and the generator's hidden agents of one scene; None where the scene has no ego.

    The initial states are drawn first from the scene's random generator, then the generator draws from
    the same one: every generator given the same seed sees the same initial states.
    """
    config = config or HiddenAgentConfig()
    ego = pick_ego(scenario) if ego_index is None else ego_index
    if ego is None:
        return None
    rng = scene_rng(seed, scenario.scenario_id)
    states = sample_initial_states(scenario, ego, step, config, rng)
    agents = generator.generate(scenario, ego, states, num_samples, rng)
    return SceneHidden(ego_index=ego, step=step, initial_states=states, agents=agents)


def _initial_dict(state: InitialState | None) -> dict[str, Any] | None:
    if state is None:
        return None
    return {"lane_id": state.lane_id, "lane_s_m": state.lane_s_m, "xy_m": state.xy_m.tolist(),
            "yaw_rad": state.yaw_rad, "speed_mps": state.speed_mps, "step": state.step,
            "segment": [state.segment.start_s_m, state.segment.end_s_m], "reason": state.reason}


def with_hidden_tracks(scenario: Scenario, hidden: SceneHidden, generator_name: str, seed: int) -> Scenario:
    """The scene with the hidden agents' futures as flagged tracks (module docstring)."""
    tracks = scenario.tracks
    if METADATA_KEY in scenario.metadata:
        raise ValueError(f"scenario {scenario.scenario_id!r} holds generated hidden agents already")
    t = tracks.num_steps
    flags: list[dict[str, Any]] = []
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ("xy", "yaw", "vel", "valid", "length", "width")}
    ids: list[int] = []
    next_id = int(tracks.ids.max(initial=0)) + 1
    logged = {int(i) for i in tracks.ids}
    for agent in hidden.agents:
        if agent.source == "log" and agent.agent_id in logged:
            flags.append({"track_id": agent.agent_id, "agent_id": agent.agent_id, "sample_index": 0, "weight": 1.0,
                          "first_visible_step": int(agent.first_visible_step[0]), "generated": False,
                          "initial": None})
            continue
        steps = agent.start_step + np.arange(agent.num_steps)
        inside = steps < t
        for s in range(agent.num_samples):
            valid = np.zeros(t, bool)
            valid[steps[inside]] = agent.valid[s, inside]
            xy = np.zeros((t, 2))
            yaw = np.zeros(t)
            vel = np.zeros((t, 2))
            xy[steps[inside]] = agent.xy_m[s, inside]
            yaw[steps[inside]] = agent.yaw_rad[s, inside]
            vel[steps[inside]] = agent.vel_mps[s, inside]
            rows["xy"].append(np.where(valid[:, None], xy, 0.0))
            rows["yaw"].append(np.where(valid, yaw, 0.0))
            rows["vel"].append(np.where(valid[:, None], vel, 0.0))
            rows["valid"].append(valid)
            rows["length"].append(np.where(valid, agent.length_m, 0.0))
            rows["width"].append(np.where(valid, agent.width_m, 0.0))
            ids.append(next_id)
            flags.append({"track_id": next_id, "agent_id": agent.agent_id, "sample_index": s,
                          "weight": float(agent.weights[s]), "first_visible_step": int(agent.first_visible_step[s]),
                          "generated": True, "initial": _initial_dict(agent.initial)})
            next_id += 1
    if ids:
        n = len(ids)
        tracks = Tracks(
            ids=np.concatenate([tracks.ids, ids]),
            object_type=np.concatenate([tracks.object_type, np.full(n, int(ObjectType.VEHICLE))]),
            xy_m=np.concatenate([tracks.xy_m, np.stack(rows["xy"])]),
            z_m=np.concatenate([tracks.z_m, np.zeros((n, t))]),
            yaw_rad=np.concatenate([tracks.yaw_rad, np.stack(rows["yaw"])]),
            vel_mps=np.concatenate([tracks.vel_mps, np.stack(rows["vel"])]),
            length_m=np.concatenate([tracks.length_m, np.stack(rows["length"])]),
            width_m=np.concatenate([tracks.width_m, np.stack(rows["width"])]),
            height_m=np.concatenate([tracks.height_m, np.where(np.stack(rows["valid"]), 1.5, 0.0)]),
            valid=np.concatenate([tracks.valid, np.stack(rows["valid"])]))
    metadata = scenario.metadata
    metadata[METADATA_KEY] = {"generator": generator_name, "seed": int(seed), "step": int(hidden.step),
                              "ego_id": int(scenario.tracks.ids[hidden.ego_index]), "tracks": flags}
    return scenario.replace(tracks=tracks, metadata_json=json.dumps(metadata, sort_keys=True))


def generated_track_flags(scenario: Scenario) -> list[dict[str, Any]]:
    """The flags ``with_hidden_tracks`` wrote (empty for a scene without generated agents)."""
    return list(scenario.metadata.get(METADATA_KEY, {}).get("tracks", []))


def without_generated_tracks(scenario: Scenario) -> Scenario:
    """The scene as it was before ``with_hidden_tracks`` (added tracks and the flag removed)."""
    flags = generated_track_flags(scenario)
    if not flags and METADATA_KEY not in scenario.metadata:
        return scenario
    added = {int(f["track_id"]) for f in flags if f.get("generated")}
    keep = ~np.isin(scenario.tracks.ids, list(added))
    tracks = scenario.tracks
    kept = Tracks(**{name: getattr(tracks, name)[keep] for name in (
        "ids", "object_type", "xy_m", "z_m", "yaw_rad", "vel_mps", "length_m", "width_m", "height_m", "valid")})
    metadata = scenario.metadata
    metadata.pop(METADATA_KEY, None)
    return scenario.replace(tracks=kept, metadata_json=json.dumps(metadata, sort_keys=True) if metadata else "")
