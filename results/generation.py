"""Table II: how plausible and how adversarial the hidden agents of a generator are.

The paper names Table II's columns (TTC, OnRoad, OffRoad distance, interacting agents) but defines none.
Defined here, over a window of T steps (8 s) from the step the hidden agents start at, with the ego on
its logged trajectory; an agent's S futures count with their weights:

* ``ttc_s`` [s] (lower = more adversarial): per future, the minimum over the window's steps of the
  ego-agent time to collision (``results.metrics.ttc_oriented_boxes``: oriented boxes, both keeping their
  velocity vectors of that step), capped at ``ttc_cap_s`` (100 s, ``DEFAULT_TTC_CAP_S``; a future that is
  never on a collision course counts as the cap); per agent the weighted mean over its futures; the
  column is the mean over every hidden agent of every scene.
* ``onroad_rate_pct`` [%]: the share of the hidden agents' future points (box centres, valid steps,
  weighted by their future's weight) inside the drivable area (``scenarios.drivable``: signed distance
  <= 0), pooled over agents and scenes.
* ``offroad_dist_m`` [m]: the mean signed distance of the off-road points among them (0 where none);
  ``offroad_dist_all_m`` is the mean over all points with on-road points as 0.
* ``interacting_agents``: per scene, the agents (logged agents but the ego, plus the generated ones
  for ``rule`` and ``diffusion``) with a future point within ``conflict_distance_m`` (3 m) of a logged
  ego position of the window at most ``max_time_gap_s`` (4 s) apart in time
  (``scenarios.selection.SelectionConfig``'s thresholds); the column is the mean over scenes. For
  ``log`` the logged hidden agents are among the logged agents already.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from results.metrics import CRITICAL_TTC_S, DEFAULT_TTC_CAP_S, ttc_oriented_boxes
from scenarios.drivable import DrivableArea
from scenarios.hidden import HiddenAgent
from scenarios.model import Scenario

PAPER_TABLE_TWO = {
    "log": {"ttc_s": 70.36, "onroad_rate_pct": 100.00, "offroad_dist_m": 0.00, "interacting_agents": 24.99},
    "rule": {"ttc_s": 41.68, "onroad_rate_pct": 81.38, "offroad_dist_m": 10.74, "interacting_agents": 37.42},
    "diffusion": {"ttc_s": 24.52, "onroad_rate_pct": 92.44, "offroad_dist_m": 4.66, "interacting_agents": 37.42},
}
"""The paper's Table II (WOMD, 100 validation scenes): Log-Replay, Rule-based, Ours."""

ROW_NAMES = {"log": "Log-Replay", "rule": "Rule-based", "diffusion": "Ours (diffusion)"}
COLUMNS = ("ttc_s", "onroad_rate_pct", "offroad_dist_m", "interacting_agents")

DEFINITIONS = (
    "TTC (s): per hidden-agent future, the minimum over the 8 s window of the ego-agent time to collision "
    "(oriented boxes, constant velocity from each step), capped at {cap:g} s (never on a collision course = "
    "the cap); weighted mean over the agent's futures; mean over all hidden agents. Lower = more adversarial.",
    "OnRoad (%): share of hidden-agent future points (box centres, weighted by the future's weight) whose "
    "signed distance to the drivable area is <= 0 (drivable area: lane centre lines +/- 1.85 m plus a 2.5 m "
    "shoulder, cut by road edges; 0.5 m raster).",
    "OffRoad dist (m): mean signed distance of the off-road points among them (0 where none).",
    "Int. agents: per scene, agents (logged but the ego, plus generated ones) with a future point within "
    "3 m of the ego's logged position at most 4 s apart in time, within the window; mean over scenes.",
)


@dataclass(frozen=True)
class GenerationStatsConfig:
    """Thresholds of the Table II columns (module docstring).

    Attributes:
        ttc_cap_s: [s] cap of each future's minimum TTC.
        conflict_distance_m: [m] an agent point this close to an ego position interacts.
        max_time_gap_s: [s] ... when at most this far apart in time.
    """

    ttc_cap_s: float = DEFAULT_TTC_CAP_S
    conflict_distance_m: float = 3.0
    max_time_gap_s: float = 4.0


@dataclass
class GenerationStats:
    """Running sums of one generator's Table II columns over scenes (``add_scene``, then ``summary``)."""

    config: GenerationStatsConfig = field(default_factory=GenerationStatsConfig)
    scenes: int = 0
    hidden_agents: int = 0
    ttc_sum_s: float = 0.0
    point_weight: float = 0.0
    onroad_weight: float = 0.0
    offroad_weight: float = 0.0
    offroad_sum_m: float = 0.0
    interacting_sum: int = 0
    critical_weight: float = 0.0

    def add_scene(self, scenario: Scenario, ego_index: int, agents: Sequence[HiddenAgent], drivable: DrivableArea,
                  add_to_logged: bool) -> None:
        """Accumulate one scene: ``agents`` are its hidden agents; ``add_to_logged`` counts them as extra agents."""
        self.scenes += 1
        tracks = scenario.tracks
        for agent in agents:
            self.hidden_agents += 1
            per_future = agent_future_min_ttc_s(scenario, ego_index, agent, self.config.ttc_cap_s)  # (S,)
            self.ttc_sum_s += float(np.sum(agent.weights * per_future))
            self.critical_weight += float(np.sum(agent.weights * (per_future < CRITICAL_TTC_S)))
            sd = drivable.signed_distance_m(agent.xy_m)  # (S, T)
            point_w = np.where(agent.valid, agent.weights[:, None], 0.0) / np.maximum(agent.valid.sum(axis=1),
                                                                                     1)[:, None]  # (S, T)
            self.point_weight += float(point_w.sum())
            self.onroad_weight += float(point_w[sd <= 0].sum())
            off = sd > 0
            self.offroad_weight += float(point_w[off].sum())
            self.offroad_sum_m += float((point_w * np.where(off, sd, 0.0)).sum())
        start = agents[0].start_step if agents else 0
        steps = 81 if not agents else agents[0].num_steps
        window = np.arange(start, min(start + steps, tracks.num_steps))
        ego_xy = tracks.xy_m[ego_index, window][tracks.valid[ego_index, window]]  # (E, 2)
        ego_t = window[tracks.valid[ego_index, window]] * scenario.dt_s  # (E,)
        count = 0
        for a in range(tracks.num_agents):
            if a == ego_index:
                continue
            valid = tracks.valid[a, window]
            count += _interacts(tracks.xy_m[a, window][valid], window[valid] * scenario.dt_s, ego_xy, ego_t,
                                self.config)
        if add_to_logged:
            for agent in agents:
                steps_of = agent.start_step + np.arange(agent.num_steps)
                hit = any(_interacts(agent.xy_m[s][agent.valid[s]], steps_of[agent.valid[s]] * scenario.dt_s,
                                     ego_xy, ego_t, self.config)
                          for s in range(agent.num_samples) if agent.weights[s] > 0)
                count += int(hit)
        self.interacting_sum += count

    def summary(self) -> dict[str, float | int]:
        """The Table II columns (NaN where no agent) plus counts."""
        nan = float("nan")
        return {
            "ttc_s": self.ttc_sum_s / self.hidden_agents if self.hidden_agents else nan,
            "onroad_rate_pct": 100.0 * self.onroad_weight / self.point_weight if self.point_weight else nan,
            "offroad_dist_m": self.offroad_sum_m / self.offroad_weight if self.offroad_weight else 0.0,
            "offroad_dist_all_m": self.offroad_sum_m / self.point_weight if self.point_weight else nan,
            "interacting_agents": self.interacting_sum / self.scenes if self.scenes else nan,
            # share of hidden agents (weighted over their futures) that come within TTC 3 s of the ego
            "ttc_under_3s_pct": 100.0 * self.critical_weight / self.hidden_agents if self.hidden_agents else nan,
            "hidden_agents": self.hidden_agents,
            "scenes": self.scenes,
            "ttc_cap_s": self.config.ttc_cap_s,
        }


def _interacts(xy: np.ndarray, t: np.ndarray, ego_xy: np.ndarray, ego_t: np.ndarray,
               config: GenerationStatsConfig) -> bool:
    if xy.shape[0] == 0 or ego_xy.shape[0] == 0:
        return False
    distance = np.linalg.norm(xy[:, None, :] - ego_xy[None, :, :], axis=-1)  # (n, E)
    close = np.abs(t[:, None] - ego_t[None, :]) <= config.max_time_gap_s + 1e-9
    return bool(np.any((distance <= config.conflict_distance_m) & close))


def agent_min_ttc_s(scenario: Scenario, ego_index: int, agent: HiddenAgent,
                    ttc_cap_s: float = DEFAULT_TTC_CAP_S) -> float:
    """[s] the weighted mean over an agent's futures of the capped minimum ego-agent TTC (module docstring)."""
    return float(np.sum(agent.weights * agent_future_min_ttc_s(scenario, ego_index, agent, ttc_cap_s)))


def agent_future_min_ttc_s(scenario: Scenario, ego_index: int, agent: HiddenAgent,
                           ttc_cap_s: float = DEFAULT_TTC_CAP_S) -> np.ndarray:
    """(S,) [s] each future's capped minimum ego-agent TTC."""
    tracks = scenario.tracks
    steps = agent.start_step + np.arange(agent.num_steps)  # (T,)
    inside = steps < tracks.num_steps
    take = np.minimum(steps, tracks.num_steps - 1)
    ego_valid = tracks.valid[ego_index, take] & inside  # (T,)
    ego_xy, ego_vel, ego_yaw = tracks.xy_m[ego_index, take], tracks.vel_mps[ego_index, take], tracks.yaw_rad[
        ego_index, take]
    ego_size = tracks.box_size_m(int(agent.start_step))[ego_index]  # (2,)
    ttc, _ = ttc_oriented_boxes(agent.xy_m - ego_xy[None], agent.vel_mps - ego_vel[None], ego_yaw[None],
                                agent.yaw_rad, ego_size, np.array([agent.length_m, agent.width_m]))  # (S, T)
    ttc = np.where(agent.valid & ego_valid[None], ttc, np.inf)
    return np.minimum(ttc.min(axis=1), ttc_cap_s)  # (S,)


def format_table_two(rows: dict[str, dict[str, float | int]], ttc_cap_s: float = DEFAULT_TTC_CAP_S) -> str:
    """Table II text: each generator's row beside the paper's, then the definitions."""
    header = f"{'generator':<18}{'':>8}{'TTC (s)':>10}{'OnRoad (%)':>12}{'OffRoad (m)':>13}{'Int. agents':>13}"
    lines = ["Table II: hidden-agent generation (ours on these scenes / the paper's on WOMD)", header,
             "-" * len(header)]
    for name, row in rows.items():
        paper = PAPER_TABLE_TWO.get(name, {})
        label = ROW_NAMES.get(name, name)
        if "error" in row:
            lines.append(f"{label:<18}{'ours':>8}  not available: {row['error']}")
        else:
            lines.append(f"{label:<18}{'ours':>8}" + "".join(
                f"{_fmt(row.get(c)):>{w}}" for c, w in zip(COLUMNS, (10, 12, 13, 13), strict=True))
                + f"   ({row.get('hidden_agents', 0)} agents, {row.get('scenes', 0)} scenes)")
        if paper:
            lines.append(f"{'':<18}{'paper':>8}" + "".join(
                f"{_fmt(paper[c]):>{w}}" for c, w in zip(COLUMNS, (10, 12, 13, 13), strict=True)))
    lines.append("")
    lines += ["Definitions (the paper gives none):"] + ["  " + d.format(cap=ttc_cap_s) for d in DEFINITIONS]
    return "\n".join(lines)


def _fmt(value: object) -> str:
    if value is None or (isinstance(value, float) and value != value):
        return "n/a"
    return f"{float(value):.2f}"
