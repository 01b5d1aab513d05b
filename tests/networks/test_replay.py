"""The replay check on a hand-built crossing: logged vehicles driven by SUMO on their matched routes."""

from __future__ import annotations

import pytest

from networks.convert import convert_scenario
from networks.replay import replay_check
from tests.networks.synthetic_maps import line, scene, vehicle_tracks
from tests.networks.test_trackmatch import crossing_lanes

pytestmark = pytest.mark.sumo


def test_replay_of_a_matched_track_follows_the_log(tmp_path):
    tracks = vehicle_tracks([line((-48, 0), (48, 0)), line((0, -48), (0, 48))], speed_mps=9.0,
                            start_steps=[0, 60])  # the second crosses after the first has left
    sc = scene(crossing_lanes(), tracks)
    net = convert_scenario(sc, tmp_path, use_cache=False)
    assert net.report.num_tracks_matched == 2
    replay = replay_check(sc, net)
    assert replay.num_vehicles == 2 and replay.num_inserted == 2 and replay.num_insertion_failures == 0
    assert replay.num_collisions == 0 and replay.num_teleports == 0 and replay.num_blocked == 0
    assert replay.pos_err_max_m <= 0.3
    ruled = replay_check(sc, net, follow_rules=True)
    assert ruled.follow_rules and ruled.pos_err_max_m <= 0.5


def test_replay_reports_a_collision_the_log_does_not_have(tmp_path):
    # both vehicles reach the crossing at the same moment: in the log they pass (these are points);
    # in SUMO their boxes meet, and with the rules off nothing stops them
    tracks = vehicle_tracks([line((-48, 0), (48, 0)), line((0, -48), (0, 48))], speed_mps=9.0)
    sc = scene(crossing_lanes(), tracks)
    net = convert_scenario(sc, tmp_path, use_cache=False)
    replay = replay_check(sc, net)
    assert replay.num_collisions >= 1
    assert {replay.collisions[0]["collider"], replay.collisions[0]["victim"]} == {100, 101}


def test_a_network_less_conversion_cannot_be_replayed(tmp_path):
    net = convert_scenario(scene(()), tmp_path, use_cache=False)
    with pytest.raises(ValueError, match="no network"):
        replay_check(scene(()), net)
