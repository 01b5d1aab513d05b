"""Bounded decoding: a scene beyond the stated physical limits is refused with the typed error naming the
element and the field, before anything allocates in proportion to the corrupt value."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from scenarios.limits import DEFAULT_LIMITS, SceneLimitError, check_limits
from scenarios.model import Tracks, TrafficSignals
from scenarios.womd import decode_scenario, encode_scenario, iter_scenarios, write_scenarios
from tests.scenarios.tiny import tiny_scenario


def _with_lane_point(x_m: float):
    scene = tiny_scenario()
    lanes = list(scene.road_map.lanes)
    xyz = lanes[1].xyz_m.copy()
    xyz[7, 0] = x_m
    lanes[1] = dataclasses.replace(lanes[1], xyz_m=xyz)
    return scene.replace(road_map=dataclasses.replace(scene.road_map, lanes=tuple(lanes)))


def test_a_huge_coordinate_is_the_typed_error_naming_the_field() -> None:
    scene = tiny_scenario()
    data = encode_scenario(_with_lane_point(1.2e7))  # two bit flips in a double can do this
    with pytest.raises(SceneLimitError, match=r"lane 2: xyz_m\[7\] x = 1.2e\+07 m beyond \|x\| <= 100000 m"):
        decode_scenario(data)
    scaled = scene.replace(road_map=dataclasses.replace(scene.road_map, lanes=tuple(
        dataclasses.replace(lane, xyz_m=lane.xyz_m * 1e9) for lane in scene.road_map.lanes)))
    with pytest.raises(SceneLimitError, match=r"SceneLimits\.max_abs_coord_m"):
        decode_scenario(encode_scenario(scaled))


def test_too_many_timestamps_are_refused_before_anything_is_allocated() -> None:
    scene = tiny_scenario()
    many = scene.replace(timestamps_s=np.arange(20_000) * 0.1, tracks=Tracks.empty(20_000),
                         signals=TrafficSignals.empty(20_000), tracks_to_predict=np.zeros(0, np.int64),
                         prediction_difficulty=np.zeros(0, np.int8), sdc_index=-1)
    with pytest.raises(SceneLimitError, match="20000 timestamps"):
        decode_scenario(encode_scenario(many))


def test_a_long_jump_inside_the_frame_is_refused_by_length_and_extent() -> None:
    with pytest.raises(SceneLimitError, match=r"lane 2: xyz_m is 100012 m long"):
        check_limits(_with_lane_point(5e4))  # inside |x| <= 1e5 but 50 km from its neighbours
    scene = tiny_scenario()
    xy = scene.tracks.xy_m.copy()
    xy[0, 2] = [5e4, 0.0]
    with pytest.raises(SceneLimitError, match=r"span 5\d{4} m in x"):
        check_limits(scene.replace(tracks=dataclasses.replace(scene.tracks, xy_m=xy)))


def test_a_fast_or_huge_valid_track_state_is_refused_naming_track_and_step() -> None:
    scene = tiny_scenario()
    vel = scene.tracks.vel_mps.copy()
    vel[0, 4] = [3e3, 0.0]
    with pytest.raises(SceneLimitError, match=r"track 7 step 4: speed \(vel_mps\) = 3000 m/s"):
        check_limits(scene.replace(tracks=dataclasses.replace(scene.tracks, vel_mps=vel)))
    length = scene.tracks.length_m.copy()
    length[1, 0] = 1e4  # an invalid state (track 8 is invalid at step 0): not a box anyone uses
    check_limits(scene.replace(tracks=dataclasses.replace(scene.tracks, length_m=length)))


def test_the_reader_names_file_record_and_field_and_keeps_the_typed_cause(tmp_path) -> None:
    path = tmp_path / "bad.tfrecord"
    write_scenarios(path, [tiny_scenario("good"), _with_lane_point(1.2e7)])
    with pytest.raises(ValueError, match=rf"{path}.*record 1.*lane 2: xyz_m\[7\] x") as info:
        list(iter_scenarios(path))
    assert isinstance(info.value.__cause__, SceneLimitError)


def test_real_scenes_are_far_inside_the_limits(womd_scenario) -> None:
    check_limits(womd_scenario)
    assert np.abs(womd_scenario.tracks.xy_m).max() < DEFAULT_LIMITS.max_abs_coord_m / 10


@pytest.mark.sumo
def test_convert_checks_the_limits_before_netconvert(tmp_path) -> None:
    from networks.convert import convert_scenario

    with pytest.raises(SceneLimitError, match="lane 2"):
        convert_scenario(_with_lane_point(1.2e7), tmp_path / "net", use_cache=False)
    assert not (tmp_path / "net").exists()


def test_too_many_signal_lanes_are_refused_before_their_table_is_made() -> None:
    scene = tiny_scenario()
    n = DEFAULT_LIMITS.max_signal_lanes + 1
    signals = TrafficSignals(lane_ids=np.arange(n), state=np.full((scene.num_steps, n), 4, np.int8),
                             reported=np.ones((scene.num_steps, n), bool), stop_point_m=np.zeros((n, 3)))
    with pytest.raises(SceneLimitError, match=f"{n} signal lanes"):
        decode_scenario(encode_scenario(scene.replace(signals=signals)))
