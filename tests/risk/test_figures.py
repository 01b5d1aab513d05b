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


def test_predicted_and_true_risk_share_one_colour_scale_and_every_axis_is_labelled():
    """figure-risk drew the predicted field on 0-0.12 and the truth on 0-1, without axis labels."""
    from risk.figures import draw_risk_figure

    scene = crossroads_scenario()
    truth = ground_truth_risk(scene, 0, slice(0, 41)).time_indexed
    anchors = np.column_stack([np.linspace(-15.0, 25.0, 20), np.zeros(20)])
    risk = np.where(np.abs(anchors[:, 0] - 20.0) < 3.0, 0.05, 0.005)
    s_m, t_s = np.arange(0.0, 40.0), 0.1 * np.arange(1, 41)
    figure = draw_risk_figure(s_m, t_s, np.full((40, 40), 0.02), truth, 20, anchors, risk, scene.tracks.xy_m[0, 0],
                              [lane.xy_m for lane in scene.road_map.lanes], [], scene.tracks.xy_m[1:, 0], "test", 2.0)
    panels = [ax for ax in figure.axes if ax.images]
    assert len(panels) == 3
    norms = {(im.norm.vmin, im.norm.vmax, type(im.norm).__name__) for ax in panels for im in ax.images}
    assert len(norms) == 1  # one scale for R(s, t), the predicted and the true field
    (vmin, vmax, _), = norms
    assert vmin == 0.0 and vmax == max(float(truth.values[20].max()), 0.05)
    assert all(ax.get_xlabel().endswith("[m]") and ax.get_ylabel() for ax in panels)
    colour_bars = [ax for ax in figure.axes if ax not in panels]
    assert len(colour_bars) == 1 and "one scale" in colour_bars[0].get_ylabel()
