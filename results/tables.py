"""The paper's tables from a run's episode rows, with the paper's own numbers beside ours."""

from __future__ import annotations

from typing import Any

import numpy as np

# Paper Table I (WOMD, 100 validation scenes, open loop).
PAPER_TABLE_I: dict[str, dict[str, float]] = {
    "noap": {"ttc_min_s": 3.59, "ttc_avg_s": 7.59, "risk_score": 1.38, "critical_moments": 16.29},
    "o-risk": {"ttc_min_s": 4.91, "ttc_avg_s": 11.57, "risk_score": 0.71, "critical_moments": 10.02},
    "srq-p": {"ttc_min_s": 4.37, "ttc_avg_s": 9.09, "risk_score": 0.30, "critical_moments": 10.64},
    "opbp": {"ttc_min_s": 4.32, "ttc_avg_s": 13.16, "risk_score": 1.24, "critical_moments": 14.35},
    "ours": {"ttc_min_s": 7.72, "ttc_avg_s": 35.14, "risk_score": 0.68, "critical_moments": 5.41},
}
TABLE_I_COLUMNS = ("ttc_min_s", "ttc_avg_s", "risk_score", "critical_moments")
TABLE_I_HEADERS = {"ttc_min_s": "TTC_min [s]", "ttc_avg_s": "TTC_avg [s]", "risk_score": "Risk Score",
                   "critical_moments": "Critical Moments"}


def bootstrap_ci(values: np.ndarray, level: float = 0.95, resamples: int = 2000,
                 seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap confidence interval of the mean (seeded, so tables are reproducible)."""
    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return (np.nan, np.nan)
    if values.size == 1:
        return (float(values[0]), float(values[0]))
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, values.size, (resamples, values.size))].mean(axis=1)
    tail = (1 - level) / 2
    return float(np.quantile(means, tail)), float(np.quantile(means, 1 - tail))


def table_one(episodes: Any, ttc_cap_s: float) -> Any:
    """Table I: per method, the mean of each metric over successful episodes with a 95% CI.

    TTC values are capped at ``ttc_cap_s`` before averaging (an episode with no conflict would
    otherwise have an infinite TTC_min); the cap is part of the table's meaning and is printed.
    Failed episodes are counted, not averaged.
    """
    import pandas as pd

    rows = []
    if len(episodes) == 0:
        return pd.DataFrame()
    for method, group in episodes.groupby("method", sort=True):
        ok = group[group["status"] == "ok"]
        # Seeds of one scene are averaged first: the CI is over scenes, and a deterministic method's
        # repeated seeds must not narrow it.
        per_scene = ok.groupby("scenario_id")[[c for c in TABLE_I_COLUMNS if c in ok]].agg(
            lambda v: float(np.mean(np.minimum(v, ttc_cap_s) if str(v.name).startswith("ttc") else v)))
        row: dict[str, Any] = {"method": method, "episodes": len(group), "failed": int((group["status"] != "ok").sum())}
        row["scenes"] = len(per_scene)
        for column in TABLE_I_COLUMNS:
            values = per_scene[column].to_numpy(np.float64) if column in per_scene else np.zeros(0)
            values = values[np.isfinite(values)]  # an episode without a defined value is left out, not NaN
            row[column] = float(np.mean(values)) if values.size else np.nan
            row[f"{column}_ci_low"], row[f"{column}_ci_high"] = bootstrap_ci(values)
            row[f"paper_{column}"] = PAPER_TABLE_I.get(str(method).lower(), {}).get(column, np.nan)
        for column in ("ttc_avg_conflict_s", "ttc_min_ahead_s", "critical_moments_ahead"):
            if column in ok:
                values = ok[column].to_numpy(np.float64)
                values = np.minimum(values, ttc_cap_s) if column.startswith("ttc") else values
                values = values[np.isfinite(values)]
                row[column] = float(np.mean(values)) if values.size else np.nan
        for column in ("collision", "collision_at_fault", "planner_failures"):
            if column in ok:
                row[column] = float(ok[column].astype(float).sum())
        rows.append(row)
    return pd.DataFrame(rows)


def format_table_one(table: Any, ttc_cap_s: float) -> str:
    """Table I as text: ours (mean [95% CI]) beside the paper's value for each method."""
    if len(table) == 0:
        return "no episodes"
    header = (f"{'method':<8} {'n':>4} {'fail':>4} " + " ".join(f"{TABLE_I_HEADERS[c]:>27}" for c in TABLE_I_COLUMNS)
              + f" {'collisions':>11}")
    lines = [header, f"{'':<8} {'':>4} {'':>4} " + " ".join(f"{'ours [95% CI] | paper':>27}" for _ in TABLE_I_COLUMNS)
             + f" {'(at fault)':>11}"]
    for _, row in table.iterrows():
        cells = []
        for c in TABLE_I_COLUMNS:
            paper = row[f"paper_{c}"]
            paper_text = "-" if np.isnan(paper) else f"{paper:.2f}"
            cells.append(f"{row[c]:6.2f} [{row[f'{c}_ci_low']:5.2f},{row[f'{c}_ci_high']:6.2f}] | {paper_text:>5}")
        collisions = f"{row.get('collision', np.nan):.0f} ({row.get('collision_at_fault', np.nan):.0f})"
        lines.append(f"{row['method']:<8} {row['episodes']:>4} {row['failed']:>4} "
                     + " ".join(f"{x:>27}" for x in cells) + f" {collisions:>11}")
    lines.append(f"TTC capped at {ttc_cap_s:g} s before averaging; paper: WOMD, 100 validation scenes.")
    if "ttc_avg_conflict_s" in table:
        conflict = ", ".join(f"{r['method']} {r['ttc_avg_conflict_s']:.2f} s" for _, r in table.iterrows())
        lines.append(f"TTC_avg over pairs on a collision course only (never-meeting pairs left out): {conflict}.")
    if "ttc_min_ahead_s" in table:
        ahead = ", ".join(f"{r['method']} {r['ttc_min_ahead_s']:.2f} s / {r['critical_moments_ahead']:.2f}"
                          for _, r in table.iterrows())
        lines.append(f"TTC_min / Critical Moments over agents ahead of the ego only (log-replay followers left out): "
                     f"{ahead}.")
    return "\n".join(lines)
