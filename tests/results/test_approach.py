"""Approach speed before a hidden agent is first seen, paired between two methods (issue 18, item 6)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from results.approach import approach_speed_difference, approach_speeds, velocity_distance_png


def _tables():
    t = 0.1 * np.arange(51)
    episodes, steps = [], []
    # NOAP keeps 10 m/s; Ours slows to 6 m/s from 1 s on. Agent 7 is first seen at 3 s (NOAP) / 3.5 s (Ours);
    # agent 8 at 1 s (seen almost at once: not an occluded approach, skipped).
    for method, speed, seen in (("noap", np.full(t.size, 10.0), 3.0), ("ours", np.where(t < 1.0, 10.0, 6.0), 3.5)):
        episodes.append({"scenario_id": "a", "protocol": "open_loop", "seed": 0, "method": method, "status": "ok",
                         "hidden_first_visible_json": json.dumps({"7": seen, "8": 1.0, "9": None})})
        steps.append(pd.DataFrame({"scenario_id": "a", "protocol": "open_loop", "seed": 0, "method": method,
                                   "step": np.arange(t.size), "t_s": t, "ego_speed_mps": speed,
                                   "ego_s_m": np.cumsum(speed) * 0.1}))
    return pd.DataFrame(episodes), pd.concat(steps, ignore_index=True)


def test_approach_speed_is_the_mean_over_the_window_before_first_sight(tmp_path):
    episodes, steps = _tables()
    ours = approach_speeds(episodes, steps, "ours")
    assert ours["agent_id"].tolist() == [7]  # agent 8 was seen within 2 s of the start, agent 9 never
    assert ours["approach_speed_mps"].iloc[0] == pytest.approx(6.0)  # t in [1.5, 3.5): all at 6 m/s
    diff = approach_speed_difference(episodes, steps, "ours", "noap")
    assert diff["pairs"] == 1 and diff["mean_difference_mps"] == pytest.approx(-4.0)
    assert diff["share_slower"] == 1.0
    png = velocity_distance_png(steps, episodes, "a", ["noap", "ours"], tmp_path / "fig.png")
    assert png.is_file() and png.stat().st_size > 0


def test_the_velocity_distance_figure_draws_one_line_per_episode_when_a_run_holds_both_protocols(tmp_path,
                                                                                                   monkeypatch):
    import scenarios.render

    episodes, steps = _tables()
    closed = steps.assign(protocol="closed_loop", ego_speed_mps=0.5 * steps["ego_speed_mps"])
    both = pd.concat([steps, closed], ignore_index=True)
    drawn = []
    monkeypatch.setattr(scenarios.render, "save_figure", lambda fig, path: drawn.append(fig) or path)
    velocity_distance_png(both, pd.concat([episodes, episodes.assign(protocol="closed_loop")]), "a",
                          ["noap", "ours"], tmp_path / "fig.png")
    ax = drawn[0].axes[0]
    lines = [line for line in ax.get_lines() if line.get_label() and not line.get_label().startswith("_")]
    assert sorted(line.get_label() for line in lines) == ["noap (closed_loop)", "noap (open_loop)",
                                                          "ours (closed_loop)", "ours (open_loop)"]
    assert all(np.all(np.diff(line.get_xdata()) >= 0) for line in lines)  # no stroke back along the path
