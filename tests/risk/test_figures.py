"""figure-risk: the predicted field keeps the anchors' peak where they are; the figure is written."""

from __future__ import annotations

import numpy as np

from risk.figures import predicted_field, risk_figure
from risk.labels import ground_truth_risk
from tests.scenarios.crossroads import crossroads_scenario


def test_predicted_field_and_figure(tmp_path):
    scene = crossroads_scenario()
    truth = ground_truth_risk(scene, 0, slice(0, 41)).time_indexed
    anchors = np.column_stack([np.linspace(-15.0, 25.0, 20), np.zeros(20)])  # (N, 2) along the ego's road
    risk = np.where(np.abs(anchors[:, 0] - 20.0) < 3.0, 0.05, 0.005)  # a small bump where the hidden car crosses
    field = predicted_field(anchors, risk, truth)
    assert field.shape == truth.grid.shape
    np.testing.assert_allclose(field.max(), risk.max())
    peak = np.unravel_index(np.argmax(field), field.shape)  # (row, col)
    peak_xy = truth.grid.origin_xy_m + (np.array([peak[1], peak[0]]) + 0.5) * truth.grid.resolution_m
    assert abs(peak_xy[0] - 20.0) < 4.0 and abs(peak_xy[1]) < 2.0
    s_m, t_s = np.arange(0.0, 40.0), 0.1 * np.arange(1, 41)
    out = risk_figure(tmp_path / "fig.png", s_m, t_s, np.full((40, 40), 0.02), truth, 20, anchors, risk,
                      scene.tracks.xy_m[0, 0], [lane.xy_m for lane in scene.road_map.lanes],
                      [o.polygon_m for o in scene.road_map.occluders], scene.tracks.xy_m[1:, 0], title="test",
                      horizon_s=2.0)
    import matplotlib.image

    image = matplotlib.image.imread(out)
    assert image.shape[0] > 300 and image.shape[1] > 1000
    assert image[..., :3].std() > 0.05  # not a blank canvas
