"""WC-phantom on tiny hand-built junctions (hidden, visible, none) against NOAP, and on the real WOMD record."""

from __future__ import annotations

import math

import numpy as np
import pytest

from scenarios.model import Lane, Occluder, RoadMap, Scenario, TrafficSignals
from sim.config import RunConfig
from sim.engine.runner import run_episode
from sim.planning.methods import PLANNERS, PlannerInput, make_planner
from sim.planning.methods.wc_phantom import Phantom, WcPhantomConfig, WcPhantomPlanner, earliest_arrival_s
from sim.protocols.open_loop import run_open_loop
from tests.sim.test_open_loop import STEPS, _scene, _track

# A building on the ego's right before the junction at x = 40 (the crossing lane runs north there).
BUILDING = Occluder(9, np.array([[20.0, -40.0], [36.0, -40.0], [36.0, -4.0], [20.0, -4.0]]))


def _junction(occluders: tuple[Occluder, ...]) -> Scenario:
    """The ego drives east at 8 m/s along y = 0; an empty northbound lane crosses at x = 40."""
    base = _scene([_track(0.0, 0.0, 8.0, 0.0)], occluders, scenario_id="junction")
    y = np.arange(-60.0, 60.5, 0.5)
    crossing = Lane(2, np.column_stack([np.full(y.shape, 40.0), y, np.zeros(y.shape)]), speed_limit_mph=25.0)
    road_map = RoadMap(lanes=(*base.road_map.lanes, crossing), occluders=occluders)
    return Scenario(scenario_id=base.scenario_id, timestamps_s=base.timestamps_s, current_index=base.current_index,
                    tracks=base.tracks, sdc_index=0, road_map=road_map, signals=TrafficSignals.empty(STEPS))


def _speeds(scene: Scenario, method: str) -> tuple[np.ndarray, np.ndarray, WcPhantomPlanner | None]:
    planner = make_planner(method)
    log, _ = run_open_loop(scene, planner, ego_index=0)
    assert log.planner_ok[:-1].all()  # never an infeasible or failed plan
    return np.linalg.norm(log.ego_vel_mps, axis=1), log.ego_s_m, planner if method == "wc-phantom" else None


def test_registry_knows_wc_phantom() -> None:
    assert PLANNERS["wc-phantom"] is WcPhantomPlanner
    assert isinstance(make_planner("WC-Phantom"), WcPhantomPlanner)


def test_earliest_arrival_accelerates_up_to_the_top_speed() -> None:
    # 2 m/s^2 from 10 to 14 m/s takes 2 s and 24 m; the remaining 76 m at 14 m/s take 76 / 14 s.
    np.testing.assert_allclose(earliest_arrival_s(100.0, 10.0, 2.0, 14.0), 2.0 + 76.0 / 14.0)
    np.testing.assert_allclose(earliest_arrival_s(21.0, 10.0, 2.0, 14.0), (math.sqrt(184.0) - 10.0) / 2.0)
    np.testing.assert_allclose(earliest_arrival_s(30.0, 15.0, 2.0, 14.0), 2.0)  # already above the top speed
    assert earliest_arrival_s(0.0, 0.0, 0.0, 14.0) == 0.0
    assert earliest_arrival_s(5.0, 0.0, 0.0, 14.0) == math.inf


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="brake_mps2"):
        WcPhantomConfig(brake_mps2=3.0)
    with pytest.raises(ValueError, match="conflict_distance_m"):
        WcPhantomConfig(conflict_distance_m=float("nan"))
    with pytest.raises(ValueError, match="min_conflict_angle_rad"):
        WcPhantomConfig(min_conflict_angle_rad=2.0)


def test_hidden_crossing_lane_slows_the_ego_before_the_junction() -> None:
    scene = _junction((BUILDING,))
    noap, noap_s, _ = _speeds(scene, "noap")
    srqp, srqp_s, planner = _speeds(scene, "wc-phantom")
    # NOAP sees nothing to yield to and drives through; WC-phantom keeps able to stop before the crossing lane.
    assert noap_s[-1] > 60.0
    stop_s = 40.0 - 2.5 - 4.5 / 2
    assert srqp_s.max() <= stop_s + 0.05
    assert np.all(srqp <= noap + 0.05)  # a stop line reshapes the first steps slightly
    assert srqp.mean() < noap.mean() - 2.0
    # From 10 m before the line the ego is at most as fast as it could stop from at 3 m/s^2.
    near = srqp_s > stop_s - 10.0
    assert near.any()
    assert np.all(srqp[near] <= np.sqrt(2 * 3.0 * np.maximum(stop_s - srqp_s[near], 0.0)) + 0.6)
    assert planner is not None and planner.last_phantoms and planner.last_phantoms[0].lane_id == 2


def test_visible_empty_crossing_lane_adds_no_constraint() -> None:
    scene = _junction(())
    noap, _, _ = _speeds(scene, "noap")
    srqp, _, planner = _speeds(scene, "wc-phantom")
    np.testing.assert_allclose(srqp, noap, atol=1e-3)
    assert planner is not None and planner._conflicts and planner._conflicts[0].lane_id == 2  # found, not hidden


def test_free_road_behaves_like_noap() -> None:
    scene = _scene([_track(0.0, 0.0, 8.0, 0.0)], (BUILDING,))  # occluded space but no conflicting lane
    noap, _, _ = _speeds(scene, "noap")
    srqp, _, planner = _speeds(scene, "wc-phantom")
    np.testing.assert_allclose(srqp, noap, atol=1e-3)
    assert planner is not None and not planner._conflicts


def test_a_committed_ego_is_not_given_an_infeasible_stop_line() -> None:
    """Seen only 8 m ahead, the phantom appears when the ego can no longer stop at a_min: it proceeds."""

    class Recording(WcPhantomPlanner):
        def phantoms(self, planner_input: PlannerInput) -> list[Phantom]:
            found = super().phantoms(planner_input)
            seen.extend(found)
            return found

    seen: list[Phantom] = []
    log, _ = run_open_loop(_junction((BUILDING,)), Recording(config=WcPhantomConfig(lookahead_m=8.0)), ego_index=0)
    assert log.planner_ok[:-1].all()
    assert log.ego_s_m[-1] > 60.0  # drove through
    assert seen and not any(p.constrained for p in seen)  # the phantoms were found, and were too late


def test_runs_on_the_womd_record(womd_scenario: Scenario) -> None:
    from sim.config import OpenLoopConfig

    config = RunConfig(methods=("wc-phantom",), open_loop=OpenLoopConfig(plan_steps=40))
    row, steps = run_episode(womd_scenario, "wc-phantom", 0, config)
    assert row["status"] == "ok", row["traceback"]
    assert steps is not None and row["num_steps"] == 41
