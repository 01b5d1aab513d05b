"""How fast the ego approached before each occluded interactor appeared (paper, Fig. 4d in numbers).

The paper's claim for its planner: it "slows before the hidden car is visible and NOAP does not". Per
episode and hidden agent (``hidden_first_visible_json``: the first time the ego saw it), the ego's
mean speed over the ``window_s`` before that moment; agents seen within ``window_s`` of the start are
skipped (they were never hidden on an approach). Pairs of two methods match on (scenario, protocol,
seed, agent id); each method is read at its own moment of first sight, since the ego's own speed moves
that moment.

Pure pandas over the episode and step tables of ``results.load`` / ``results.load_steps``.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pandas as pd

KEYS = ["scenario_id", "protocol", "seed"]


def approach_speeds(episodes: pd.DataFrame, steps: pd.DataFrame, method: str, window_s: float = 2.0) -> pd.DataFrame:
    """One row per (episode of ``method``, hidden agent first seen at t >= ``window_s``).

    Columns: the episode keys, ``agent_id``, ``first_visible_s`` [s] and ``approach_speed_mps`` [m/s],
    the mean ego speed over the steps with t in [first_visible_s - window_s, first_visible_s).
    """
    rows: list[dict[str, Any]] = []
    mine = episodes[(episodes["method"] == method) & (episodes["status"] == "ok")]
    method_steps = steps[steps["method"] == method] if "method" in steps.columns else steps
    grouped = {key: group for key, group in method_steps.groupby(KEYS)}
    for _, episode in mine.iterrows():
        key = tuple(episode[k] for k in KEYS)
        if key not in grouped:
            continue
        group = grouped[key]
        t, speed = group["t_s"].to_numpy(float), group["ego_speed_mps"].to_numpy(float)
        first = json.loads(episode.get("hidden_first_visible_json") or "{}")
        for agent_id, seen_s in first.items():
            if seen_s is None or seen_s < window_s:
                continue
            before = (t >= seen_s - window_s - 1e-9) & (t < seen_s - 1e-9)
            if before.any():
                rows.append({**dict(zip(KEYS, key, strict=True)), "agent_id": int(agent_id),
                             "first_visible_s": float(seen_s), "approach_speed_mps": float(speed[before].mean())})
    return pd.DataFrame(rows, columns=[*KEYS, "agent_id", "first_visible_s", "approach_speed_mps"])


def approach_speed_difference(episodes: pd.DataFrame, steps: pd.DataFrame, method: str, baseline: str,
                              window_s: float = 2.0, seed: int = 0, resamples: int = 2000) -> dict[str, Any]:
    """``method``'s approach speed minus ``baseline``'s, paired per hidden agent: mean, bootstrap 95 % CI, count.

    Negative: ``method`` approached slower before the hidden agent became visible.
    """
    a = approach_speeds(episodes, steps, method, window_s)
    b = approach_speeds(episodes, steps, baseline, window_s)
    paired = a.merge(b, on=[*KEYS, "agent_id"], suffixes=("", "_baseline"))
    diff = (paired["approach_speed_mps"] - paired["approach_speed_mps_baseline"]).to_numpy(float)
    out: dict[str, Any] = {"method": method, "baseline": baseline, "window_s": window_s, "pairs": int(diff.size),
                           "method_mean_mps": float(paired["approach_speed_mps"].mean()) if diff.size else np.nan,
                           "baseline_mean_mps": float(paired["approach_speed_mps_baseline"].mean())
                           if diff.size else np.nan}
    if diff.size == 0:
        return {**out, "mean_difference_mps": np.nan, "ci95_mps": [np.nan, np.nan], "share_slower": np.nan}
    rng = np.random.default_rng(seed)
    means = diff[rng.integers(0, diff.size, (resamples, diff.size))].mean(axis=1)
    return {**out, "mean_difference_mps": float(diff.mean()),
            "ci95_mps": [float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))],
            "share_slower": float(np.mean(diff < 0))}


def velocity_distance_png(steps: pd.DataFrame, episodes: pd.DataFrame, scenario_id: str, methods: list[str],
                          path: Any, seed: int = 0) -> Any:
    """The paper's Fig. 4d: ego speed against distance travelled on one scene, one line per episode (method,
    and protocol where the run holds several), each episode's moment of first sight of a hidden agent marked
    (a dot on its line, a dotted line at its s)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from scenarios.render import save_figure

    fig, ax = plt.subplots(figsize=(5.2, 3.2))
    for method in methods:
        rows = steps[(steps["scenario_id"] == scenario_id) & (steps["method"] == method) & (steps["seed"] == seed)]
        if rows.empty:
            raise ValueError(f"velocity_distance_png: no steps of {method!r} on {scenario_id!r} (seed {seed})")
        protocols = sorted(set(rows["protocol"])) if "protocol" in rows else [None]
        for protocol in protocols:  # one episode each: open and closed loop joined would zig-zag
            one = rows if protocol is None else rows[rows["protocol"] == protocol]
            one = one.sort_values("step")
            s, v, t = (one[c].to_numpy(float) for c in ("ego_s_m", "ego_speed_mps", "t_s"))
            (line,) = ax.plot(s, v, label=method if len(protocols) == 1 else f"{method} ({protocol})")
            episode = episodes[(episodes["scenario_id"] == scenario_id) & (episodes["method"] == method)
                               & (episodes["seed"] == seed)]
            if protocol is not None and "protocol" in episode:
                episode = episode[episode["protocol"] == protocol]
            first = json.loads(episode.iloc[0].get("hidden_first_visible_json") or "{}") if len(episode) else {}
            for seen_s in (x for x in first.values() if x is not None and x > 0):
                k = int(np.searchsorted(t, seen_s))
                if k < s.size:
                    ax.plot(s[k], v[k], "o", color=line.get_color())
                    ax.axvline(s[k], color=line.get_color(), ls=":", lw=0.8)
    ax.set_xlabel("distance travelled along the path [m]")
    ax.set_ylabel("ego speed [m/s]")
    ax.set_title(f"{scenario_id}: velocity-distance (dot: hidden agent first seen)", fontsize=8)
    ax.legend(fontsize=8)
    return save_figure(fig, path)
