"""Ground-truth risk labels of a logged scene: the unified risk field of what really happened."""

from __future__ import annotations

import numpy as np

from risk.field import GridSpec, RiskField, RiskFieldConfig, unified_risk_field
from scenarios.model import Scenario


def scene_risk_field(scenario: Scenario, ego_index: int, steps: slice | None = None,
                     config: RiskFieldConfig | None = None, margin_m: float = 20.0,
                     resolution_m: float = 0.5, per_time: bool = False) -> RiskField:
    """The unified risk field of the logged scene, from the ego's point of view.

    Every other agent contributes its logged trajectory as a single mode; the ego's logged path is the
    "planned path" of the collision term (paper, Occlusion Risk Modeling). The grid covers the ego's
    path and every agent point within ``margin_m`` of it, at ``resolution_m`` (paper: 0.5 m).
    """
    tracks = scenario.tracks
    steps = steps if steps is not None else slice(0, scenario.num_steps)
    others = np.array([a for a in range(tracks.num_agents) if a != ego_index], np.int64)
    xy = tracks.xy_m[others, steps][:, None]  # (A, 1, K, 2)
    valid = tracks.valid[others, steps][:, None]  # (A, 1, K)
    ego_xy = tracks.xy_m[ego_index, steps]  # (K, 2)
    ego_valid = tracks.valid[ego_index, steps]
    if not ego_valid.any():
        raise ValueError(f"scenario {scenario.scenario_id!r}: ego track {int(tracks.ids[ego_index])} "
                         "has no valid step in the window")
    # Where the ego is not logged, its last known position stands in; no collision event forms there.
    index = np.maximum.accumulate(np.where(ego_valid, np.arange(len(ego_valid)), 0))
    ego_xy = ego_xy[index]
    grid = GridSpec.around(ego_xy[ego_valid], margin_m=margin_m + 30.0, resolution_m=resolution_m)
    times = scenario.timestamps_s[steps]
    times = times[0] + scenario.dt_s * np.arange(len(times))  # uniform clock (real logs jitter by ~50 us)
    return unified_risk_field(xy, valid, times, ego_xy, grid, config, per_time=per_time, ego_valid=ego_valid)
