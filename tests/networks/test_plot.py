"""The conversion picture: WOMD and SUMO lanes coloured by deviation, also for a map without a network."""

from __future__ import annotations

import pytest

from networks.convert import convert_scenario
from networks.plot import plot_conversion
from tests.networks.synthetic_maps import scene, u_turn_lanes

pytestmark = pytest.mark.sumo

PNG = b"\x89PNG\r\n\x1a\n"


def test_picture_of_a_conversion(tmp_path):
    sc = scene(u_turn_lanes())
    net = convert_scenario(sc, tmp_path / "net", use_cache=False)
    out = plot_conversion(sc, net.net_path, net.report, tmp_path / "pics" / "fig.png", dpi=40)
    assert out.read_bytes()[:8] == PNG


def test_picture_of_a_map_without_a_network(tmp_path):
    sc = scene(())
    net = convert_scenario(sc, tmp_path / "net", use_cache=False)
    assert net.net_path is None
    out = plot_conversion(sc, None, net.report, tmp_path / "fig.png", dpi=40)
    assert out.read_bytes()[:8] == PNG
