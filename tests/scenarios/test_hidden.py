"""Blind-zone initial states, the hidden-agent type, and the log / rule generators."""

from __future__ import annotations

import math

import numpy as np
import pytest

from scenarios.generators import GENERATORS, Generator, make_generator, register_generator
from scenarios.hidden import HiddenAgent, HiddenAgentConfig, sample_initial_states, sample_initial_states_report
from scenarios.selection import stored_choice
from scenarios.visibility import agent_boxes, visibility_from_pose
from tests.scenarios.crossroads import CROSS_LANE, crossroads_scenario


def _hidden_from_ego(scenario, ego_index, states) -> np.ndarray:
    """(N,) bool, each sampled box invisible from the ego's logged pose at its step (others block too)."""
    out = []
    for state in states:
        boxes = agent_boxes(scenario, state.step)
        valid = scenario.tracks.valid[:, state.step]
        all_boxes = np.concatenate([boxes, state.box[None]])
        seen = visibility_from_pose(boxes[ego_index, :2], float(boxes[ego_index, 2]), all_boxes,
                                    np.concatenate([valid, [True]]), scenario.road_map.occluders,
                                    ego_index=ego_index)
        out.append(not seen.visible[-1])
    return np.array(out)


def _box_visible(scenario, step, box) -> bool:
    boxes = agent_boxes(scenario, step)
    seen = visibility_from_pose(boxes[0, :2], float(boxes[0, 2]), np.concatenate([boxes, box[None]]),
                                np.concatenate([scenario.tracks.valid[:, step], [True]]),
                                scenario.road_map.occluders, ego_index=0)
    return bool(seen.visible[-1])


def test_samples_lie_hidden_on_the_crossing_lane_and_reach_the_ego_path() -> None:
    scenario = crossroads_scenario(with_hidden_car=False)
    config = HiddenAgentConfig(num_agents=6)
    states = sample_initial_states(scenario, 0, 10, config, np.random.default_rng(3))
    assert len(states) == 6
    assert _hidden_from_ego(scenario, 0, states).all()
    for state in states:
        assert state.lane_id == CROSS_LANE  # the far lane is hidden too but never meets the ego's path
        assert state.segment.lane_id == CROSS_LANE
        assert state.segment.start_s_m <= state.lane_s_m <= state.segment.end_s_m
        assert state.xy_m[1] < -4.0  # behind the building
        assert math.isclose(state.yaw_rad, math.pi / 2, abs_tol=1e-9)  # the lane's heading
        assert config.speed_range_mps[0] <= state.speed_mps <= config.speed_range_mps[1]
        assert state.distance_to_conflict_m <= state.speed_mps * config.horizon_s
        np.testing.assert_allclose(state.distance_to_conflict_m, -state.xy_m[1] - config.conflict_distance_m,
                                   atol=0.6)  # the first lane point within 2.5 m of y = 0
        assert f"lane {CROSS_LANE}" in state.reason and "hidden" in state.reason
    boxes = np.stack([s.box for s in states])
    gaps = np.abs(boxes[:, None, 1] - boxes[None, :, 1])[~np.eye(6, dtype=bool)]
    assert gaps.min() >= config.length_m - 1e-9  # no two samples overlap (same lane, same heading)


def test_sampling_is_seeded() -> None:
    scenario = crossroads_scenario()
    config = HiddenAgentConfig(num_agents=5)
    a = sample_initial_states(scenario, 0, 0, config, np.random.default_rng(7))
    b = sample_initial_states(scenario, 0, 0, config, np.random.default_rng(7))
    c = sample_initial_states(scenario, 0, 0, config, np.random.default_rng(8))
    assert [s.box.tolist() + [s.speed_mps] for s in a] == [s.box.tolist() + [s.speed_mps] for s in b]
    assert [s.speed_mps for s in a] != [s.speed_mps for s in c]


def test_the_report_says_how_many_were_found_and_why_not_more() -> None:
    scenario = crossroads_scenario(with_hidden_car=False)
    config = HiddenAgentConfig(num_agents=40, max_attempts_per_agent=2)
    plain = sample_initial_states(scenario, 0, 10, config, np.random.default_rng(3))
    states, report = sample_initial_states_report(scenario, 0, 10, config, np.random.default_rng(3))
    assert [s.box.tolist() for s in states] == [s.box.tolist() for s in plain]  # the same draws
    assert report.found == len(states) < 40 and report.draws == 80
    assert report.too_far + report.overlapping + report.visible == report.draws - report.found
    assert report.blind_segments >= report.reachable_segments >= 1
    assert f"{report.found} of 40 found at step 10 in 80 draws" in report.reason(50.0)
    # Boxes to avoid (agents found before) take their room: none lands on them.
    _, avoiding = sample_initial_states_report(scenario, 0, 10, config, np.random.default_rng(3),
                                               avoid_boxes=np.stack([s.box for s in states]))
    assert avoiding.found < report.found
    # A path that never meets a hidden lane: the blind zones are there, none reaches it.
    path = np.column_stack([np.linspace(-20.0, -15.0, 6), np.zeros(6)])
    none, report = sample_initial_states_report(scenario, 0, 10, config, np.random.default_rng(3), ego_path_xy_m=path)
    assert none == () and report.reachable_segments == 0 < report.blind_segments
    assert report.reason(50.0).startswith("no blind zone reaches the ego's path within")


def test_a_replanned_pose_and_a_short_path_are_used() -> None:
    scenario = crossroads_scenario(with_hidden_car=False)
    config = HiddenAgentConfig(num_agents=4)
    # A path that stops 15 m before the crossing lane: nothing can conflict with it.
    path = np.column_stack([np.linspace(-20.0, 0.0, 21), np.zeros(21)])
    assert sample_initial_states(scenario, 0, 0, config, np.random.default_rng(0), ego_path_xy_m=path) == ()
    # From a pose past the building's corner, its shadow no longer covers the crossing lane's south part.
    near = sample_initial_states(scenario, 0, 0, config, np.random.default_rng(0),
                                 ego_xy_m=np.array([19.0, 0.0]), ego_yaw_rad=0.0)
    assert near == ()


def test_config_refuses_bad_values() -> None:
    with pytest.raises(ValueError, match="speed_range_mps"):
        HiddenAgentConfig(speed_range_mps=(5.0, 2.0))
    with pytest.raises(ValueError, match="num_agents"):
        HiddenAgentConfig(num_agents=-1)
    with pytest.raises(ValueError, match="futures"):
        HiddenAgentConfig(futures=0)
    with pytest.raises(ValueError, match="horizon_s"):
        HiddenAgentConfig(horizon_s=0.0)


def test_the_registry_refuses_unknown_and_duplicate_names() -> None:
    with pytest.raises(ValueError, match=r"unknown generator 'nope'; known: diffusion, log, rule"):
        make_generator("nope")

    class Other(Generator):
        def generate(self, scenario, ego_index, initial_states, num_samples, rng):  # type: ignore[no-untyped-def]
            return ()

    with pytest.raises(ValueError, match="registered twice"):
        register_generator("rule", Other)
    assert set(GENERATORS) >= {"log", "rule"}


def test_the_rule_generator_keeps_speed_and_heading() -> None:
    scenario = crossroads_scenario(with_hidden_car=False)
    states = sample_initial_states(scenario, 0, 10, HiddenAgentConfig(num_agents=3), np.random.default_rng(1))
    agents = make_generator("rule").generate(scenario, 0, states, 4, np.random.default_rng(0))
    assert len(agents) == 3
    ids = {a.agent_id for a in agents}
    assert len(ids) == 3 and min(ids) > scenario.tracks.ids.max()
    for agent, state in zip(agents, states, strict=True):
        assert agent.source == "rule" and agent.num_samples == 1 and agent.initial is state
        assert agent.num_steps == 81 and agent.start_step == 10
        np.testing.assert_allclose(agent.t_s, 0.1 * np.arange(81), atol=1e-12)
        expected = state.xy_m + state.speed_mps * agent.t_s[:, None] * np.array([0.0, 1.0])
        np.testing.assert_allclose(agent.xy_m[0], expected, atol=1e-9)
        np.testing.assert_allclose(np.hypot(*np.diff(agent.xy_m[0], axis=0).T) / 0.1, state.speed_mps, rtol=1e-9)
        np.testing.assert_allclose(agent.yaw_rad[0], math.pi / 2, atol=1e-12)
        np.testing.assert_allclose(agent.vel_mps[0], np.tile(state.vel_mps, (81, 1)), atol=1e-12)
        # It drives north out of the building's shadow: the ego sees it later, not at its first step.
        first = int(agent.first_visible_step[0])
        assert first == -1 or first > 10
        if first > 0:
            k = first - agent.start_step
            box = np.array([*agent.xy_m[0, k], math.pi / 2, state.length_m, state.width_m])
            before = np.array([*agent.xy_m[0, k - 1], math.pi / 2, state.length_m, state.width_m])
            assert _box_visible(scenario, first, box) and not _box_visible(scenario, first - 1, before)


def test_the_log_generator_returns_the_logged_occluded_car() -> None:
    scenario = crossroads_scenario()
    agents = make_generator("log").generate(scenario, 0, (), 3, np.random.default_rng(0))
    assert [a.agent_id for a in agents] == [2]
    agent = agents[0]
    assert agent.source == "log" and agent.initial is None and agent.num_samples == 1
    np.testing.assert_allclose(agent.xy_m[0], scenario.tracks.xy_m[1, :81])
    assert 0 < agent.first_visible_step[0] < 81


def test_hidden_agent_validates_its_arrays() -> None:
    t = np.arange(3) * 0.1
    good = dict(agent_id=1, initial=None, t_s=t, xy_m=np.zeros((2, 3, 2)), yaw_rad=np.zeros((2, 3)),
                vel_mps=np.zeros((2, 3, 2)), weights=np.array([0.5, 0.5]), source="rule",
                first_visible_step=np.array([-1, 4]))
    HiddenAgent(**good)
    with pytest.raises(ValueError, match="weights"):
        HiddenAgent(**{**good, "weights": np.array([0.5, 0.6])})
    with pytest.raises(ValueError, match="source"):
        HiddenAgent(**{**good, "source": "magic"})
    with pytest.raises(ValueError, match="xy_m"):
        HiddenAgent(**{**good, "xy_m": np.zeros((2, 4, 2))})


@pytest.mark.sumo
def test_corpus_samples_are_hidden_from_the_ego(builtin_corpus) -> None:
    from scenarios.womd import iter_scenarios

    scenes = [s for _, s in zip(range(4), iter_scenarios(builtin_corpus), strict=False)]
    total = 0
    for scenario in scenes:
        choice = stored_choice(scenario)
        states = sample_initial_states(scenario, choice.ego_index, 0, HiddenAgentConfig(), np.random.default_rng(0))
        assert _hidden_from_ego(scenario, choice.ego_index, states).all()
        total += len(states)
    assert total > 0


def test_womd_samples_are_hidden_from_the_sdc(womd_scenario) -> None:
    step = womd_scenario.current_index
    states = sample_initial_states(womd_scenario, womd_scenario.sdc_index, step, HiddenAgentConfig(),
                                   np.random.default_rng(0))
    assert _hidden_from_ego(womd_scenario, womd_scenario.sdc_index, states).all()
