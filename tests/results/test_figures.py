"""Figures a person can read: TTC axes on a stated scale, forest plots with units and a colour legend, one
velocity-distance line per episode. Checked on the matplotlib objects, on rows of a tiny real run."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import results
from tests.sim.sweep_helpers import hand_shard


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """Two hand-made scenes, NOAP and SRQ-P, open loop: real episode and step rows."""
    from sim.config import OpenLoopConfig, RunConfig
    from sim.engine import runner

    root = tmp_path_factory.mktemp("figures")
    shard = hand_shard(root / "s.tfrecord", n=2)
    config = RunConfig(methods=("noap", "srq-p"), open_loop=OpenLoopConfig(plan_steps=15))
    runner.run([str(shard)], root / "run", config, progress=False)
    return root / "run"


def test_forest_plot_has_units_a_colour_legend_and_a_stated_ttc_scale(tiny_run):
    from results.plots import FOREST_COLOURS, TTC_LINEAR_WITHIN_S, forest_figure
    from results.tables import paired_differences

    table = paired_differences(results.load(tiny_run), [("srq-p", "noap")], ttc_cap_s=100.0,
                               columns=("ttc_min_s", "critical_moments", "progress_m", "collision_at_fault"))
    figure = forest_figure(table, "tiny")
    axes = {ax.get_title().split("\n")[0]: ax for ax in figure.axes if ax.get_visible()}
    assert axes["progress_m"].get_xlabel() == "method - baseline [m]"
    assert axes["critical_moments"].get_xlabel() == "method - baseline [count]"
    assert axes["collision_at_fault"].get_xlabel() == "method - baseline [share of episodes]"
    ttc = axes["ttc_min_s"]
    assert ttc.get_xscale() == "symlog" and f"linear within ±{TTC_LINEAR_WITHIN_S:g} s" in ttc.get_xlabel()
    low, high = table.loc[table.metric == "ttc_min_s", ["ci_low", "ci_high"]].to_numpy()[0]
    assert ttc.get_xlim()[0] < min(low, 0) and ttc.get_xlim()[1] > max(high, 0)  # a point at the cap is inside
    legend = figure.legends[0]
    assert [t.get_text() for t in legend.get_texts()] == [text for _, text in FOREST_COLOURS.values()]


def test_the_knob_figure_puts_ttc_on_a_stated_log_scale():
    from results.report import knob_figure

    rows = [{"knob": "optimizer.w_risk", "value": value, "protocol": "open_loop", "method": method,
             "metric": metric, "mean": mean, "ci_low": 0.8 * mean, "ci_high": 1.2 * mean, "n": 4}
            for value in (0.5, 2.0) for method, mean in (("noap", 0.2), ("srq-p", 52.0))
            for metric in ("ttc_min_s", "risk_score")]
    ttc = knob_figure(pd.DataFrame(rows), "optimizer.w_risk", "ttc_min_s").axes[0]
    assert ttc.get_yscale() == "symlog" and "symlog" in ttc.get_ylabel() and ttc.get_ylim()[0] == 0.0
    risk = knob_figure(pd.DataFrame(rows), "optimizer.w_risk", "risk_score").axes[0]
    assert risk.get_yscale() == "linear" and "[m]" in risk.get_ylabel()  # Risk Score has its unit


def test_velocity_distance_profiles_draw_one_line_per_episode(tiny_run):
    from results.report import profile_figure

    steps = results.load_steps(tiny_run)
    scene = sorted(steps["scenario_id"].unique())[0]
    part = steps[steps["scenario_id"] == scene]
    # a second seed of each method (slower), as a 2-seed run has: it must not be joined to the first
    two_seeds = pd.concat([part, part.assign(seed=1, ego_speed_mps=0.8 * part["ego_speed_mps"])], ignore_index=True)
    ax = profile_figure([(scene, two_seeds)], "noap", "open_loop").axes[0]
    lines = ax.get_lines()
    assert len(lines) == 4  # 2 methods x 2 seeds
    for line in lines:
        assert np.all(np.diff(line.get_xdata()) >= -1e-9), "a line runs back along the path: episodes joined"
    assert sorted(t.get_text() for t in ax.get_legend().get_texts()) == ["noap", "srq-p"]
