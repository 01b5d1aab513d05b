"""Calibration measures of the risk predictor: reliability bins, AUROC, hidden-agent hits on a real scene."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from risk.calibration import auroc, calibration_summary, hidden_agent_hits, reliability
from risk.dataset import DatasetConfig, build_dataset
from risk.features import FeatureConfig
from tests.scenarios.crossroads import crossroads_scenario


def test_reliability_of_a_calibrated_and_of_a_biased_predictor():
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 1, 20000)
    y = (rng.uniform(0, 1, p.size) < p).astype(float)  # labels drawn with the predicted probability
    bins = reliability(p, y, num_bins=5, max_risk=1.0)
    assert bins.count.sum() == p.size
    np.testing.assert_allclose(bins.mean_label, bins.mean_predicted, atol=0.03)
    assert bins.expected_calibration_error() < 0.02
    biased = reliability(np.clip(p + 0.2, 0, 1), y, num_bins=5, max_risk=1.0)
    assert biased.expected_calibration_error() > 0.1


def test_auroc_known_values():
    assert auroc(np.array([0.1, 0.2, 0.8, 0.9]), np.array([False, False, True, True])) == 1.0
    assert auroc(np.array([0.9, 0.8, 0.2, 0.1]), np.array([False, False, True, True])) == 0.0
    assert auroc(np.array([0.5, 0.5, 0.5, 0.5]), np.array([False, True, False, True])) == 0.5
    assert np.isnan(auroc(np.array([0.1, 0.2]), np.array([True, True])))


def test_hidden_agent_hits_follow_the_occluded_car():
    scene = crossroads_scenario()
    features = FeatureConfig(future_steps=(5, 20, 40), max_polylines=48)
    data = build_dataset([scene], DatasetConfig(kind="raw", features=features, step_stride=8, val_fraction=0.0))
    indices = np.arange(data.num_samples)
    hits = hidden_agent_hits(data, [scene], indices, hit_radius_m=4.0)
    assert hits.shape == data.labels.shape and hits.any()
    # Where the hidden car is at the anchor, the raw labels (its logged future) hold more risk.
    mask = data.label_mask
    assert data.labels[hits & mask].mean() > data.labels[~hits & mask].mean()
    # The labels as predictions: a perfect rank correlation and a hit detector better than chance.
    summary, _ = calibration_summary(data.labels, data, indices, [scene])
    assert summary["spearman"] == pytest.approx(1.0) and summary["mse"] == 0.0
    assert summary["hidden_hits"]["auroc_predicted"] > 0.6


def test_occluded_conflict_zones_and_the_rays_clear_ablation():
    from risk.calibration import occluded_conflict_zones, rays_clear_ablation

    scene = crossroads_scenario(with_hidden_car=False)
    features = FeatureConfig(max_polylines=48)
    data = build_dataset([scene], DatasetConfig(kind="raw", features=features, step_stride=8, val_fraction=0.0))
    indices = np.arange(data.num_samples)
    zones = occluded_conflict_zones(data, indices)
    assert zones.shape == (data.num_samples, features.num_anchors) and zones.any() and not zones.all()
    # The crossing lane meets the ego's path at x = 20: zone anchors lie near there (the building hides its south).
    first = int(np.flatnonzero(zones.any(axis=1))[0])
    local = data.anchors[first, :, :2].astype(np.float64) * features.position_scale_m  # ego frame, heading east
    ego_x = scene.tracks.xy_m[0, int(data.step[first]), 0]
    assert np.all(np.abs(ego_x + local[zones[first], 0] - 20.0) <= 3.0 + 1e-6)
    # With every ray clear, nothing is blocked: no zone at all.
    cleared = dataclasses.replace(data, fov=np.ones_like(data.fov))
    assert not occluded_conflict_zones(cleared, indices).any()
    # The ablation's numbers: a model that halves its zone risk without occluders reads -50 %.
    predicted = np.full(data.labels.shape, 0.2, np.float32)
    clear = np.where(zones[..., None], 0.1, 0.2).astype(np.float32)
    out = rays_clear_ablation(predicted, clear, zones, data.labels[indices])
    assert out["relative_change_zone"] == pytest.approx(-0.5)
    assert out["predicted_mean_elsewhere"] == pytest.approx(out["predicted_mean_elsewhere_clear"])
    assert out["zone_entries"] == int(zones.sum())
