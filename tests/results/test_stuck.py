"""The stuck rate (issue 28 item 2): standing with a clear way, or ending far short of the nominal progress."""

from __future__ import annotations

import numpy as np

from results.episode import EpisodeLog
from results.metrics import MetricContext, compute_metrics
from results.stuck import SHORT_SHARE, STUCK_STAND_S, EgoReference

DT_S = 0.1
STEPS = 81
DESIRED_MPS = 10.0
REFERENCE = EgoReference(np.column_stack([np.arange(0.0, 200.0, 0.5), np.zeros(400)]), np.arange(0.0, 200.0, 0.5),
                         DESIRED_MPS)
NAMES = ("stuck", "stuck_standing_clear_s", "nominal_progress_m", "progress_share_nominal")


def _log(speed_mps: np.ndarray, agent_xy_m: np.ndarray | None = None, agent_vel_mps: np.ndarray | None = None,
         visible: bool = True) -> EpisodeLog:
    s = np.concatenate([[0.0], np.cumsum(speed_mps[:-1] * DT_S)])
    agents = 0 if agent_xy_m is None else 1
    xy = np.zeros((agents, STEPS, 2)) if agent_xy_m is None else np.repeat(agent_xy_m[None, None], STEPS, 1)
    vel = np.zeros((agents, STEPS, 2)) if agent_vel_mps is None else np.repeat(agent_vel_mps[None, None], STEPS, 1)
    return EpisodeLog(
        scenario_id="stuck", method="m", protocol="open_loop", seed=0, t_s=DT_S * np.arange(STEPS),
        ego_xy_m=np.column_stack([s, np.zeros(STEPS)]), ego_yaw_rad=np.zeros(STEPS),
        ego_vel_mps=np.column_stack([speed_mps, np.zeros(STEPS)]), ego_s_m=s, ego_length_m=4.5, ego_width_m=1.9,
        goal_s_m=150.0, agent_ids=np.arange(agents), agent_xy_m=xy, agent_yaw_rad=np.zeros((agents, STEPS)),
        agent_vel_mps=vel, agent_length_m=np.full(agents, 4.5), agent_width_m=np.full(agents, 1.9),
        agent_valid=np.ones((agents, STEPS), bool), agent_visible=np.full((agents, STEPS), visible),
        agent_hidden=np.zeros(agents, bool), planner_ok=np.ones(STEPS, bool), solve_time_s=np.zeros(STEPS),
        risk_at_ego=np.zeros(STEPS))


def _metrics(log: EpisodeLog) -> dict[str, float]:
    return compute_metrics(log, NAMES, context=MetricContext(log, reference=REFERENCE))


def test_a_driver_at_its_desired_speed_is_not_stuck():
    m = _metrics(_log(np.full(STEPS, DESIRED_MPS)))
    assert m["stuck"] == 0.0 and m["stuck_standing_clear_s"] == 0.0
    np.testing.assert_allclose(m["progress_share_nominal"], 1.0, rtol=1e-9)
    np.testing.assert_allclose(m["nominal_progress_m"], DESIRED_MPS * 8.0, rtol=1e-9)


def test_standing_with_nothing_in_the_way_is_stuck_and_waiting_for_a_crossing_car_is_not():
    speed = np.where(np.arange(STEPS) < 30, DESIRED_MPS, 0.0)  # stops after 3 s, stands 5 s
    alone = _metrics(_log(speed))
    assert alone["stuck"] == 1.0 and alone["stuck_standing_clear_s"] >= STUCK_STAND_S
    # a car standing in the path 10 m ahead, seen: waiting is right (the short rule aside)
    blocked = _metrics(_log(speed, agent_xy_m=np.array([40.0, 0.0]), agent_vel_mps=np.zeros(2)))
    assert blocked["stuck_standing_clear_s"] == 0.0
    # the same car unseen does not justify standing
    unseen = _metrics(_log(speed, agent_xy_m=np.array([40.0, 0.0]), agent_vel_mps=np.zeros(2), visible=False))
    assert unseen["stuck_standing_clear_s"] >= STUCK_STAND_S
    # a car 20 m to the side crossing towards the path at 10 m/s enters the corridor within 3 s
    crossing = _metrics(_log(speed, agent_xy_m=np.array([40.0, -20.0]), agent_vel_mps=np.array([0.0, 10.0])))
    assert crossing["stuck_standing_clear_s"] == 0.0


def test_ending_under_half_the_nominal_progress_is_stuck_even_while_moving():
    slow = _metrics(_log(np.full(STEPS, 0.35 * DESIRED_MPS)))  # nominal accelerates from 3.5 m/s
    assert slow["stuck_standing_clear_s"] == 0.0
    assert slow["progress_share_nominal"] < SHORT_SHARE and slow["stuck"] == 1.0
    assert _metrics(_log(np.full(STEPS, 0.6 * DESIRED_MPS)))["stuck"] == 0.0


def test_without_a_reference_the_stuck_metrics_are_nan():
    values = compute_metrics(_log(np.zeros(STEPS)), NAMES)
    assert all(np.isnan(v) for v in values.values())
