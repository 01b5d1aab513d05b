"""TTC between oriented boxes, the episode log and the paper's metrics on hand-built cases."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from results.episode import EpisodeLog
from results.metrics import (
    CRITICAL_TTC_S,
    DEFAULT_TTC_CAP_S,
    METRICS,
    box_distance_m,
    compute_metrics,
    metric,
    pairwise_ttc,
    register_metric,
    step_table,
    ttc_oriented_boxes,
)

CAR = np.array([4.0, 2.0])  # [m] (length, width)


def ttc(d0, rel, yaw_a=0.0, yaw_b=0.0, size_a=CAR, size_b=CAR, **kwargs):
    with np.errstate(all="raise"):  # the k.r == 0 branch must not divide by zero
        value, now = ttc_oriented_boxes(np.asarray(d0, float), np.asarray(rel, float), yaw_a, yaw_b,
                                        size_a, size_b, **kwargs)
    return float(value), bool(now)


def rotate(vector, angle_rad):
    cos, sin = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([cos * vector[0] - sin * vector[1], sin * vector[0] + cos * vector[1]])


# --------------------------------------------------------------------------------------------
# ttc_oriented_boxes: hand-computed cases
# --------------------------------------------------------------------------------------------


def test_head_on_ttc_is_gap_over_closing_speed():
    # Two 4 x 2 m boxes 20 m apart (centres), each at 10 m/s towards the other: (20 - 4) / 20.
    value, now = ttc([20.0, 0.0], [-20.0, 0.0], yaw_a=0.0, yaw_b=np.pi)
    np.testing.assert_allclose(value, 0.8, rtol=1e-12)
    assert not now


def test_right_angle_crossing():
    # Ego at the origin heading +x at 10 m/s; agent heading +y at 10 m/s from (20, -25).
    # x axis: |20 - 10 t| <= 2 + 1 -> [1.7, 2.3]; y axis: |-25 + 10 t| <= 1 + 2 -> [2.2, 2.8].
    value, _ = ttc([20.0, -25.0], [-10.0, 10.0], yaw_b=np.pi / 2)
    np.testing.assert_allclose(value, 2.2, rtol=1e-12)
    # From (20, -30) the y interval is [2.7, 3.3]: the ego is through before the agent arrives.
    value, _ = ttc([20.0, -30.0], [-10.0, 10.0], yaw_b=np.pi / 2)
    assert value == np.inf


def test_parallel_same_speed_never_collides():
    # Side by side in the next lane (3.5 m) and 10 m ahead in the same lane, same velocity.
    for d0 in ([0.0, 3.5], [10.0, 0.0]):
        value, now = ttc(d0, [0.0, 0.0])
        assert value == np.inf
        assert not now


def test_car_following_with_stopped_leader():
    # Leader stopped 30 m ahead (centres), ego at 10 m/s: gap 30 - 4.5 = 25.5 m.
    size = np.array([4.5, 1.8])
    value, _ = ttc([30.0, 0.0], [-10.0, 0.0], size_a=size, size_b=size)
    np.testing.assert_allclose(value, 2.55, rtol=1e-12)
    # Leader at 5 m/s: closing speed 5 m/s.
    value, _ = ttc([30.0, 0.0], [-5.0, 0.0], size_a=size, size_b=size)
    np.testing.assert_allclose(value, 5.1, rtol=1e-12)


def test_diverging_never_collides():
    assert ttc([20.0, 0.0], [5.0, 0.0])[0] == np.inf  # leader faster
    assert ttc([-20.0, 0.0], [-5.0, 0.0])[0] == np.inf  # follower slower
    assert ttc([10.0, 10.0], [3.0, 4.0], yaw_b=0.3)[0] == np.inf  # moving away diagonally


def test_overlapping_now_flag_and_zero_ttc():
    for rel in ([0.0, 0.0], [5.0, 0.0], [-5.0, 1.0]):  # still, separating, approaching
        value, now = ttc([3.0, 0.5], rel)
        assert now
        assert value == 0.0
    # About to touch but not touching: TTC > 0 and the flag stays off.
    value, now = ttc([4.1, 0.0], [-1.0, 0.0])
    assert not now
    np.testing.assert_allclose(value, 0.1, rtol=1e-9)


def test_rotated_box_approaching():
    # A 2 x 2 m square rotated 45 deg (a diamond, half diagonal sqrt 2) from (10, 0) at -1 m/s
    # towards a still 4 x 2 m ego: its left vertex meets the ego's front (x = 2) at
    # 10 - sqrt 2 - 2 = 8 - sqrt 2 s.
    square = np.array([2.0, 2.0])
    value, _ = ttc([10.0, 0.0], [-1.0, 0.0], yaw_b=np.pi / 4, size_b=square)
    np.testing.assert_allclose(value, 8.0 - np.sqrt(2.0), rtol=1e-12)


def test_ttc_is_invariant_to_rotating_the_whole_scene():
    angle = np.deg2rad(45.0)
    cases = [([20.0, 0.0], [-20.0, 0.0], 0.0, np.pi, 0.8),
             ([20.0, -25.0], [-10.0, 10.0], 0.0, np.pi / 2, 2.2)]
    for d0, rel, yaw_a, yaw_b, expected in cases:
        value, _ = ttc(rotate(d0, angle), rotate(rel, angle), yaw_a + angle, yaw_b + angle)
        np.testing.assert_allclose(value, expected, rtol=1e-9)


def test_zero_axis_speed_branch():
    # Relative motion exactly along x: q = 0 on the lateral axes. Laterally apart -> never,
    # laterally overlapping -> the longitudinal interval alone decides.
    assert ttc([20.0, 3.0], [-20.0, 0.0])[0] == np.inf
    np.testing.assert_allclose(ttc([20.0, 1.5], [-20.0, 0.0])[0], 0.8, rtol=1e-12)
    # No relative motion at all, apart and overlapping.
    assert ttc([20.0, 0.0], [0.0, 0.0]) == (np.inf, False)
    assert ttc([1.0, 0.0], [0.0, 0.0]) == (0.0, True)


def test_look_ahead_horizon():
    assert ttc([20.0, 0.0], [-20.0, 0.0], horizon_s=0.5)[0] == np.inf
    np.testing.assert_allclose(ttc([20.0, 0.0], [-20.0, 0.0], horizon_s=1.0)[0], 0.8)
    with pytest.raises(ValueError, match="horizon_s"):
        ttc([20.0, 0.0], [-20.0, 0.0], horizon_s=0.0)


def test_vectorised_matches_single_calls_and_rejects_bad_shapes():
    rng = np.random.default_rng(0)
    d0 = rng.uniform(-30, 30, (5, 7, 2))
    rel = rng.uniform(-15, 15, (5, 7, 2))
    yaw_b = rng.uniform(-np.pi, np.pi, (5, 7))
    values, now = ttc_oriented_boxes(d0, rel, 0.3, yaw_b, CAR, np.array([4.5, 1.8]))
    assert values.shape == (5, 7) and now.shape == (5, 7) and values.dtype == np.float64
    for i, j in [(0, 0), (2, 3), (4, 6)]:
        single, single_now = ttc_oriented_boxes(d0[i, j], rel[i, j], 0.3, yaw_b[i, j], CAR, [4.5, 1.8])
        assert single == values[i, j] and single_now == now[i, j]
    with pytest.raises(ValueError, match="d0_m"):
        ttc_oriented_boxes(np.zeros(3), np.zeros(2), 0.0, 0.0, CAR, CAR)


def test_ttc_agrees_with_box_distance_along_the_motion():
    # At t = TTC the boxes touch, a little earlier they are apart; with TTC = inf they stay apart.
    rng = np.random.default_rng(1)
    n = 300
    d0 = rng.uniform(-25, 25, (n, 2))
    rel = rng.uniform(-12, 12, (n, 2))
    yaw_a, yaw_b = rng.uniform(-np.pi, np.pi, (2, n))
    size_a = rng.uniform([3.0, 1.5], [6.0, 2.5], (n, 2))
    size_b = rng.uniform([0.5, 0.5], [6.0, 2.5], (n, 2))
    values, now = ttc_oriented_boxes(d0, rel, yaw_a, yaw_b, size_a, size_b)
    centre_a = np.zeros((n, 2))
    finite = np.isfinite(values) & ~now
    assert finite.sum() > 20 and (~np.isfinite(values)).sum() > 20  # both kinds are exercised
    def gap_at(time_s):
        f = finite
        return box_distance_m(centre_a[f], yaw_a[f], size_a[f], d0[f] + rel[f] * time_s[f, None], yaw_b[f],
                              size_b[f])

    np.testing.assert_allclose(gap_at(values), 0.0, atol=1e-9)
    assert (gap_at(np.maximum(values - 0.05, 0.0)) > 0).all()
    times = np.linspace(0.0, 20.0, 2001)
    never = ~np.isfinite(values)
    along = d0[never][:, None, :] + rel[never][:, None, :] * times[None, :, None]  # (M, 2001, 2)
    gaps = box_distance_m(centre_a[never][:, None], yaw_a[never][:, None], size_a[never][:, None],
                          along, yaw_b[never][:, None], size_b[never][:, None])
    assert (gaps > 0).all()
    np.testing.assert_array_equal(now, box_distance_m(centre_a, yaw_a, size_a, d0, yaw_b, size_b) == 0)


def test_box_distance_known_values():
    centre = np.zeros(2)
    np.testing.assert_allclose(box_distance_m(centre, 0.0, CAR, [10.0, 0.0], 0.0, CAR), 6.0)
    np.testing.assert_allclose(box_distance_m(centre, 0.0, CAR, [0.0, 5.0], 0.0, CAR), 3.0)
    np.testing.assert_allclose(box_distance_m(centre, 0.0, CAR, [7.0, 6.0], 0.0, CAR), 5.0)  # corner 3-4-5
    # A 45 deg box at (3, 3): its rear edge lies on x + y = 6 - 2 sqrt 2 (centre minus half its
    # length along (1, 1) / sqrt 2); the nearest ego corner (2, 1) has x + y = 3.
    expected = (6.0 - 2.0 * np.sqrt(2.0) - 3.0) / np.sqrt(2.0)
    np.testing.assert_allclose(box_distance_m(centre, 0.0, CAR, [3.0, 3.0], np.pi / 4, CAR), expected)
    np.testing.assert_allclose(box_distance_m(centre, 0.0, CAR, [1.0, 0.5], 0.7, CAR), 0.0)


# --------------------------------------------------------------------------------------------
# A small synthetic episode with known answers
# --------------------------------------------------------------------------------------------

DT_S = 0.1
T0_S = 1.0  # the log's clock does not start at 0: elapsed times are measured from the first step


def make_log(num_steps: int = 41, **overrides) -> EpisodeLog:
    """Ego at 10 m/s along +x from x = 0; agent 0 stopped 50.05 m ahead (hidden); agent 1 side by
    side in the next lane (3.5 m) at the same velocity; agent 2 behind, receding, valid only for the
    first 10 steps (NaN after). All boxes 4 x 2 m."""
    t_s = T0_S + DT_S * np.arange(num_steps)
    ego_x = 10.0 * (t_s - T0_S)
    agent_xy = np.zeros((3, num_steps, 2))
    agent_vel = np.zeros((3, num_steps, 2))
    agent_xy[0, :, 0] = 50.05
    agent_xy[1, :, 0], agent_xy[1, :, 1] = ego_x, 3.5
    agent_vel[1, :, 0] = 10.0
    agent_xy[2, :, 0] = -20.0 - 5.0 * (t_s - T0_S)
    agent_vel[2, :, 0] = -5.0
    valid = np.ones((3, num_steps), bool)
    valid[2, 10:] = False
    agent_xy[2, 10:] = np.nan
    agent_vel[2, 10:] = np.nan
    visible = valid.copy()
    visible[0, :20] = False
    solve_time_s = np.full(num_steps, 0.004)
    solve_time_s[:3] = [0.002, np.nan, 0.010]
    planner_ok = np.ones(num_steps, bool)
    planner_ok[[5, 6, 30]] = False
    fields = dict(
        scenario_id="synthetic-follow", method="NOAP", protocol="open_loop", seed=7, t_s=t_s,
        ego_xy_m=np.stack([ego_x, np.zeros(num_steps)], axis=1), ego_yaw_rad=np.zeros(num_steps),
        ego_vel_mps=np.tile([10.0, 0.0], (num_steps, 1)), ego_s_m=ego_x, ego_length_m=4.0, ego_width_m=2.0,
        goal_s_m=25.3, agent_ids=np.array([101, 102, 103]), agent_xy_m=agent_xy,
        agent_yaw_rad=np.where(valid, 0.0, np.nan), agent_vel_mps=agent_vel,
        agent_length_m=np.full(3, 4.0), agent_width_m=np.full(3, 2.0), agent_valid=valid,
        agent_visible=visible, agent_hidden=np.array([True, False, False]), planner_ok=planner_ok,
        solve_time_s=solve_time_s, risk_at_ego=np.linspace(0.0, 1.0, num_steps),
    )
    fields.update(overrides)
    return EpisodeLog(**fields)


def leader_ttc_s(log: EpisodeLog) -> np.ndarray:
    """(T,) TTC to the stopped leader by hand: gap (50.05 - 4 - x_ego) over 10 m/s."""
    return (50.05 - 4.0 - log.ego_xy_m[:, 0]) / 10.0


def test_pairwise_ttc_on_the_synthetic_log():
    log = make_log()
    pairs = pairwise_ttc(log)
    assert pairs.ttc_s.shape == (41, 3) and pairs.ttc_s.dtype == np.float64
    np.testing.assert_allclose(pairs.ttc_s[:, 0], leader_ttc_s(log), rtol=1e-9)
    assert np.isinf(pairs.ttc_s[:, 1:]).all()
    assert not pairs.overlap.any()
    np.testing.assert_allclose(pairs.distance_m[:, 1], 1.5)  # 3.5 m centre offset, 2 m widths
    gap_behind = 20.0 + 15.0 * DT_S * np.arange(10) - 4.0  # closing apart at 15 m/s
    np.testing.assert_allclose(pairs.distance_m[:10, 2], gap_behind, rtol=1e-12)
    assert np.isinf(pairs.distance_m[10:, 2]).all() and not pairs.overlap[10:, 2].any()


def test_episode_metrics_known_answers():
    log = make_log()
    values = compute_metrics(log)
    assert list(values) == list(METRICS)
    ttc_leader = leader_ttc_s(log)
    np.testing.assert_allclose(values["ttc_min_s"], 0.605, rtol=1e-9)  # 4.605 s - 4.0 s
    # Paper TTC_avg: only the leader is ever on a collision course; never-meeting pairs are left out.
    np.testing.assert_allclose(values["ttc_avg_s"], ttc_leader.mean(), rtol=1e-12)
    np.testing.assert_allclose(values["ttc_pair_fraction"], 41 / (41 + 41 + 10), rtol=1e-12)
    expected_capped = (ttc_leader.sum() + DEFAULT_TTC_CAP_S * (41 + 10)) / (41 + 41 + 10)
    np.testing.assert_allclose(values["ttc_avg_capped_s"], expected_capped, rtol=1e-12)
    np.testing.assert_allclose(values["ttc_avg_conflict_s"], ttc_leader.mean(), rtol=1e-12)
    assert np.isnan(values["risk_score_static"])  # not logged
    # TTC = 4.605 - t < 3 s for elapsed t > 1.605 s: steps 1.7 ... 4.0 s.
    assert values["critical_moments"] == 24.0
    expected_risk = sum(r * 10.0 * DT_S for r in np.linspace(0.0, 1.0, 41))
    np.testing.assert_allclose(values["risk_score"], expected_risk, rtol=1e-12)
    assert values["collision"] == 0.0
    assert np.isnan(values["first_collision_s"])
    np.testing.assert_allclose(values["min_distance_m"], 1.5)
    np.testing.assert_allclose(values["progress_m"], 40.0)
    np.testing.assert_allclose(values["time_to_goal_s"], 2.53, rtol=1e-9)  # 25.3 m at 10 m/s
    assert values["max_decel_mps2"] == 0.0
    np.testing.assert_allclose([values["max_abs_jerk_mps3"], values["rms_jerk_mps3"]], 0.0, atol=1e-9)
    assert values["planner_failures"] == 3.0
    np.testing.assert_allclose(values["solve_time_median_ms"], 4.0)
    np.testing.assert_allclose(values["hidden_ttc_min_s"], 0.605, rtol=1e-9)


def test_ttc_cap_is_a_parameter():
    log = make_log()
    capped = compute_metrics(log, ["ttc_avg_capped_s"], ttc_cap_s=2.0)["ttc_avg_capped_s"]
    expected = (np.minimum(leader_ttc_s(log), 2.0).sum() + 2.0 * (41 + 10)) / (41 + 41 + 10)
    np.testing.assert_allclose(capped, expected, rtol=1e-12)
    np.testing.assert_allclose(metric("ttc_avg_capped_s")(log, ttc_cap_s=2.0), expected, rtol=1e-12)
    # The paper's TTC_avg keeps the TTCs at or below the cap and leaves the rest out.
    ttc = leader_ttc_s(log)
    kept = ttc[ttc <= 2.0]
    paper = compute_metrics(log, ["ttc_avg_s", "ttc_pair_fraction"], ttc_cap_s=2.0)
    np.testing.assert_allclose(paper["ttc_avg_s"], kept.mean(), rtol=1e-12)
    np.testing.assert_allclose(paper["ttc_pair_fraction"], kept.size / (41 + 41 + 10), rtol=1e-12)
    at_cap = compute_metrics(log, ["ttc_avg_s", "ttc_avg_conflict_s"], ttc_cap_s=float(ttc[30]))
    np.testing.assert_allclose(at_cap["ttc_avg_s"], ttc[30:].mean(), rtol=1e-12)  # at the cap: kept
    np.testing.assert_allclose(at_cap["ttc_avg_conflict_s"], ttc[31:].mean(), rtol=1e-12)
    with pytest.raises(ValueError, match="ttc_cap_s"):
        compute_metrics(log, ttc_cap_s=np.inf)


def test_collision_metrics_when_the_ego_runs_into_the_leader():
    log = make_log(num_steps=51)  # contact at elapsed 4.605 s, overlap from step 4.7 s on
    values = compute_metrics(log, ["collision", "first_collision_s", "ttc_min_s", "min_distance_m",
                                   "critical_moments"])
    assert values["collision"] == 1.0
    np.testing.assert_allclose(values["first_collision_s"], 4.7, rtol=1e-9)
    assert values["ttc_min_s"] == 0.0 and values["min_distance_m"] == 0.0
    assert values["critical_moments"] == 51.0 - 17.0  # every step from 1.7 s on, overlaps included


def test_jerk_of_a_known_acceleration_profile():
    # v(t) = 10 - t^2 / 2: a(t) = -t, jerk = -1 m/s^3 throughout.
    base = make_log()
    elapsed = base.t_s - T0_S
    speed = 10.0 - 0.5 * elapsed**2
    x = 10.0 * elapsed - elapsed**3 / 6.0
    log = dataclasses.replace(base, ego_vel_mps=np.stack([speed, np.zeros_like(speed)], axis=1),
                              ego_xy_m=np.stack([x, np.zeros_like(x)], axis=1), ego_s_m=x)
    np.testing.assert_allclose(log.accel_mps2, -elapsed, atol=1e-9)
    np.testing.assert_allclose(log.jerk_mps3, -1.0, rtol=1e-6)
    values = compute_metrics(log, ["max_decel_mps2", "max_abs_jerk_mps3", "rms_jerk_mps3", "risk_score"])
    np.testing.assert_allclose(values["max_decel_mps2"], 4.0, rtol=1e-9)
    np.testing.assert_allclose(values["max_abs_jerk_mps3"], 1.0, rtol=1e-6)
    np.testing.assert_allclose(values["rms_jerk_mps3"], 1.0, rtol=1e-6)
    expected_risk = np.sum(np.linspace(0.0, 1.0, 41) * speed) * DT_S
    np.testing.assert_allclose(values["risk_score"], expected_risk, rtol=1e-12)


def test_metrics_without_agents_or_goal():
    base = make_log()
    empty = dataclasses.replace(
        base, agent_ids=np.zeros(0, np.int64), agent_xy_m=np.zeros((0, 41, 2)),
        agent_yaw_rad=np.zeros((0, 41)), agent_vel_mps=np.zeros((0, 41, 2)), agent_length_m=np.zeros(0),
        agent_width_m=np.zeros(0), agent_valid=np.zeros((0, 41), bool), agent_visible=np.zeros((0, 41), bool),
        agent_hidden=np.zeros(0, bool), goal_s_m=1000.0, solve_time_s=np.full(41, np.nan))
    values = compute_metrics(empty)
    assert values["ttc_min_s"] == np.inf and values["min_distance_m"] == np.inf
    assert values["critical_moments"] == 0.0 and values["collision"] == 0.0
    for name in ("ttc_avg_s", "hidden_ttc_min_s", "time_to_goal_s", "solve_time_median_ms"):
        assert np.isnan(values[name]), name
    table = step_table(empty)
    assert (table["ttc_min_agent_id"] == -1).all() and np.isinf(table["ttc_min_s"]).all()


def test_step_table_columns_agree_with_metrics():
    log = make_log()
    table = step_table(log)
    assert all(column.shape == (41,) for column in table.values())
    for name in ("t_s", "ego_s_m", "ego_speed_mps", "ego_accel_mps2", "ttc_min_s", "risk_at_ego",
                 "num_visible", "planner_ok", "solve_time_ms"):
        assert name in table
    values = compute_metrics(log)
    assert table["critical"].sum() == values["critical_moments"]
    assert (table["ttc_min_s"] < CRITICAL_TTC_S).sum() == values["critical_moments"]
    np.testing.assert_allclose(table["ttc_min_s"].min(), values["ttc_min_s"])
    assert (table["ttc_min_agent_id"] == 101).all()
    np.testing.assert_array_equal(table["num_visible"][[0, 9, 10, 19, 20]], [2, 2, 1, 1, 2])
    np.testing.assert_array_equal(table["hidden_visible"], np.arange(41) >= 20)
    np.testing.assert_allclose(table["solve_time_ms"][:3], [2.0, np.nan, 10.0])
    np.testing.assert_allclose(table["ego_speed_mps"], 10.0)


# --------------------------------------------------------------------------------------------
# Registry and validation
# --------------------------------------------------------------------------------------------


def test_registry_refuses_duplicates_and_unknown_names():
    before = dict(METRICS)
    with pytest.raises(ValueError, match="ttc_min_s"):
        register_metric("ttc_min_s", unit="s", higher_is_better=True)(lambda ctx: 0.0)
    assert before == METRICS
    with pytest.raises(KeyError, match=r"unknown metric .ttc_minimum. \(did you mean .ttc_min_s.*; known: .*ttc_min_s"):
        metric("ttc_minimum")
    with pytest.raises(KeyError, match="ttc_minimum"):
        compute_metrics(make_log(), ["ttc_min_s", "ttc_minimum"])
    spec = metric("risk_score")
    assert spec.unit == "m" and spec.higher_is_better is False and "risk" in spec.description


def test_registry_accepts_a_new_metric():
    name = "test_only_num_steps"
    try:
        register_metric(name, unit="count", higher_is_better=None)(lambda ctx: float(ctx.log.num_steps))
        assert compute_metrics(make_log(), [name]) == {name: 41.0}
    finally:
        METRICS.pop(name, None)


def test_episode_log_derived_properties_and_read_only_arrays():
    log = make_log()
    np.testing.assert_allclose(log.dt_s, DT_S)
    np.testing.assert_allclose(log.speed_mps, 10.0)
    np.testing.assert_allclose(log.accel_mps2, 0.0, atol=1e-9)
    with pytest.raises(ValueError):
        log.t_s[0] = 5.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        log.seed = 3


@pytest.mark.parametrize(("overrides", "message"), [
    ({"protocol": "replay"}, "protocol"),
    ({"t_s": np.r_[0.0, 0.1, 0.3, *np.arange(4, 42) * 0.1]}, "non-uniform"),
    ({"t_s": np.zeros(41)}, "strictly increasing"),
    ({"ego_xy_m": np.zeros((40, 2))}, r"ego_xy_m: expected shape \(41, 2\)"),
    ({"ego_length_m": 0.0}, "ego_length_m"),
    ({"agent_ids": np.array([1, 1, 2])}, "duplicate"),
    ({"agent_visible": np.ones((3, 41), bool)}, "agent 103 step 10: visible but not valid"),
    ({"agent_yaw_rad": np.full((3, 41), np.nan)}, "agent_yaw_rad: agent 101 step 0"),
    ({"risk_at_ego": np.full(41, 1.5)}, "risk_at_ego: step 0"),
    ({"planner_ok": np.full(41, 0.5)}, "planner_ok: expected a bool"),
    ({"solve_time_s": np.full(41, -1.0)}, "solve_time_s"),
    ({"agent_width_m": np.array([2.0, -1.0, 2.0])}, "agent_width_m: agent 102"),
    ({"seed": 1.5}, "seed"),
])
def test_episode_log_validation_names_the_bad_field(overrides, message):
    with pytest.raises(ValueError, match=message):
        make_log(**overrides)


def test_contacts_the_ego_did_not_close_in_on_are_not_at_fault() -> None:
    """Replayed agents drive into a standing ego (from behind, head-on); a moving ego hits a stopped car."""
    t = np.arange(30) * 0.1
    steps = len(t)

    def log_with(agent_xy: np.ndarray, agent_vx: float, ego_vx: float = 0.0) -> EpisodeLog:
        ego_xy = np.column_stack([ego_vx * t, np.zeros(steps)])
        return EpisodeLog(
            scenario_id="contact", method="noap", protocol="open_loop", seed=0, t_s=t,
            ego_xy_m=ego_xy, ego_yaw_rad=np.zeros(steps), ego_vel_mps=np.tile([ego_vx, 0.0], (steps, 1)),
            ego_s_m=ego_xy[:, 0], ego_length_m=4.5, ego_width_m=2.0, goal_s_m=50.0,
            agent_ids=np.array([1]), agent_xy_m=agent_xy[None], agent_yaw_rad=np.zeros((1, steps)),
            agent_vel_mps=np.tile([agent_vx, 0.0], (1, steps, 1)), agent_length_m=np.array([4.5]),
            agent_width_m=np.array([2.0]), agent_valid=np.ones((1, steps), bool),
            agent_visible=np.ones((1, steps), bool), agent_hidden=np.zeros(1, bool),
            planner_ok=np.ones(steps, bool), solve_time_s=np.zeros(steps), risk_at_ego=np.zeros(steps))

    names = ["collision", "collision_at_fault"]
    follower = np.column_stack([-12.0 + 5.0 * t, np.zeros(steps)])
    assert compute_metrics(log_with(follower, 5.0), names=names) == {"collision": 1.0, "collision_at_fault": 0.0}
    oncoming = np.column_stack([12.0 - 5.0 * t, np.zeros(steps)])
    assert compute_metrics(log_with(oncoming, -5.0), names=names) == {"collision": 1.0, "collision_at_fault": 0.0}
    stopped_ahead = np.column_stack([np.full(steps, 10.0), np.zeros(steps)])
    assert compute_metrics(log_with(stopped_ahead, 0.0, ego_vx=5.0), names=names) == {
        "collision": 1.0, "collision_at_fault": 1.0}


def test_ahead_variants_leave_out_a_follower_closing_from_behind() -> None:
    t = np.arange(30) * 0.1
    steps = len(t)
    follower = np.column_stack([-20.0 + 6.0 * t, np.zeros(steps)])  # closes on the standing ego from behind
    crossing = np.column_stack([np.full(steps, 20.0), -30.0 + 5.0 * t])  # passes 20 m ahead, never meets
    log = EpisodeLog(
        scenario_id="ahead", method="noap", protocol="open_loop", seed=0, t_s=t,
        ego_xy_m=np.zeros((steps, 2)), ego_yaw_rad=np.zeros(steps), ego_vel_mps=np.zeros((steps, 2)),
        ego_s_m=np.zeros(steps), ego_length_m=4.0, ego_width_m=2.0, goal_s_m=50.0,
        agent_ids=np.array([1, 2]), agent_xy_m=np.stack([follower, crossing]),
        agent_yaw_rad=np.stack([np.zeros(steps), np.full(steps, np.pi / 2)]),
        agent_vel_mps=np.stack([np.tile([6.0, 0.0], (steps, 1)), np.tile([0.0, 5.0], (steps, 1))]),
        agent_length_m=np.array([4.0, 4.0]), agent_width_m=np.array([2.0, 2.0]),
        agent_valid=np.ones((2, steps), bool), agent_visible=np.ones((2, steps), bool),
        agent_hidden=np.zeros(2, bool), planner_ok=np.ones(steps, bool), solve_time_s=np.zeros(steps),
        risk_at_ego=np.zeros(steps))
    m = compute_metrics(log, names=["ttc_min_s", "critical_moments", "ttc_min_ahead_s", "critical_moments_ahead"])
    np.testing.assert_allclose(m["ttc_min_s"], 0.0, atol=1e-9)  # the follower touches the ego at t = 2.7 s
    assert m["critical_moments"] > 0
    assert m["ttc_min_ahead_s"] == np.inf and m["critical_moments_ahead"] == 0


def test_ttc_avg_of_an_episode_without_a_conflict_is_nan_not_the_cap() -> None:
    base = make_log()
    agent_xy = base.agent_xy_m.copy()
    agent_xy[0, :, 1] = 10.0  # the stopped car now stands beside the road: nobody is on a collision course
    values = compute_metrics(dataclasses.replace(base, agent_xy_m=agent_xy),
                             ["ttc_min_s", "ttc_avg_s", "ttc_pair_fraction", "ttc_avg_capped_s"])
    assert np.isinf(values["ttc_min_s"]) and np.isnan(values["ttc_avg_s"])
    assert values["ttc_pair_fraction"] == 0.0 and values["ttc_avg_capped_s"] == DEFAULT_TTC_CAP_S


def test_static_risk_score_reads_its_own_column() -> None:
    static = np.full(41, 0.25)
    log = make_log(risk_static_at_ego=static)
    values = compute_metrics(log, ["risk_score", "risk_score_static"])
    np.testing.assert_allclose(values["risk_score_static"], 0.25 * 10.0 * 41 * DT_S, rtol=1e-12)
    np.testing.assert_allclose(values["risk_score"], sum(np.linspace(0.0, 1.0, 41)) * 10.0 * DT_S, rtol=1e-12)
    np.testing.assert_array_equal(step_table(log)["risk_static_at_ego"], static)
    assert np.isnan(step_table(make_log())["risk_static_at_ego"]).all()
    with pytest.raises(ValueError, match="risk_static_at_ego: step 3"):
        make_log(risk_static_at_ego=np.where(np.arange(41) == 3, 1.5, 0.0))


def _two_agent_log(ego_vx: float, agents_xy: np.ndarray, agents_vel: np.ndarray, agents_yaw: np.ndarray) -> EpisodeLog:
    """An ego driving along +x at ``ego_vx`` and agents (A, T, 2) with constant velocities (A, 2)."""
    t = np.arange(30) * 0.1
    steps = len(t)
    a = agents_xy.shape[0]
    ego_xy = np.column_stack([ego_vx * t, np.zeros(steps)])
    return EpisodeLog(
        scenario_id="fault", method="noap", protocol="open_loop", seed=0, t_s=t,
        ego_xy_m=ego_xy, ego_yaw_rad=np.zeros(steps), ego_vel_mps=np.tile([ego_vx, 0.0], (steps, 1)),
        ego_s_m=ego_xy[:, 0], ego_length_m=4.0, ego_width_m=2.0, goal_s_m=50.0,
        agent_ids=np.arange(1, a + 1), agent_xy_m=agents_xy,
        agent_yaw_rad=np.repeat(agents_yaw[:, None], steps, axis=1),
        agent_vel_mps=np.repeat(agents_vel[:, None, :], steps, axis=1), agent_length_m=np.full(a, 4.0),
        agent_width_m=np.full(a, 2.0), agent_valid=np.ones((a, steps), bool), agent_visible=np.ones((a, steps), bool),
        agent_hidden=np.zeros(a, bool), planner_ok=np.ones(steps, bool), solve_time_s=np.zeros(steps),
        risk_at_ego=np.zeros(steps))


AT_FAULT = ["ttc_min_s", "ttc_min_at_fault_s", "critical_moments", "critical_moments_at_fault", "ttc_avg_s",
            "ttc_avg_at_fault_s", "collision", "collision_at_fault"]


def test_at_fault_measures_keep_a_crossing_car_and_leave_out_a_fast_follower() -> None:
    """nuPlan's rule: a moving ego against a car crossing ahead is at fault; a follower from behind is not."""
    t = np.arange(30) * 0.1
    # The ego drives at 5 m/s; a car crossing from the right reaches x = 10 m at t = 2 s (the ego too).
    crossing = np.column_stack([np.full(30, 10.0), -10.0 + 5.0 * t])
    m = compute_metrics(_two_agent_log(5.0, crossing[None], np.array([[0.0, 5.0]]), np.array([np.pi / 2])),
                        names=AT_FAULT)
    for name in ("ttc_min", "critical_moments", "ttc_avg"):  # the same pair, the same numbers
        suffix = "_s" if name != "critical_moments" else ""
        np.testing.assert_allclose(m[f"{name}_at_fault{suffix}"], m[f"{name}{suffix}"], err_msg=name)
    assert m["critical_moments_at_fault"] > 0 and m["collision_at_fault"] == m["collision"] == 1.0
    # A follower at 12 m/s closes on the 5 m/s ego from 20 m behind: every measure but the at-fault ones sees it.
    follower = np.column_stack([-20.0 + 12.0 * t, np.zeros(30)])
    m = compute_metrics(_two_agent_log(5.0, follower[None], np.array([[12.0, 0.0]]), np.zeros(1)), names=AT_FAULT)
    assert m["collision"] == 1.0 and m["critical_moments"] > 0 and np.isfinite(m["ttc_min_s"])
    assert m["collision_at_fault"] == 0.0 and m["critical_moments_at_fault"] == 0
    assert m["ttc_min_at_fault_s"] == np.inf and np.isnan(m["ttc_avg_at_fault_s"])


def test_at_fault_pairs_follow_nuplans_cases() -> None:
    """Stopped ego: never; stopped agent: always (even behind); moving agent: unless behind (> 150 deg)."""
    from results.metrics import at_fault_pairs

    xy = np.array([[10.0, 0.0], [0.0, 5.0], [-10.0, 0.5], [-10.0, 0.0]])  # ahead, beside, behind, behind
    vel = np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [0.0, 0.0]])  # the last one stands
    agents = np.repeat(xy[:, None, :], 30, axis=1)
    moving = at_fault_pairs(_two_agent_log(1e-3, agents, vel, np.zeros(4)))  # the ego barely moves: stopped
    assert not moving.any()
    fault = at_fault_pairs(_two_agent_log(2.0, agents, vel, np.zeros(4)))[0]
    np.testing.assert_array_equal(fault, [True, True, False, True])
