"""A network's measurement (lane map and fidelity report) kept in the network cache: a second conversion of the
same scene reads it and gives the same report, lane map and files; another scene on the same map (other tracks)
is measured anew."""

from __future__ import annotations

import json

import numpy as np
import pytest

import networks.convert as convert
from networks.cache import MEASURED_DIR
from networks.convert import convert_scenario
from tests.networks.synthetic_maps import line, scene, u_turn_lanes, vehicle_tracks

pytestmark = pytest.mark.sumo


def _measure_calls(monkeypatch) -> list[str]:
    calls: list[str] = []
    real = convert.measure

    def counted(scenario, *args, **kwargs):
        calls.append(scenario.scenario_id)
        return real(scenario, *args, **kwargs)

    monkeypatch.setattr(convert, "measure", counted)
    return calls


def test_a_kept_measurement_gives_the_same_report_and_another_scene_is_measured_anew(tmp_path, monkeypatch):
    calls = _measure_calls(monkeypatch)
    tracks = vehicle_tracks([line((-60, -1.75), (60, -1.75))])
    first_scene = scene(u_turn_lanes(), tracks, scenario_id="measured")
    first = convert_scenario(first_scene, tmp_path / "a", cache_dir=tmp_path / "cache")
    again = convert_scenario(first_scene, tmp_path / "b", cache_dir=tmp_path / "cache")
    assert calls == ["measured"] and again.from_cache  # the second conversion measured nothing
    assert len(list((tmp_path / "cache" / MEASURED_DIR).glob("*.pkl"))) == 1
    assert again.report == first.report and again.lane_map.to_dict() == first.lane_map.to_dict()
    assert again.report.num_tracks == 1  # the track was measured (its route is in the report)
    for name in ("report.json", "lane_map.json", "net.net.xml"):
        assert (tmp_path / "b" / name).read_bytes() == (tmp_path / "a" / name).read_bytes()
    assert json.loads((tmp_path / "b" / "report.json").read_text())["track_routes"]
    # the same map with the track moved by a millimetre: its own measurement
    moved = vehicle_tracks([line((-60, -1.749), (60, -1.749))])
    convert_scenario(scene(u_turn_lanes(), moved, scenario_id="measured"), tmp_path / "c",
                     cache_dir=tmp_path / "cache")
    assert calls == ["measured", "measured"]
    # a broken kept file is measured again, not trusted
    for path in (tmp_path / "cache" / MEASURED_DIR).glob("*.pkl"):
        path.write_bytes(b"not a pickle")
    third = convert_scenario(first_scene, tmp_path / "d", cache_dir=tmp_path / "cache")
    assert len(calls) == 3 and third.report == first.report
    assert not np.isnan(third.report.lane_shape_dev_mean_m)


def test_use_cache_false_measures_and_keeps_nothing(tmp_path, monkeypatch):
    calls = _measure_calls(monkeypatch)
    scenario = scene(u_turn_lanes(), scenario_id="uncached")
    for out in ("a", "b"):
        convert_scenario(scenario, tmp_path / out, cache_dir=tmp_path / "cache", use_cache=False)
    assert calls == ["uncached", "uncached"] and not (tmp_path / "cache" / MEASURED_DIR).exists()
