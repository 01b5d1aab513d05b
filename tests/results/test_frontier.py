"""Frontiers (issue 28 item 1): the matched-progress numbers are those the rows give by hand."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from results.frontier import format_frontier, frontier_analysis, holm


def _rows() -> pd.DataFrame:
    rows = []

    def add(method, weight, scene, progress, moments, hazard="critical", seed=0):
        rows.append({"status": "ok", "protocol": "open_loop", "method": method, "weight": weight,
                     "scenario_id": scene, "seed": seed, "scene_hazard": hazard, "progress_m": progress,
                     "critical_moments_at_fault": moments, "collision_at_fault": 0.0, "stuck": 0.0})

    for scene, noap in (("s1", 100.0), ("s2", 80.0), ("s3", 90.0)):
        add("noap", np.nan, scene, noap, 20.0)
    # method a: mean progress 70 at w 1, 50 at w 2; method b: 80 at w 1, 40 at w 2
    for scene, (p1, p2, m1, m2) in {"s1": (80, 60, 10, 4), "s2": (60, 40, 12, 2), "s3": (70, 50, 8, 6)}.items():
        add("a", 1.0, scene, p1, m1)
        add("a", 2.0, scene, p2, m2)
    for scene, (p1, p2, m1, m2) in {"s1": (90, 50, 6, 0), "s2": (70, 30, 9, 3), "s3": (80, 40, 3, 3)}.items():
        add("b", 1.0, scene, p1 - 5, m1, seed=0)  # two seeds: their mean is what counts
        add("b", 1.0, scene, p1 + 5, m1, seed=1)
        add("b", 2.0, scene, p2, m2)
    rows.append({**rows[-1], "status": "failed", "progress_m": 1e9})  # a failed row is left out
    return pd.DataFrame(rows)


def test_matched_progress_interpolates_each_scene_between_the_bracketing_weights():
    analysis = frontier_analysis(_rows(), ("a", "b"), ("noap",), fractions=(0.7,),
                                 safety=("critical_moments_at_fault", "collision_at_fault", "stuck"))
    entry = analysis["protocols"]["open_loop"]["all"]
    assert entry["noap_progress_m"] == pytest.approx(90.0)
    target = 0.7 * 90.0  # 63 m
    lam_a = (70 - target) / (70 - 50)  # 0.35
    lam_b = (80 - target) / (80 - 40)  # 0.425
    a = (1 - lam_a) * np.array([10, 12, 8]) + lam_a * np.array([4, 2, 6])
    b = (1 - lam_b) * np.array([6, 9, 3]) + lam_b * np.array([0, 3, 3])
    match_a = next(m for m in entry["matches"] if m["method"] == "a")
    assert match_a["lam"] == pytest.approx(lam_a) and match_a["critical_moments_at_fault"] == pytest.approx(a.mean())
    comparison = next(c for c in analysis["comparisons"] if c["metric"] == "critical_moments_at_fault"
                      and c["subset"] == "all")
    assert comparison["mean_diff"] == pytest.approx((a - b).mean())
    assert comparison["ci_low"] <= comparison["mean_diff"] <= comparison["ci_high"]
    assert 0 <= comparison["p"] <= comparison["p_holm"] <= 1
    curve_b1 = next(c for c in entry["curves"] if c["method"] == "b" and c["weight"] == 1.0)
    assert curve_b1["progress_m"]["mean"] == pytest.approx(80.0)
    assert "a - b" in format_frontier(analysis)


def test_a_target_outside_a_method_s_grid_is_not_compared():
    analysis = frontier_analysis(_rows(), ("a", "b"), ("noap",), fractions=(0.95,),
                                 safety=("critical_moments_at_fault",))
    matches = analysis["protocols"]["open_loop"]["all"]["matches"]
    assert not any(m["matched"] for m in matches)  # 85.5 m: neither method drives that far on the grid
    assert all(not c["matched"] and "never reaches" in c["reason"] for c in analysis["comparisons"])


def test_holm_scales_the_kth_smallest_p_and_stays_monotone():
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])


def test_weight_labels_of_bunched_points_do_not_overlap():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.text import Text

    from results.frontier import _label_points

    fig, ax = plt.subplots(figsize=(4, 3))
    ax.plot([60, 80], [0, 1])
    # Two methods' weights at nearly the same points, as where curves meet NOAP's progress.
    labels = [(f"w={w}", 70.0 + 0.05 * k, 0.5, "C0" if k % 2 else "C1") for k, w in enumerate((1, 1, 2, 2, 4))]
    _label_points(ax, labels)
    fig.canvas.draw()
    boxes = [Text.get_window_extent(t) for t in ax.texts]  # the text alone, not its leader line
    assert len(boxes) == 5
    overlaps = [(i, j) for i in range(5) for j in range(i + 1, 5) if boxes[i].overlaps(boxes[j])]
    plt.close(fig)
    assert not overlaps, overlaps
