"""Ground-truth risk labels: weighted futures, model futures, hidden agents, time-indexed and static fields."""

from __future__ import annotations

import math

import numpy as np
import pytest

from risk.field import GridSpec, RiskFieldConfig, unified_risk_field
from risk.labels import (
    FutureConfig,
    GroundTruthRisk,
    HiddenAgentBatch,
    LabelConfig,
    WeightedFutures,
    constant_velocity_futures,
    ground_truth_risk,
    label_field,
    lane_following_futures,
    model_futures,
    scene_futures,
    scene_risk_field,
    window_label_field,
)
from scenarios.model import Lane, ObjectType, RoadMap, Scenario, Tracks, TrafficSignals

DT_S = 0.1
NUM_STEPS = 81  # 8 s at 10 Hz, the paper's horizon
SPEED_MPS = 8.0


def _lane(lane_id: int, start: tuple[float, float], end: tuple[float, float], exits: tuple[int, ...] = ()) -> Lane:
    n = round(math.dist(start, end) / 0.5) + 1
    xyz = np.column_stack([np.linspace(start[0], end[0], n), np.linspace(start[1], end[1], n), np.zeros(n)])
    return Lane(lane_id, xyz, exit_lanes=np.array(exits, np.int64))


def crossing_scenario(num_steps: int = NUM_STEPS) -> Scenario:
    """Ego (track 0) eastbound on y = 0 from x = -40 m, agent 1 northbound on x = 0 from y = -40 m,
    both at 8 m/s: they meet at the origin at t = 5 s. Agent 2 is parked at (20, 10). Lane 1 runs east
    and ends at x = 0, where it continues straight (lane 3) or turns north (lane 4); lane 2 runs north."""
    t = DT_S * np.arange(num_steps)
    xy = np.zeros((3, num_steps, 2))
    vel = np.zeros((3, num_steps, 2))
    xy[0, :, 0] = -40.0 + SPEED_MPS * t
    vel[0, :, 0] = SPEED_MPS
    xy[1, :, 1] = -40.0 + SPEED_MPS * t
    vel[1, :, 1] = SPEED_MPS
    xy[2] = [20.0, 10.0]
    yaw = np.zeros((3, num_steps))
    yaw[1] = math.pi / 2
    valid = np.ones((3, num_steps), bool)
    ones = np.ones((3, num_steps))
    tracks = Tracks(ids=np.array([10, 11, 12]), object_type=np.full(3, int(ObjectType.VEHICLE)), xy_m=xy,
                    z_m=0 * ones, yaw_rad=yaw, vel_mps=vel, length_m=4.5 * ones, width_m=2.0 * ones,
                    height_m=1.5 * ones, valid=valid)
    lanes = (_lane(1, (-60.0, 0.0), (0.0, 0.0), exits=(3, 4)), _lane(2, (0.0, -60.0), (0.0, 60.0)),
             _lane(3, (0.0, 0.0), (60.0, 0.0)), _lane(4, (0.0, 0.0), (0.0, 60.0)))
    return Scenario(scenario_id="crossing", timestamps_s=t, current_index=0, tracks=tracks, sdc_index=0,
                    road_map=RoadMap(lanes=lanes), signals=TrafficSignals.empty(num_steps))


# --------------------------------------------------------------------------------------------
# Weighted futures
# --------------------------------------------------------------------------------------------


def test_logged_futures_reproduce_the_single_mode_field() -> None:
    scenario = crossing_scenario()
    tracks = scenario.tracks
    futures = WeightedFutures.logged(tracks.xy_m[1:], tracks.valid[1:])
    assert futures.weights.tolist() == [[1.0], [1.0]]
    grid = GridSpec.around(tracks.xy_m[0], margin_m=10.0)
    times = DT_S * np.arange(NUM_STEPS)
    ours = label_field(futures, times, tracks.xy_m[0], grid)
    reference = unified_risk_field(tracks.xy_m[1:, None], tracks.valid[1:, None], times, tracks.xy_m[0], grid)
    np.testing.assert_array_equal(ours.values, reference.values)
    # The earlier entry point is the same field (the grid margin there adds path_extension_m).
    logged_only = LabelConfig(static_modes=("log",))
    np.testing.assert_array_equal(scene_risk_field(scenario, 0).values,
                                  ground_truth_risk(scenario, 0, config=logged_only).static.values)


def test_a_future_split_in_two_halves_is_the_same_field() -> None:
    tracks = crossing_scenario().tracks
    one = WeightedFutures.logged(tracks.xy_m[1:2], tracks.valid[1:2])
    two = WeightedFutures(np.repeat(one.xy_m, 2, axis=1), np.repeat(one.valid, 2, axis=1), np.array([[0.5, 0.5]]))
    grid = GridSpec.around(tracks.xy_m[0], margin_m=10.0)
    times = DT_S * np.arange(NUM_STEPS)
    np.testing.assert_allclose(label_field(two, times, tracks.xy_m[0], grid).values,
                               label_field(one, times, tracks.xy_m[0], grid).values, atol=1e-6)


def test_from_modes_renormalises_over_the_futures_an_agent_has() -> None:
    valid = np.ones((2, 3, 4), bool)
    valid[1, 2] = False  # agent 1 has no third future
    futures = WeightedFutures.from_modes(np.zeros((2, 3, 4, 2)), valid, [0.5, 0.25, 0.25])
    np.testing.assert_allclose(futures.weights, [[0.5, 0.25, 0.25], [2 / 3, 1 / 3, 0.0]])
    assert np.isnan(futures.xy_m[1, 2]).all()  # positions where not valid are not kept


def test_weighted_futures_validation_names_the_bad_agent() -> None:
    xy, valid = np.zeros((2, 2, 3, 2)), np.ones((2, 2, 3), bool)
    with pytest.raises(ValueError, match=r"agent 1: weights sum to 0\.9"):
        WeightedFutures(xy, valid, np.array([[0.5, 0.5], [0.6, 0.3]]))
    with pytest.raises(ValueError, match="agent 0: expected finite weights >= 0"):
        WeightedFutures(xy, valid, np.array([[-0.5, 1.5], [0.5, 0.5]]))
    empty = valid.copy()
    empty[0, 1] = False
    with pytest.raises(ValueError, match=r"agent 0 future 1 has weight 0\.5 but no valid step"):
        WeightedFutures(xy, empty, np.full((2, 2), 0.5))
    bad_xy = xy.copy()
    bad_xy[1, 0, 2] = np.nan
    with pytest.raises(ValueError, match="agent 1 future 0 step 2"):
        WeightedFutures(bad_xy, valid, np.full((2, 2), 0.5))
    with pytest.raises(ValueError, match="weights: expected shape"):
        WeightedFutures(xy, valid, np.ones((2, 3)))
    with pytest.raises(ValueError, match="different numbers of steps"):
        WeightedFutures.concatenate(WeightedFutures(xy, valid, np.full((2, 2), 0.5)),
                                    WeightedFutures.logged(np.zeros((1, 4, 2)), np.ones((1, 4), bool)))


def test_concatenate_pads_the_parts_with_empty_futures() -> None:
    a = WeightedFutures(np.zeros((1, 2, 3, 2)), np.ones((1, 2, 3), bool), np.array([[0.5, 0.5]]))
    b = WeightedFutures.logged(np.ones((2, 3, 2)), np.ones((2, 3), bool))
    both = WeightedFutures.concatenate(a, b)
    assert both.valid.shape == (3, 2, 3)
    np.testing.assert_array_equal(both.weights, [[0.5, 0.5], [1.0, 0.0], [1.0, 0.0]])
    assert not both.valid[1:, 1].any()


# --------------------------------------------------------------------------------------------
# Model futures
# --------------------------------------------------------------------------------------------


def test_constant_velocity_futures() -> None:
    out = constant_velocity_futures([[1.0, 2.0]], [[3.0, -1.0]], [0.0, 0.5, 2.0])
    np.testing.assert_allclose(out, [[[1.0, 2.0], [2.5, 1.5], [7.0, 0.0]]])


def test_lane_following_takes_the_straightest_successor_and_refuses_misaligned_agents() -> None:
    road_map = crossing_scenario().road_map
    t = np.array([0.0, 1.0, 5.0, 10.0])
    xy = np.array([[-20.0, 0.4],     # on lane 1, heading east: goes straight on into lane 3
                   [-20.0, 0.4],     # same place, heading west: no lane runs that way
                   [-20.0, 5.0],     # 5 m off every lane
                   [0.3, 10.0]])     # on lane 2, heading north
    yaw = np.array([0.0, math.pi, 0.0, math.pi / 2])
    out, found = lane_following_futures(xy, yaw, np.full(4, 8.0), road_map, t)
    assert found.tolist() == [True, False, False, True]
    np.testing.assert_allclose(out[0], [[-20.0, 0.0], [-12.0, 0.0], [20.0, 0.0], [60.0, 0.0]], atol=1e-9)
    # Lane 2 ends at y = 60: the future goes on straight beyond it.
    np.testing.assert_allclose(out[3], [[0.0, 10.0], [0.0, 18.0], [0.0, 50.0], [0.0, 90.0]], atol=1e-9)
    assert np.isnan(out[1]).all() and np.isnan(out[2]).all()


def test_model_futures_follow_lanes_for_vehicles_only() -> None:
    road_map = crossing_scenario().road_map
    futures = model_futures([[-20.0, 0.0], [-20.0, 0.0]], [0.0, 0.0], [[8.0, 0.0], [1.0, 0.0]],
                            [int(ObjectType.VEHICLE), int(ObjectType.PEDESTRIAN)], road_map, DT_S * np.arange(5))
    assert futures.num_futures == 2  # constant velocity, lane following ("log" is skipped)
    np.testing.assert_allclose(futures.weights, [[0.5, 0.5], [1.0, 0.0]])


def test_scene_futures_start_from_the_windows_first_step() -> None:
    scenario = crossing_scenario()
    futures = scene_futures(scenario, [1, 2], slice(10, 51))
    assert futures.valid.shape == (2, 3, 41)
    np.testing.assert_allclose(futures.weights[0], [0.5, 0.25, 0.25])
    # Agent 1 drives straight north at constant speed: all three futures coincide.
    for mode in range(3):
        np.testing.assert_allclose(futures.xy_m[0, mode], scenario.tracks.xy_m[1, 10:51], atol=1e-9)
    log_only = scene_futures(scenario, [1, 2], slice(10, 51), FutureConfig(modes=("log",), mode_weights=(1.0,)))
    assert log_only.num_futures == 1 and log_only.weights.tolist() == [[1.0], [1.0]]


# --------------------------------------------------------------------------------------------
# Ground truth
# --------------------------------------------------------------------------------------------


TIME = LabelConfig(field_kind="time")


def test_time_indexed_ground_truth_is_one_slice_per_step_and_peaks_where_the_agents_are() -> None:
    scenario = crossing_scenario()
    truth = ground_truth_risk(scenario, 0, config=TIME)
    assert isinstance(truth, GroundTruthRisk)
    values = truth.time_indexed.values
    assert values.shape == (NUM_STEPS, *truth.static.grid.shape)
    np.testing.assert_allclose(truth.time_indexed.times_s, DT_S * np.arange(NUM_STEPS), atol=1e-12)
    assert values.min() >= 0.0 and values.max() == pytest.approx(1.0)
    assert truth.static.grid.resolution_m == 0.5
    # At 5 s, ego and agent 1 meet at the origin (collision term); at 1 s agent 1 is 32 m south of it.
    meet = truth.risk_at(np.array([[0.0, 0.0], [0.0, 0.0]]), np.array([5.0, 1.0]))
    assert meet[0] > 0.5 and meet[1] < 0.05
    on_agent = truth.risk_at(np.array([[0.0, -32.0]]), np.array([1.0]))
    assert on_agent[0] > 10 * meet[1]
    # The static field sums over the horizon: the crossing is risky whenever it is read.
    static = truth.static_at(np.array([[0.0, 0.0], [0.0, -32.0]]))
    assert static[0] > 0.5 and static[1] > 0.05


def test_the_static_default_reads_the_summed_field_whatever_the_time() -> None:
    """The paper's static field (the default): risk_at is the summed field, the same for an early or late ego."""
    scenario = crossing_scenario()
    truth = ground_truth_risk(scenario, 0)
    assert truth.kind == "static" and truth.field is truth.static
    probe = np.array([[0.0, 0.0], [0.0, -32.0]])
    np.testing.assert_array_equal(truth.risk_at(probe, [5.0, 1.0]), truth.static_at(probe))
    np.testing.assert_array_equal(truth.risk_at(probe, [0.0, 8.0]), truth.static_at(probe))
    # One field from the same futures, window_label_field's, for either kind.
    np.testing.assert_allclose(window_label_field(scenario, 0, slice(0, NUM_STEPS)).values, truth.static.values)
    np.testing.assert_allclose(window_label_field(scenario, 0, slice(0, NUM_STEPS), kind="time").values,
                               truth.time_indexed.values, atol=1e-12)


def test_the_risk_score_of_a_later_ego_drops_under_the_time_indexed_field() -> None:
    """An ego that reaches the crossing 3 s after the agent passed reads low risk(t_i) there."""
    truth = ground_truth_risk(crossing_scenario(), 0, config=TIME)
    t = DT_S * np.arange(NUM_STEPS)
    on_time = np.column_stack([-40.0 + SPEED_MPS * t, np.zeros(NUM_STEPS)])
    late = np.column_stack([-40.0 + SPEED_MPS * np.maximum(t - 3.0, 0.0), np.zeros(NUM_STEPS)])
    assert truth.risk_at(late, t).sum() < 0.5 * truth.risk_at(on_time, t).sum()
    np.testing.assert_allclose(truth.static_at(late).max(), truth.static_at(on_time).max(), rtol=0.1)


def test_hidden_agents_add_their_futures_to_the_labels() -> None:
    scenario = crossing_scenario()
    elapsed = DT_S * np.arange(NUM_STEPS)
    # A hidden car coming south down lane 2 from y = 40 m meets the ego at the origin at 5 s too.
    start, vel = np.array([[0.0, 40.0]]), np.array([[0.0, -SPEED_MPS]])
    futures = model_futures(start, [-math.pi / 2], vel, [int(ObjectType.VEHICLE)], scenario.road_map, elapsed)
    hidden = HiddenAgentBatch(start, np.array([-math.pi / 2]), np.array([SPEED_MPS]), futures,
                              source="constant_velocity")
    without = ground_truth_risk(scenario, 0, config=TIME)
    with_hidden = ground_truth_risk(scenario, 0, config=TIME, hidden=hidden)
    probe = np.array([[0.0, 24.0]])  # on the hidden car's path at 2 s
    assert with_hidden.risk_at(probe, [2.0])[0] > 0.1 > without.risk_at(probe, [2.0])[0]
    assert with_hidden.static_at(probe)[0] > without.static_at(probe)[0]
    with pytest.raises(ValueError, match="futures span 5 steps, the window 81"):
        ground_truth_risk(scenario, 0, hidden=HiddenAgentBatch(start, [0.0], [1.0], WeightedFutures.logged(
            np.zeros((1, 5, 2)), np.ones((1, 5), bool)), source="rule"))
    with pytest.raises(ValueError, match="initial_speed_mps: agent 0: negative speed"):
        HiddenAgentBatch(start, [0.0], [-1.0], futures, source="rule")
    with pytest.raises(ValueError, match="initial_xy_m: expected shape"):
        HiddenAgentBatch(np.zeros((2, 2)), [0.0], [1.0], futures, source="rule")


def test_the_stationary_filter_drops_the_parked_car() -> None:
    scenario = crossing_scenario()
    truth = ground_truth_risk(scenario, 0)
    assert truth.static_at(np.array([[20.0, 10.0]]))[0] == pytest.approx(0.0, abs=1e-6)
    keep_all = LabelConfig(field=RiskFieldConfig(v_min_mps=0.0, time_sigma_s=0.5))
    assert ground_truth_risk(scenario, 0, config=keep_all).static_at(np.array([[20.0, 10.0]]))[0] > 0.01


def test_label_and_future_configs_refuse_bad_values() -> None:
    with pytest.raises(ValueError, match=r"FutureConfig\.modes"):
        FutureConfig(modes=("log", "diffusion"), mode_weights=(0.5, 0.5))
    with pytest.raises(ValueError, match=r"FutureConfig\.mode_weights"):
        FutureConfig(modes=("log",), mode_weights=(0.5, 0.5))
    with pytest.raises(ValueError, match=r"FutureConfig\.lane_snap_m"):
        FutureConfig(lane_snap_m=0.0)
    with pytest.raises(ValueError, match=r"LabelConfig\.grid_margin_m"):
        LabelConfig(grid_margin_m=-1.0)
    with pytest.raises(ValueError, match=r"LabelConfig\.static_modes"):
        LabelConfig(static_modes=())
    assert LabelConfig().static_futures == LabelConfig().futures  # default: the same futures
    assert LabelConfig(static_modes=("log",)).static_futures.modes == ("log",)
    with pytest.raises(ValueError, match=r"LabelConfig\.field_kind"):
        LabelConfig(field_kind="dynamic")
    assert LabelConfig(static_modes=("log", "constant_velocity")).static_futures.mode_weights == (0.5, 0.25)


def test_generated_hidden_agents_convert_into_the_label_window() -> None:
    from risk.labels import hidden_agents_from_generated
    from scenarios.generators import make_generator
    from scenarios.hidden import HiddenAgentConfig, sample_initial_states
    from tests.scenarios.crossroads import crossroads_scenario

    scenario = crossroads_scenario(with_hidden_car=False)
    states = sample_initial_states(scenario, 0, 10, HiddenAgentConfig(num_agents=3), np.random.default_rng(2))
    agents = make_generator("rule").generate(scenario, 0, states, 1, np.random.default_rng(0))
    assert hidden_agents_from_generated([], 0, 5) is None
    # Window from step 5, 50 slices: the agents start at window index 5 and run to the window's end.
    hidden = hidden_agents_from_generated(agents, 5, 50)
    assert hidden.num_agents == 3 and hidden.source == "rule"
    assert not hidden.futures.valid[:, 0, :5].any() and hidden.futures.valid[:, 0, 5:].all()
    np.testing.assert_allclose(hidden.futures.xy_m[:, 0, 5 + 7], np.stack([a.xy_m[0, 7] for a in agents]))
    np.testing.assert_allclose(hidden.initial_xy_m, np.stack([s.xy_m for s in states]))
    np.testing.assert_allclose(hidden.futures.weights, 1.0)
    # They add risk to the ground-truth field where they drive.
    plain = ground_truth_risk(scenario, 0, slice(5, 55))
    with_hidden = ground_truth_risk(scenario, 0, slice(5, 55), hidden=hidden)
    where = hidden.futures.xy_m[:, 0, 20]  # (3, 2) their positions at window slice 20
    times = np.full(3, 20 * scenario.dt_s)
    assert np.all(with_hidden.risk_at(where, times) > plain.risk_at(where, times))
