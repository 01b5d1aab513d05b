"""Per-scenario summaries for ``riskmap inspect``."""

from __future__ import annotations

from typing import Any

import numpy as np

from scenarios.model import ObjectType, Scenario

TRACK_TYPE_KEYS = {ObjectType.VEHICLE: "vehicle", ObjectType.PEDESTRIAN: "pedestrian",
                   ObjectType.CYCLIST: "cyclist", ObjectType.OTHER: "other", ObjectType.UNSET: "unset"}


def has_intersection(scenario: Scenario) -> bool:
    """Whether the map branches or merges: a lane with two or more entry or exit lanes.

    In WOMD the lanes inside an intersection fan out from the approach lanes, so this is true of
    every intersection (and of lane splits and merges, which also need a SUMO junction).
    """
    return any(len(lane.entry_lanes) > 1 or len(lane.exit_lanes) > 1
               for lane in scenario.road_map.lanes)


def summarize(scenario: Scenario) -> dict[str, Any]:
    """The facts ``riskmap inspect`` prints for one scenario (JSON-ready)."""
    types = scenario.tracks.object_type
    counts = {key: int(np.count_nonzero(types == int(kind))) for kind, key in TRACK_TYPE_KEYS.items()}
    counts = {key: counts[key] for key in ("vehicle", "pedestrian", "cyclist", "other", "unset")}
    return {
        "scenario_id": scenario.scenario_id,
        "num_steps": scenario.num_steps,
        "num_tracks": scenario.tracks.num_agents,
        "tracks_by_type": counts,
        "map_features_by_type": {kind: len(features)
                                 for kind, features in scenario.road_map.by_kind().items()},
        "sdc_index": scenario.sdc_index,
        "num_signal_lanes": int(scenario.signals.lane_ids.shape[0]),
        "has_intersection": has_intersection(scenario),
    }
