"""Logged tracks matched to SUMO routes on a hand-built crossing: a route, a track off the map, a broken one."""

from __future__ import annotations

import numpy as np
import pytest

from networks.convert import convert_scenario
from scenarios.model import Lane
from tests.networks.synthetic_maps import line, scene, vehicle_tracks

pytestmark = pytest.mark.sumo


def crossing_lanes() -> tuple[Lane, ...]:
    """West->east (1, 2, 3) and south->north (4, 5, 6) roads crossing at the origin; 2 and 5 are connectors."""
    return (Lane(1, line((-50, 0), (-10, 0)), exit_lanes=np.array([2])),
            Lane(2, line((-10, 0), (10, 0)), entry_lanes=np.array([1]), exit_lanes=np.array([3])),
            Lane(3, line((10, 0), (50, 0)), entry_lanes=np.array([2])),
            Lane(4, line((0, -50), (0, -10)), exit_lanes=np.array([5])),
            Lane(5, line((0, -10), (0, 10)), entry_lanes=np.array([4]), exit_lanes=np.array([6])),
            Lane(6, line((0, 10), (0, 50)), entry_lanes=np.array([5])))


def test_tracks_match_routes_or_say_why_not(tmp_path):
    through = line((-48, 0.3), (48, 0.3))  # west to east, 0.3 m off the centre line
    parking = line((-40, 30), (-20, 30))  # 30 m from every lane
    turn = np.vstack([line((-48, 0), (0, 0)), line((0, 0), (0, 48))[1:]])  # a left turn the map does not have
    tracks = vehicle_tracks([through, parking, turn], speed_mps=11.0)
    net = convert_scenario(scene(crossing_lanes(), tracks), tmp_path, use_cache=False)
    report = net.report
    assert report.num_tracks == 2 and report.num_tracks_off_map == 1 and report.num_tracks_matched == 1
    assert report.track_routes == {"100": ("e1", "e3")}
    first, last = report.track_spans["100"]
    assert first == 0 and last >= 80
    by_id = {t["track_id"]: t for t in report.tracks_unmatched}
    assert by_id[101]["status"] == "off_map" and "no lane" in by_id[101]["reason"]
    assert by_id[102]["status"] == "unmatched"
    assert "no SUMO route" in by_id[102]["reason"] and "e4->e6" in by_id[102]["reason"]
    assert not report.accepted and any("tracks_matched_frac 0.500" in r for r in report.reasons)
