"""Calibration measures of the risk predictor: reliability bins, AUROC, hidden-agent hits on a real scene."""

from __future__ import annotations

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
