"""Round trips of the WOMD <-> SUMO frame conversions (pure numpy)."""

from __future__ import annotations

import numpy as np
import pytest

from networks import frames
from networks.frames import NetFrame


def test_angle_conventions_at_the_cardinal_directions():
    yaw = np.array([0.0, np.pi / 2, np.pi, -np.pi / 2])  # east, north, west, south
    np.testing.assert_allclose(frames.womd_yaw_to_sumo_angle_deg(yaw), [90.0, 0.0, 270.0, 180.0], atol=1e-12)
    np.testing.assert_allclose(frames.sumo_angle_deg_to_womd_yaw([90.0, 0.0, 270.0, 180.0]),
                               [0.0, np.pi / 2, -np.pi, -np.pi / 2], atol=1e-12)


def test_angle_round_trip():
    yaw = np.random.default_rng(0).uniform(-np.pi, np.pi, 1000)
    back = frames.sumo_angle_deg_to_womd_yaw(frames.womd_yaw_to_sumo_angle_deg(yaw))
    np.testing.assert_allclose(frames.wrap_angle_rad(back - yaw), 0.0, atol=1e-12)
    angle = frames.womd_yaw_to_sumo_angle_deg(yaw)
    assert np.all((angle >= 0) & (angle < 360))


def test_pose_round_trip_with_offset():
    rng = np.random.default_rng(1)
    frame = NetFrame(np.array([7885.9, 6785.1]))
    centre = rng.uniform(-8000, -6000, (50, 2))
    yaw = rng.uniform(-np.pi, np.pi, 50)
    length = rng.uniform(3.0, 12.0, 50)
    front, angle = frame.womd_box_to_sumo_pose(centre, yaw, length)
    np.testing.assert_allclose(np.linalg.norm(front - frame.womd_to_sumo_xy(centre), axis=1), length / 2)
    back_centre, back_yaw = frame.sumo_pose_to_womd_box(front, angle, length)
    np.testing.assert_allclose(back_centre, centre, atol=1e-9)
    np.testing.assert_allclose(frames.wrap_angle_rad(back_yaw - yaw), 0.0, atol=1e-12)


def test_front_bumper_is_ahead_of_the_centre():
    front = frames.centre_to_front_bumper(np.array([[0.0, 0.0]]), np.array([np.pi / 2]), np.array([4.0]))
    np.testing.assert_allclose(front, [[0.0, 2.0]], atol=1e-12)


def test_velocity_from_sumo_speed_and_angle():
    np.testing.assert_allclose(frames.sumo_velocity_to_womd(np.array([10.0, 5.0]), np.array([0.0, 90.0])),
                               [[0.0, 10.0], [5.0, 0.0]], atol=1e-12)


def test_read_net_offset(tmp_path):
    path = tmp_path / "x.net.xml"
    path.write_text('<net><location netOffset="12.50,-3.25" convBoundary="0,0,1,1"/><edge id="a"/></net>')
    np.testing.assert_allclose(frames.read_net_offset(path), [12.5, -3.25])
    (tmp_path / "bad.net.xml").write_text("<net><edge id='a'/></net>")
    with pytest.raises(ValueError, match="no <location>"):
        frames.read_net_offset(tmp_path / "bad.net.xml")


def test_bad_offset_is_rejected():
    with pytest.raises(ValueError, match="offset_xy_m"):
        NetFrame(np.array([1.0, np.nan]))
