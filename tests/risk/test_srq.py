"""Simplified reachability quantification: the closed-form reachable mass against Monte Carlo, and its pieces."""

from __future__ import annotations

import math

import numpy as np
import pytest

from risk.srq import SrqConfig, lateral_weight, reachable_mass, speed_limit_mps, unseen_intervals
from scenarios.visibility import rays_see

V_MAX, HORIZON = 10.0, 4.0  # [m/s], [s] the OACP defaults


@pytest.mark.parametrize(("s_m", "start_m", "end_m"), [
    (0.0, -40.0, 0.0),  # the whole reachable range is unseen up to the conflict point
    (0.0, -30.0, -5.0),  # the boundary 5 m before the conflict point
    (0.0, -44.0, -2.0),  # partly beyond v_max T (each case reaches >= 37 % of its set: 1 % is > 2 sigma)
    (3.0, -12.0, -1.0),  # a conflict point past the entry
    (0.0, -8.0, 6.0),  # an interval over the conflict point (only what lies before it can reach it)
])
def test_reachable_mass_matches_monte_carlo(s_m: float, start_m: float, end_m: float) -> None:
    rng = np.random.default_rng(0)
    n = 100_000
    u0 = rng.uniform(start_m, end_m, n)  # eq. 1: uniform initial position
    v = rng.uniform(0.0, V_MAX, n)  # uniform constant speed
    reaches = (u0 <= s_m) & (u0 + v * HORIZON >= s_m)  # at s within [0, T]
    monte_carlo = reaches.mean() * (end_m - start_m) * V_MAX  # fraction times the set's measure
    closed_form = float(reachable_mass(s_m, start_m, end_m, V_MAX, HORIZON))
    assert closed_form > 0
    np.testing.assert_allclose(closed_form, monte_carlo, rtol=0.01)


def test_reachable_mass_values_and_edge_cases() -> None:
    # 40 m unseen right up to the point: 40 * 10 - 40^2 / 8 = 200 m^2/s.
    np.testing.assert_allclose(reachable_mass(0.0, -40.0, 0.0, V_MAX, HORIZON), 200.0)
    assert reachable_mass(0.0, -60.0, -40.0, V_MAX, HORIZON) == 0.0  # too far to arrive within T
    assert reachable_mass(0.0, 1.0, 5.0, V_MAX, HORIZON) == 0.0  # downstream of the point
    # Additive over adjacent pieces (the planner sums segments instead of merged intervals).
    edges = np.linspace(-37.0, -2.0, 15)
    pieces = reachable_mass(0.0, edges[:-1], edges[1:], V_MAX, HORIZON).sum()
    np.testing.assert_allclose(pieces, reachable_mass(0.0, -37.0, -2.0, V_MAX, HORIZON), rtol=1e-12)
    # Monotone: the nearer the boundary to the conflict point, the more mass.
    ends = np.array([-30.0, -20.0, -10.0, -3.0, 0.0])
    assert np.all(np.diff(reachable_mass(0.0, -40.0, ends, V_MAX, HORIZON)) > 0)


def test_lateral_weight_is_the_normal_density_with_90_percent_in_the_lane() -> None:
    sigma = 3.75 / (2 * 1.645)
    np.testing.assert_allclose(lateral_weight(0.0, 3.75), 1 / (sigma * math.sqrt(2 * math.pi)))
    e = np.linspace(-3.75 / 2, 3.75 / 2, 20001)
    inside = np.trapezoid(lateral_weight(e, 3.75), e)
    np.testing.assert_allclose(inside, 0.90, atol=1e-4)


def test_speed_limit_mapping() -> None:
    config = SrqConfig()
    assert speed_limit_mps(0.0, config) == math.inf and speed_limit_mps(0.2, config) == math.inf
    assert speed_limit_mps(50.0, config) == 1.0 and speed_limit_mps(500.0, config) == 1.0
    np.testing.assert_allclose(speed_limit_mps(25.1, config), 3.5)  # half way between the thresholds
    with pytest.raises(ValueError, match="risk_low"):
        SrqConfig(risk_low=60.0)
    with pytest.raises(ValueError, match="phantom_max_speed_mps"):
        SrqConfig(phantom_max_speed_mps=float("nan"))


def test_rays_see_reads_the_field_of_view() -> None:
    offsets = -math.pi + 2 * math.pi * (np.arange(360) + 0.5) / 360
    distance = np.full(360, 50.0)
    distance[(offsets > -0.1) & (offsets < 0.1)] = 10.0  # something 10 m ahead blocks a narrow wedge
    points = np.array([[5.0, 0.0], [20.0, 0.0], [0.0, 30.0], [0.0, 60.0]])
    seen = rays_see(points, np.zeros(2), 0.0, offsets, distance, 50.0, 2 * math.pi)
    assert seen.tolist() == [True, False, True, False]  # in front of it, behind it, free, beyond range


def test_unseen_intervals_merge_within_a_piece_only() -> None:
    d = np.array([[4.0, 3.0], [3.0, 2.0], [2.0, 1.0], [1.0, 0.0], [4.0, 3.0], [3.0, 2.0]])
    unseen = np.array([True, True, False, True, True, True])
    piece = np.array([0, 0, 0, 0, 1, 1])
    assert unseen_intervals(d, unseen, piece) == [(-4.0, -2.0), (-1.0, 0.0), (-4.0, -2.0)]
