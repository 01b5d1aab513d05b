"""Conversions of the real record, synthetic scenes and bad maps, checked against their reports."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from networks.cache import MEASURED_DIR
from networks.convert import ConversionError, ConvertOptions, convert_scenario
from networks.frames import read_net_offset
from networks.lanemap import LaneMap
from scenarios.model import Lane, RoadMap, Scenario, Tracks, TrafficSignals

pytestmark = pytest.mark.sumo


def _scene(lanes: tuple[Lane, ...], scenario_id: str = "bad-map") -> Scenario:
    return Scenario(scenario_id=scenario_id, timestamps_s=np.arange(11) * 0.1, current_index=0,
                    tracks=Tracks.empty(11), sdc_index=-1, road_map=RoadMap(lanes=lanes),
                    signals=TrafficSignals.empty(11))


def _line(p0, p1, z0=0.0, z1=None, spacing_m=0.5) -> np.ndarray:
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    n = int(np.ceil(np.linalg.norm(p1 - p0) / spacing_m)) + 1
    t = np.linspace(0.0, 1.0, n)[:, None]
    z = np.linspace(z0, z0 if z1 is None else z1, n)[:, None]
    return np.hstack([p0 + t * (p1 - p0), z])


def test_real_record_meets_the_fidelity_thresholds(womd_net, womd_scenario):
    report = womd_net.report
    assert report.accepted, report.reasons
    assert report.lane_shape_dev_mean_m <= 0.25
    assert report.lane_shape_dev_max_m <= 1.0
    assert report.links_preserved_frac >= 0.95
    assert report.tracks_matched_frac >= 0.8
    assert report.num_lanes_converted == len(womd_scenario.road_map.lanes) - 1
    assert report.lanes_dropped == ({"lane_id": 529, "reason": "single_point"},)
    written = json.loads((womd_net.net_path.parent / "report.json").read_text())
    assert written["links_preserved_frac"] == pytest.approx(report.links_preserved_frac)
    assert written["netconvert_options"] == list(ConvertOptions().netconvert_args())
    assert womd_net.sumocfg_path.is_file()


def test_signalised_intersection_is_one_junction_with_its_light(womd_net, womd_scenario):
    signal_lanes = [int(i) for i in womd_scenario.signals.lane_ids]
    junctions = {womd_net.lane_map.to_sumo(i).edge_id.split("_")[0] for i in signal_lanes}
    assert len(junctions) == 1
    junction = junctions.pop().lstrip(":")
    root = ET.parse(womd_net.net_path).getroot()
    node = root.find(f"junction[@id='{junction}']")
    assert node.get("type") == "traffic_light"
    logic = root.find(f"tlLogic[@id='{junction}']")
    assert logic is not None and len(logic.findall("phase")) >= 1
    assert womd_net.report.num_traffic_lights == 1
    # the left turn 204 -> 431 -> 454 is logged as ARROW_STOP / UNKNOWN: red in every phase
    approach = womd_net.lane_map.to_sumo(204)
    exit_lane = womd_net.lane_map.to_sumo(454)
    conn = root.find(f"connection[@from='{approach.edge_id}'][@fromLane='{approach.lane_index}']"
                     f"[@to='{exit_lane.edge_id}'][@toLane='{exit_lane.lane_index}']")
    link_index = int(conn.get("linkIndex"))
    assert {phase.get("state")[link_index] for phase in logic.findall("phase")} == {"r"}
    assert womd_net.report.signal_program_source == "mixed"  # the log has UNKNOWN steps
    # the approach from the west is one six-lane edge
    edges = {womd_net.lane_map.to_sumo(i).edge_id for i in (204, 205, 206, 207, 208, 436)}
    assert len(edges) == 1
    assert [womd_net.lane_map.to_sumo(i).lane_index for i in (208, 207, 206, 205, 204, 436)] == list(range(6))


def test_lane_map_round_trip(womd_net):
    lane_map = LaneMap.read(womd_net.net_path.parent / "lane_map.json")
    assert lane_map.to_dict() == womd_net.lane_map.to_dict()
    for womd_id in lane_map.womd_to_sumo:
        ref = lane_map.to_sumo(womd_id)
        assert womd_id in [w for w, _ in lane_map.to_womd(ref.lane_id)]
        if not ref.edge_id.startswith(":"):
            assert ref.offset_m == pytest.approx(0.0, abs=0.5)  # lanes start where WOMD lanes do
    with pytest.raises(KeyError, match="529"):
        lane_map.to_sumo(529)


def test_cache_hit_skips_netconvert(womd_net, womd_scenario, network_cache_dir, tmp_path):
    entries = [p for p in network_cache_dir.iterdir() if not p.name.startswith(".") and p.name != MEASURED_DIR]
    assert len(entries) == 1
    assert len(list((network_cache_dir / MEASURED_DIR).glob("*.pkl"))) == 1  # the network's measurement beside it
    cached_net = entries[0] / "net.net.xml"
    mtime = cached_net.stat().st_mtime_ns
    again = convert_scenario(womd_scenario, tmp_path, cache_dir=network_cache_dir)
    assert again.from_cache and not womd_net.from_cache
    assert cached_net.stat().st_mtime_ns == mtime
    assert again.report.to_dict() == womd_net.report.to_dict()
    assert (tmp_path / "net.net.xml").read_bytes() == cached_net.read_bytes()


def test_normalised_offset_is_read_back_and_applied(womd_scenario, network_cache_dir, tmp_path):
    net = convert_scenario(womd_scenario, tmp_path, ConvertOptions(disable_offset_normalization=False),
                           cache_dir=network_cache_dir)
    offset = read_net_offset(net.net_path)
    np.testing.assert_allclose(net.offset_xy_m, offset)
    assert np.all(np.abs(offset) > 1000.0)  # the record lies near (-7800, -6700)
    assert net.report.accepted, net.report.reasons
    assert net.report.lane_shape_dev_max_m <= 1.0


def test_synthetic_families_convert(tmp_path):
    synthetic = pytest.importorskip("scenarios.synthetic")
    for family in synthetic.FAMILIES:
        scene = synthetic.build_map(family, 0)
        net = convert_scenario(scene, tmp_path / family, use_cache=False)
        assert net.report.accepted, (family, net.report.reasons)
        assert net.report.num_junctions >= 1, family
        assert net.report.links_preserved_frac == 1.0, family


def test_map_without_lanes_is_rejected(tmp_path):
    net = convert_scenario(_scene(()), tmp_path, use_cache=False)
    assert not net.report.accepted
    assert net.net_path is None
    assert "no lane" in net.report.reasons[0]
    assert json.loads((tmp_path / "report.json").read_text())["accepted"] is False


def test_single_point_lane_is_a_listed_loss(tmp_path):
    lanes = (Lane(1, _line((0, 0), (40, 0)), exit_lanes=np.array([2])),
             Lane(2, np.array([[40.0, 0.0, 0.0]]), entry_lanes=np.array([1])))
    net = convert_scenario(_scene(lanes), tmp_path, use_cache=False)
    assert {"lane_id": 2, "reason": "single_point"} in net.report.lanes_dropped
    assert net.report.num_lanes_converted == 1
    assert net.report.links_preserved_frac == 0.0  # the only link led to the dropped lane
    assert not net.report.accepted


def test_overpass_is_kept_apart(tmp_path):
    lanes = (Lane(1, _line((-40, 0), (40, 0))), Lane(2, _line((0, -40), (0, 40), z0=6.0)))
    net = convert_scenario(_scene(lanes), tmp_path, use_cache=False)
    assert net.report.accepted, net.report.reasons
    assert net.report.num_junctions == 0
    assert any("different heights" in w for w in net.report.warnings)


def test_unlinked_same_level_crossing_is_reported(tmp_path):
    lanes = (Lane(1, _line((-40, 0), (40, 0))), Lane(2, _line((0, -40), (0, 40))))
    net = convert_scenario(_scene(lanes), tmp_path, use_cache=False)
    assert any("same height outside any junction" in w for w in net.report.warnings)


def test_crossing_connectors_form_one_junction(tmp_path):
    # west->east and south->north roads meeting in a crossing: the crossing lanes become connectors
    lanes = (Lane(1, _line((-50, 0), (-10, 0)), exit_lanes=np.array([2])),
             Lane(2, _line((-10, 0), (10, 0)), entry_lanes=np.array([1]), exit_lanes=np.array([3])),
             Lane(3, _line((10, 0), (50, 0)), entry_lanes=np.array([2])),
             Lane(4, _line((0, -50), (0, -10)), exit_lanes=np.array([5])),
             Lane(5, _line((0, -10), (0, 10)), entry_lanes=np.array([4]), exit_lanes=np.array([6])),
             Lane(6, _line((0, 10), (0, 50)), entry_lanes=np.array([5])))
    net = convert_scenario(_scene(lanes), tmp_path, use_cache=False)
    assert net.report.accepted, net.report.reasons
    assert net.report.num_junctions == 1
    assert net.lane_map.to_sumo(2).edge_id.startswith(":J0")
    assert net.lane_map.to_sumo(5).edge_id.startswith(":J0")
    assert net.report.links_preserved_frac == 1.0


def test_netconvert_failure_carries_its_stderr(womd_scenario, tmp_path):
    options = ConvertOptions(extra_netconvert_args=("--no-such-option", "1"))
    with pytest.raises(ConversionError, match="no-such-option"):
        convert_scenario(womd_scenario, tmp_path, options, use_cache=False)


def test_duplicate_points_keep_neighbour_indices_in_range(tmp_path) -> None:
    """A lane with a repeated point is cleaned; its neighbour index ranges follow the kept points."""
    from scenarios.model import Lane, LaneNeighbor, RoadMap, Scenario, Tracks, TrafficSignals

    n = 41
    left = np.column_stack([np.linspace(0.0, 20.0, n), np.full(n, 3.5), np.zeros(n)])
    right = np.column_stack([np.linspace(0.0, 20.0, n), np.zeros(n), np.zeros(n)])
    right = np.insert(right, 10, right[10], axis=0)  # one repeated point: 42 points
    lanes = (Lane(1, right, right_neighbors=(), left_neighbors=(LaneNeighbor(2, 0, n, 0, n - 1),)),
             Lane(2, left, right_neighbors=(LaneNeighbor(1, 0, n - 1, 0, n),)))
    scene = Scenario(scenario_id="dup", timestamps_s=np.arange(3) * 0.1, current_index=0,
                     tracks=Tracks.empty(3), sdc_index=-1, road_map=RoadMap(lanes=lanes),
                     signals=TrafficSignals.empty(3))
    net = convert_scenario(scene, tmp_path / "dup", cache_dir=tmp_path / "cache")
    assert net.net_path is not None and net.report.lanes_dropped == ()


def test_a_single_point_lane_between_two_lanes_is_bridged(tmp_path):
    lanes = (Lane(1, _line((0, 0), (40, 0)), exit_lanes=np.array([2])),
             Lane(2, np.array([[40.0, 0.0, 0.0]]), entry_lanes=np.array([1]), exit_lanes=np.array([3])),
             Lane(3, _line((40, 0), (80, 0)), entry_lanes=np.array([2])))
    net = convert_scenario(_scene(lanes), tmp_path, use_cache=False)
    assert {"lane_id": 2, "reason": "single_point"} in net.report.lanes_dropped
    assert net.report.links_preserved_frac == 1.0 and net.report.links_lost == ()
    assert net.report.accepted, net.report.reasons
