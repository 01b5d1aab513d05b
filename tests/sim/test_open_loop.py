"""The open-loop protocol with NOAP on tiny hand-built scenes, and on the real WOMD record."""

from __future__ import annotations

import numpy as np
import pytest

from results.metrics import compute_metrics
from scenarios.model import Lane, Occluder, RoadMap, Scenario, Tracks, TrafficSignals
from sim.config import OpenLoopConfig, RunConfig
from sim.engine.runner import run_episode
from sim.planning.methods import make_planner
from sim.protocols.open_loop import run_open_loop

STEPS = 91
DT = 0.1


def _track(x0: float, y0: float, vx: float, vy: float, steps: int = STEPS) -> dict:
    t = np.arange(steps) * DT
    xy = np.column_stack([x0 + vx * t, y0 + vy * t])
    return {"xy": xy, "yaw": np.full(steps, np.arctan2(vy, vx) if (vx or vy) else 0.0),
            "vel": np.tile([vx, vy], (steps, 1))}


def _scene(agents: list[dict], occluders: tuple[Occluder, ...] = (), scenario_id: str = "hand") -> Scenario:
    n = len(agents)
    lane = np.column_stack([np.arange(0.0, 200.5, 0.5), np.zeros(401), np.zeros(401)])
    tracks = Tracks(ids=np.arange(n), object_type=np.ones(n, np.int8),
                    xy_m=np.stack([a["xy"] for a in agents]), z_m=np.zeros((n, STEPS)),
                    yaw_rad=np.stack([a["yaw"] for a in agents]), vel_mps=np.stack([a["vel"] for a in agents]),
                    length_m=np.full((n, STEPS), 4.5), width_m=np.full((n, STEPS), 2.0),
                    height_m=np.full((n, STEPS), 1.6), valid=np.ones((n, STEPS), bool))
    return Scenario(scenario_id=scenario_id, timestamps_s=np.arange(STEPS) * DT, current_index=10, tracks=tracks,
                    sdc_index=0, road_map=RoadMap(lanes=(Lane(1, lane, speed_limit_mph=25.0),), occluders=occluders),
                    signals=TrafficSignals.empty(STEPS))


def test_noap_stops_behind_a_stopped_vehicle() -> None:
    ego = _track(0.0, 0.0, 10.0, 0.0)
    stopped = _track(45.0, 0.0, 0.0, 0.0)
    log, setup = run_open_loop(_scene([ego, stopped]), make_planner("noap"), ego_index=0)
    assert setup.ego_index == 0
    metrics = compute_metrics(log)
    assert metrics["collision"] == 0
    assert metrics["min_distance_m"] > 0.5
    assert np.linalg.norm(log.ego_vel_mps[-1]) < 0.5  # came to a stop
    assert log.ego_s_m[-1] < 45.0 - 4.5


def test_noap_drives_on_a_free_road_towards_the_speed_limit() -> None:
    ego = _track(0.0, 0.0, 8.0, 0.0)  # logged path 72 m, extended by 30 m
    log, _ = run_open_loop(_scene([ego]), make_planner("noap"), ego_index=0)
    speed = np.linalg.norm(log.ego_vel_mps, axis=1)
    assert speed.max() > 10.5  # 25 mph = 11.2 m/s desired
    assert log.ego_s_m[-1] <= 102.0 + 1e-6  # never past the end of its path
    assert np.all(np.diff(speed) <= 2.5 * DT + 1e-6)  # acceleration bound
    assert log.planner_ok[:-1].all()


def test_perception_comes_from_the_replanned_pose() -> None:
    """A crossing car hidden behind a building is seen only once the ego's own position opens the view."""
    ego = _track(0.0, 0.0, 8.0, 0.0)
    crossing = _track(40.0, -30.0, 0.0, 6.0)  # northbound, crosses the ego's lane at x = 40
    building = Occluder(9, np.array([[20.0, -40.0], [36.0, -40.0], [36.0, -4.0], [20.0, -4.0]]))
    log, _ = run_open_loop(_scene([ego, crossing], (building,)), make_planner("noap"), ego_index=0)
    seen = log.agent_visible[0]
    assert not seen[0] and seen.any()
    first = int(np.argmax(seen))
    # The line of sight from the ego to the car clears the building's corner only near it.
    assert log.ego_xy_m[first, 0] > 5.0


def test_episode_errors_become_rows() -> None:
    scene = _scene([_track(0.0, 0.0, 0.0, 0.0)])  # the only vehicle never moves: no ego
    row, steps = run_episode(scene, "noap", 0, RunConfig())
    assert row["status"] == "failed" and steps is None
    assert "no vehicle moves far enough" in row["error"] and "Traceback" in row["traceback"]


def test_same_config_and_seed_give_the_same_numbers() -> None:
    scene = _scene([_track(0.0, 0.0, 10.0, 0.0), _track(60.0, 0.0, 2.0, 0.0)])
    config = RunConfig(open_loop=OpenLoopConfig(plan_steps=30))
    first, _ = run_episode(scene, "noap", 0, config)
    second, _ = run_episode(scene, "noap", 0, config)
    keys = [k for k in first if k not in ("wall_time_s", "solve_time_median_ms")]
    assert {k: first[k] for k in keys} == {k: second[k] for k in keys}


@pytest.mark.shared
def test_real_record_open_loop_episode(womd_scenario) -> None:
    row, steps = run_episode(womd_scenario, "noap", 0, RunConfig(open_loop=OpenLoopConfig(plan_steps=40)))
    assert row["status"] == "ok", row["error"]
    assert row["collision"] == 0 and row["num_steps"] == 41
    assert row["ttc_min_s"] > 0 and row["progress_m"] > 20.0
    assert len(steps["t_s"]) == 41


def test_an_episodes_hidden_agents_start_hidden_from_the_runs_own_sensor() -> None:
    """``choose_hidden_agents`` hides the agents from ``RunConfig.fov``, not from a default sensor: from an 80 m
    sensor every agent is out of sight at the step it enters, and some stand beyond the default 50 m, where no blind
    zone of the default sensor lies (out of range is not occluded)."""
    from scenarios.visibility import POINT_VISIBLE, FovConfig, agent_boxes, box_sample_points, point_visibility
    from sim.config import run_hidden
    from sim.protocols.episode import setup_ego
    from sim.protocols.hidden_agents import choose_hidden_agents
    from tests.scenarios.crossroads import crossroads_scenario

    scene = crossroads_scenario(with_hidden_car=False)
    ego = setup_ego(scene, OpenLoopConfig())
    farthest = {}
    for fov in (FovConfig(), FovConfig(range_m=80.0)):
        choice = choose_hidden_agents(scene, ego, 3, run_hidden(generator="rule", num_agents=6), fov, 0, 81)
        assert choice.agents
        for agent in choice.agents:  # each hidden at the step it enters (the first step, or a later fill step)
            k = agent.first_valid_index
            origin, heading = scene.tracks.xy_m[ego.ego_index, k], float(scene.tracks.yaw_rad[ego.ego_index, k])
            blockers = np.delete(agent_boxes(scene, k), ego.ego_index, axis=0)
            box = np.array([[*agent.xy_m[0, k], agent.yaw_rad[0, k], agent.length_m, agent.width_m]])
            codes = point_visibility(origin, heading, box_sample_points(box).reshape(-1, 2), blockers,
                                     scene.road_map.occluders, fov)
            assert not np.any(codes == POINT_VISIBLE)
        origin = scene.tracks.xy_m[ego.ego_index, 0]
        farthest[fov.range_m] = max(float(np.hypot(*(agent.xy_m[0, 0] - origin))) for agent in choice.agents
                                    if agent.first_valid_index == 0)
    assert farthest[50.0] <= 50.0 < farthest[80.0]
