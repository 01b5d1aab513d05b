"""Every real WOMD scene in ../shared converts faithfully under the default (unloosened) thresholds."""

from __future__ import annotations

import pytest

from networks.fidelity import FidelityThresholds

pytestmark = [pytest.mark.sumo, pytest.mark.shared]

REAL_IDS = ("637f20cafde22ff8", "2a1e44d405a6833f", "8a346109094cd5aa")


def test_the_thresholds_are_not_loosened():
    t = FidelityThresholds()
    assert (t.max_dev_mean_m, t.max_dev_max_m, t.min_links_preserved_frac, t.min_tracks_matched_frac) == \
        (0.25, 1.0, 0.95, 0.8)


@pytest.mark.parametrize("scenario_id", REAL_IDS)
def test_real_scene_is_accepted(real_nets, scenario_id):
    scenario, net = real_nets[scenario_id]
    report = net.report
    assert report.accepted, report.reasons
    assert report.lane_shape_dev_mean_m <= 0.25
    assert report.lane_shape_dev_max_m <= 1.0
    assert report.links_preserved_frac >= 0.95
    assert report.tracks_matched_frac >= 0.9  # "where the road allows it": tracks off the lane map apart
    assert report.num_tracks + report.num_tracks_off_map >= 30
    assert report.num_lanes_converted >= 0.98 * len(scenario.road_map.lanes)


@pytest.mark.parametrize("scenario_id", REAL_IDS)
def test_every_lane_internal_lanes_included_follows_the_data(real_nets, scenario_id):
    _, net = real_nets[scenario_id]
    rows = net.report.lanes
    assert len(rows) == net.report.num_lanes_converted
    assert [r["dev_max_m"] for r in rows] == sorted((r["dev_max_m"] for r in rows), reverse=True)
    connectors = [r for r in rows if r["kind"] == "connector"]
    assert len(connectors) >= 40
    assert all(r["sumo_lanes"] and all(lane.startswith(":") for lane in r["sumo_lanes"]) for r in connectors)
    assert max(r["dev_max_m"] for r in connectors) <= 1.0
    assert max(r["sumo_to_womd_max_m"] for r in rows) <= 1.0  # no SUMO lane strays from its WOMD lanes


def test_u_turns_in_a_wide_junction_keep_their_womd_shape(real_nets):
    """2a1e44d405a6833f: netconvert's junction border cut its U-turn and loop shapes (13.5 m off before)."""
    _, net = real_nets["2a1e44d405a6833f"]
    assert net.report.tiny_outline_junctions  # the junctions that needed their own outline
    by_id = {r["womd_id"]: r for r in net.report.lanes}
    for lane_id in (276, 347, 328, 355, 192):  # the connectors of the U-turns and the loop
        assert by_id[lane_id]["dev_max_m"] <= 0.5, by_id[lane_id]
    assert not any("Custom shape" in w for w in net.report.warnings)


def test_lost_links_and_tracks_come_with_reasons(real_nets):
    for _, net in real_nets.values():
        report = net.report
        assert len(report.links_lost) == report.num_links - report.num_links_preserved
        assert all(link["reason"] for link in report.links_lost)
        unmatched = [t for t in report.tracks_unmatched if t["status"] == "unmatched"]
        assert len(unmatched) == report.num_tracks - report.num_tracks_matched
        assert all(t["reason"] for t in report.tracks_unmatched)
        assert sum(t["status"] == "off_map" for t in report.tracks_unmatched) == report.num_tracks_off_map
        assert len(report.track_routes) == report.num_tracks_matched


def test_single_point_lanes_at_the_crop_are_the_only_losses_of_the_big_scene(real_nets):
    _, net = real_nets["8a346109094cd5aa"]
    assert {d["reason"] for d in net.report.lanes_dropped} == {"single_point"}
    assert all("single_point" in link["reason"] for link in net.report.links_lost)


def test_replay_check_on_a_real_scene(real_nets):
    from networks.replay import replay_check

    scenario, net = real_nets["2a1e44d405a6833f"]
    replay = replay_check(scenario, net)
    assert replay.num_vehicles == net.report.num_tracks_matched
    assert replay.num_insertion_failures == 0
    assert replay.num_teleports == 0
    assert replay.num_collisions <= 3
    assert replay.pos_err_median_m <= 1.0
    assert replay.pos_err_max_m <= 6.0
    assert (net.net_path.parent / "replay.rou.xml").is_file()  # to replay it in sumo-gui
    assert replay.to_dict()["num_insertion_failures"] == 0


def test_losses_are_counted_by_reason(real_nets):
    for _, net in real_nets.values():
        counts = net.report.loss_counts
        assert sum(counts["lanes_dropped"].values()) == len(net.report.lanes_dropped)
        assert sum(counts["links_lost"].values()) == len(net.report.links_lost)
        assert sum(counts["tracks"].values()) == len(net.report.tracks_unmatched)
    assert real_nets["2a1e44d405a6833f"][1].report.loss_counts["tracks"] == {"off_map": 4}


def test_the_replay_is_quiet_and_its_sumocfg_loads_what_it_replayed(real_nets, capfd):
    import re
    import subprocess

    from networks.convert import sumo_binary
    from networks.replay import replay_check

    scenario, net = real_nets["637f20cafde22ff8"]
    capfd.readouterr()
    replay = replay_check(scenario, net)
    captured = capfd.readouterr()  # file descriptors: SUMO's own output included
    assert "is not known" not in captured.err + captured.out and "Retrying" not in captured.err + captured.out
    config = (net.net_path.parent / "net.sumocfg").read_text()
    assert 'route-files value="replay.rou.xml"' in config and 'time-to-teleport value="-1"' in config
    done = subprocess.run([sumo_binary("sumo"), "-c", "net.sumocfg", "--duration-log.statistics", "true"],
                          cwd=net.net_path.parent, capture_output=True, text=True, timeout=120, check=True)
    inserted = int(re.search(r"Inserted: (\d+)", done.stdout).group(1))
    teleports = int(re.search(r"Teleports: (\d+)", done.stdout).group(1))
    assert inserted == replay.num_inserted and teleports == replay.num_teleports == 0
