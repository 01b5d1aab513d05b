"""Internal lanes follow the WOMD connector shapes, also where netconvert's own junction outline cuts them."""

from __future__ import annotations

import numpy as np
import pytest

from networks.convert import ConvertOptions, convert_scenario
from scenarios.model import Lane
from tests.networks.synthetic_maps import line, scene, u_turn_lanes

pytestmark = pytest.mark.sumo


def test_u_turn_shape_is_cut_by_netconverts_outline_and_kept_with_a_tiny_one(tmp_path):
    plain = convert_scenario(scene(u_turn_lanes()), tmp_path / "plain",
                             ConvertOptions(tiny_outline_where_cut=False), use_cache=False)
    rows = {r["womd_id"]: r for r in plain.report.lanes}
    assert rows[3]["dev_max_m"] > 1.0  # netconvert cut the U-turn at its junction border
    assert any("Custom shape has distance" in w for w in plain.report.warnings)
    assert not plain.report.accepted

    fixed = convert_scenario(scene(u_turn_lanes()), tmp_path / "fixed", use_cache=False)  # predicted: one pass
    rows = {r["womd_id"]: r for r in fixed.report.lanes}
    assert fixed.report.tiny_outline_junctions == ("J0",)
    assert rows[3]["kind"] == "connector" and rows[3]["sumo_lanes"][0].startswith(":J0")
    assert rows[3]["dev_max_m"] <= 0.01
    assert rows[3]["sumo_to_womd_max_m"] <= 0.01
    assert fixed.report.accepted, fixed.report.reasons
    assert not any("Custom shape" in w for w in fixed.report.warnings)
    assert fixed.report.links_preserved_frac == 1.0


def test_a_cut_that_was_not_predicted_is_fixed_by_a_second_pass(tmp_path, monkeypatch):
    from networks import convert

    monkeypatch.setattr(convert, "turning_back_junctions", lambda connections: set())
    net = convert_scenario(scene(u_turn_lanes()), tmp_path, use_cache=False)
    assert net.report.tiny_outline_junctions == ("J0",)
    assert net.report.lane_shape_dev_max_m <= 0.01


def test_a_tiny_node_outline_lies_off_a_lane_that_passes_its_centre(tmp_path):
    # three lanes end side by side; the middle one (a bike lane with no links) runs 3 m further,
    # through the node's centre: an outline there would cut it
    lanes = (Lane(1, line((-40, 0), (0, 0)), exit_lanes=np.array([4])),
             Lane(2, line((-40, 3.0), (3.0, 3.0)), lane_type=3),
             Lane(3, line((-40, 6.0), (0, 6.0)), exit_lanes=np.array([5])),
             Lane(4, line((0, 0), (40, 0)), entry_lanes=np.array([1])),
             Lane(5, line((0, 6.0), (40, 6.0)), entry_lanes=np.array([3])))
    net = convert_scenario(scene(lanes), tmp_path, use_cache=False)
    rows = {r["womd_id"]: r for r in net.report.lanes}
    assert rows[2]["dev_max_m"] <= 0.01, rows[2]
    assert net.report.lane_shape_dev_max_m <= 0.05
