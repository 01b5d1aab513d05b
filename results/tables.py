"""The paper's tables from a run's episode rows, with the paper's own numbers beside ours.

Table I (``table_one``) follows the paper's Evaluation Metrics, with the rules the paper leaves open
stated where the table is printed (``format_table_one``):

- Every value is first averaged over the seeds of a scene, then over scenes; the 95 % CI is a
  percentile bootstrap over scenes (a deterministic method's repeated seeds must not narrow it).
- TTC_min: per episode the minimum finite TTC. An episode with no finite TTC at all (never on a
  collision course) enters at the cap ``ttc_cap_s``, as does one whose minimum lies above it; the
  table counts them (``ttc_min_none``, ``ttc_min_capped``) and also gives the mean over the episodes
  with a finite TTC only (``ttc_min_finite_s``).
- TTC_avg: per episode the mean of the finite TTCs at or below the cap, pooled over steps and pairs
  (``results.metrics``). An episode with none is left out and counted (``ttc_avg_none``), not
  averaged in at the cap; the share of pairs that had one is ``ttc_pair_fraction``. The
  cap-substituted mean stays as ``ttc_avg_capped_s``.
- Risk Score: the time-indexed ground truth (``risk_score``); the static field's is ``risk_score_static``.
- At fault (``AT_FAULT_COLUMNS``, beside the paper's all-agent columns): TTC_min, TTC_avg and Critical
  Moments over the (step, agent) pairs nuPlan's rule counts against the ego (``results.metrics.at_fault_pairs``);
  the same cap rules; collisions are counted both ways.

Failed episodes are counted, not averaged. Only numpy (and pandas, imported where a table is built).
"""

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
TABLE_I_HEADERS = {"ttc_min_s": "TTC_min [s]", "ttc_avg_s": "TTC_avg [s]", "risk_score": "Risk Score [m]",
                   "critical_moments": "Critical Moments [steps]"}
"""Headers with units: Risk Score sums risk (in [0, 1]) x speed x dt, so metres; Critical Moments counts steps."""
AT_FAULT_COLUMNS = ("ttc_min_at_fault_s", "ttc_avg_at_fault_s", "critical_moments_at_fault")
"""Table I's at-fault columns (nuPlan's rule), each beside the all-agent column of the same measure."""
AT_FAULT_HEADERS = {"ttc_min_at_fault_s": "TTC_min at fault [s]", "ttc_avg_at_fault_s": "TTC_avg at fault [s]",
                    "critical_moments_at_fault": "Crit. Moments a.f. [steps]"}
PROGRESS_COLUMNS = ("progress_m", "stuck")
"""Table I's progress columns, beside the at-fault ones: a safer row that drives less is not better (DESIGN.md 6).
Each also has ``progress_share_noap`` (``progress_share``)."""
PROGRESS_HEADERS = {"progress_m": "Progress [m]", "stuck": "Stuck [share]",
                    "progress_share_noap": "Progress [% of NOAP]"}
COUNT_HEADERS = {"episodes": "episodes", "scenes": "scenes", "failed": "failed",
                 "collision": "collisions [episodes]", "collision_at_fault": "at fault [episodes]"}
CAPPED_COLUMNS = ("ttc_min_s", "ttc_min_ahead_s", "ttc_min_at_fault_s", "hidden_ttc_min_s", "ttc_avg_capped_s")
"""Episode columns in which the cap replaces a TTC above it (inf included) before any averaging."""
FINITE_VARIANTS = {"ttc_min_finite_s": "ttc_min_s", "ttc_min_at_fault_finite_s": "ttc_min_at_fault_s"}
"""Derived columns: the source's finite values only, so a mean leaves out episodes that met no one."""
SECONDARY_COLUMNS = ("ttc_min_finite_s", "ttc_pair_fraction", "ttc_avg_capped_s", "ttc_avg_conflict_s",
                     "risk_score_static", "ttc_min_ahead_s", "critical_moments_ahead")
"""Footer columns of Table I: per-scene means like the headline ones, without a CI."""


GAP_BASELINE, GAP_BOUND = "noap", "full-obs"
"""The two reference rows of every table: NOAP ignores occlusion, full-obs sees every agent (DESIGN.md 5)."""


def bootstrap_ci(values: np.ndarray, level: float = 0.95, resamples: int = 2000,
                 seed: int = 0, statistic: str = "mean") -> tuple[float, float]:
    """Percentile bootstrap confidence interval of the mean (seeded, so tables are reproducible):
    ``scipy.stats.bootstrap(..., method="percentile")`` with ``rng = np.random.default_rng(seed)``.

    ``statistic = "median"`` gives the same interval of the median (same draws), for heavy-tailed
    values such as capped TTCs, where a few scenes at the cap move the mean by tens of seconds.

    Non-finite values are dropped first. One value gives a zero-width interval, none gives (NaN, NaN).
    """
    from scipy import stats

    if statistic not in ("mean", "median"):
        raise ValueError(f"bootstrap_ci: statistic must be 'mean' or 'median', got {statistic!r}")
    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return (np.nan, np.nan)
    if values.size == 1 or np.all(values == values[0]):  # no spread: scipy would warn of degenerate data
        return (float(values[0]), float(values[0]))
    result = stats.bootstrap((values,), np.mean if statistic == "mean" else np.median, n_resamples=resamples,
                             confidence_level=level, method="percentile", rng=np.random.default_rng(seed))
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def episode_values(episodes: Any, column: str, ttc_cap_s: float) -> np.ndarray:
    """(E,) float64 values of ``column`` per episode row, with the cap rule applied to ``CAPPED_COLUMNS``.

    A finite variant (``FINITE_VARIANTS``, e.g. ``ttc_min_finite_s``) is its source column where finite
    (capped like it) and NaN where infinite, so its mean leaves out the episodes without a finite TTC
    (DESIGN.md's TTC_min rule). A missing column gives NaN.
    """
    source = FINITE_VARIANTS.get(column, column)
    if source not in episodes:
        return np.full(len(episodes), np.nan)
    values = episodes[source].to_numpy(np.float64).copy()
    if column in FINITE_VARIANTS:
        values = np.where(np.isfinite(values), np.minimum(values, ttc_cap_s), np.nan)
    elif column in CAPPED_COLUMNS:
        values = np.where(np.isnan(values), np.nan, np.minimum(values, ttc_cap_s))
    return values


def scene_means(episodes: Any, column: str, ttc_cap_s: float) -> Any:
    """Per scenario id, the mean over its episodes (seeds) of ``episode_values``, NaN values skipped.

    A scene whose every episode is NaN gets NaN (tables then leave it out and count it).
    """
    import pandas as pd

    values = pd.Series(episode_values(episodes, column, ttc_cap_s), index=episodes.index)
    return values.groupby(episodes["scenario_id"], sort=True).mean()  # pandas' mean skips NaN


def upgrade_legacy_columns(episodes: Any) -> Any:
    """Episode rows of a run made before the paper's TTC_avg and the time-indexed Risk Score, renamed.

    Such runs have no ``ttc_pair_fraction`` column; their ``ttc_avg_s`` was the cap-substituted mean
    (now ``ttc_avg_capped_s``), their ``ttc_avg_conflict_s`` is the paper's TTC_avg up to TTCs equal
    to the cap, and their ``risk_score`` was the static field's (now ``risk_score_static``; the
    time-indexed one is NaN). Newer rows are returned unchanged.
    """
    if "ttc_pair_fraction" in episodes or "ttc_avg_s" not in episodes:
        return episodes
    upgraded = episodes.copy()
    upgraded["ttc_avg_capped_s"] = episodes["ttc_avg_s"]
    upgraded["ttc_avg_s"] = episodes.get("ttc_avg_conflict_s", np.nan)
    if "risk_score" in episodes:
        upgraded["risk_score_static"] = episodes["risk_score"]
        upgraded["risk_score"] = np.nan
    return upgraded


def table_one(episodes: Any, ttc_cap_s: float) -> Any:
    """Table I: per (protocol, method), the mean over scenes of each metric (seeds averaged first), with a 95 % CI.

    Rows are sorted by protocol, then method (rows without a protocol column count as ``open_loop``).
    Columns per row: ``protocol``, ``method``, ``episodes``, ``failed``, ``scenes``; per headline metric its mean,
    ``<metric>_ci_low`` / ``_ci_high``, ``paper_<metric>`` and ``<metric>_scenes`` (scenes with a
    value), the same for each of ``AT_FAULT_COLUMNS`` (without a paper value); ``ttc_min_none`` /
    ``ttc_min_capped`` (episodes without a finite TTC_min / entering at
    the cap), ``ttc_avg_none`` (episodes without a finite TTC at or below the cap); the
    ``SECONDARY_COLUMNS``; the counts ``collision``, ``collision_at_fault``, ``planner_failures``; and,
    where the protocol has both references, ``gap_share_<metric>`` (with ``_ci_low`` / ``_ci_high``) for
    each of ``GAP_COLUMNS``: the method's share of the NOAP-to-full-obs gap (``gap_closed``).
    Rows of older runs are read through ``upgrade_legacy_columns``.
    """
    import pandas as pd

    if len(episodes) == 0:
        return pd.DataFrame()
    cap = float(ttc_cap_s)
    if not np.isfinite(cap) or cap <= 0:
        raise ValueError(f"ttc_cap_s: expected a finite positive cap, got {ttc_cap_s}")
    episodes = upgrade_legacy_columns(episodes)
    rows = []
    if "protocol" not in episodes:
        episodes = episodes.assign(protocol="open_loop")
    for (protocol, method), group in episodes.groupby(["protocol", "method"], sort=True):
        ok = group[group["status"] == "ok"]
        row: dict[str, Any] = {"protocol": protocol, "method": method, "episodes": len(group),
                               "failed": int((group["status"] != "ok").sum()),
                               "scenes": int(ok["scenario_id"].nunique())}
        for column in TABLE_I_COLUMNS:
            values = scene_means(ok, column, cap).to_numpy(np.float64)
            values = values[np.isfinite(values)]  # a scene without a defined value is left out, not NaN
            row[column] = float(np.mean(values)) if values.size else np.nan
            row[f"{column}_scenes"] = int(values.size)
            row[f"{column}_ci_low"], row[f"{column}_ci_high"] = bootstrap_ci(values)
            row[f"paper_{column}"] = PAPER_TABLE_I.get(str(method).lower(), {}).get(column, np.nan)
        for column in (*AT_FAULT_COLUMNS, *PROGRESS_COLUMNS):
            if column not in ok:  # a run from before the column existed (the stuck rate)
                continue
            values = scene_means(ok, column, cap).to_numpy(np.float64)
            values = values[np.isfinite(values)]
            row[column] = float(np.mean(values)) if values.size else np.nan
            row[f"{column}_scenes"] = int(values.size)
            row[f"{column}_ci_low"], row[f"{column}_ci_high"] = bootstrap_ci(values)
        raw_min = ok["ttc_min_s"].to_numpy(np.float64) if "ttc_min_s" in ok else np.zeros(0)
        row["ttc_min_none"] = int(np.count_nonzero(np.isposinf(raw_min)))
        row["ttc_min_capped"] = int(np.count_nonzero(raw_min > cap))
        row["ttc_avg_none"] = int(np.count_nonzero(np.isnan(episode_values(ok, "ttc_avg_s", cap))))
        for column in SECONDARY_COLUMNS:
            values = scene_means(ok, column, cap).to_numpy(np.float64)
            values = values[np.isfinite(values)]
            row[column] = float(np.mean(values)) if values.size else np.nan
        for column in ("collision", "collision_at_fault", "planner_failures"):
            if column in ok:
                row[column] = float(ok[column].astype(float).sum())
        rows.append(row)
    table = pd.DataFrame(rows)
    for key, value in progress_share(episodes, cap).items():  # (protocol, method) -> share of NOAP's progress
        at = (table["protocol"] == key[0]) & (table["method"] == key[1])
        for suffix, item in zip(("", "_ci_low", "_ci_high", "_reason"), value, strict=True):
            table.loc[at, f"progress_share_noap{suffix}"] = item
    shares = gap_closed(episodes, cap)
    for _, r in shares.iterrows():  # each method's share of the NOAP -> full-obs gap, beside its own row
        at = (table["protocol"] == r["protocol"]) & (table["method"] == r["method"])
        for suffix, key in (("", "share"), ("_ci_low", "share_ci_low"), ("_ci_high", "share_ci_high"),
                            ("_reason", "share_reason")):
            table.loc[at, f"gap_share_{r['metric']}{suffix}"] = r[key]
    return table


def progress_share(episodes: Any, ttc_cap_s: float, baseline: str = GAP_BASELINE) -> dict[tuple[str, str], tuple]:
    """Per (protocol, method): mean progress / ``baseline``'s mean progress, paired over scenes.

    Over the scenes where both finished (seeds averaged per scene), with Fieller's 95 % CI
    (``fieller_ratio_ci``): ``(share, low, high, reason)``, reason "" when defined. The baseline's own row is
    1 exactly; a protocol without the baseline gives no entries.
    """
    import pandas as pd

    episodes = _protocols(episodes)
    ok = episodes[episodes["status"] == "ok"]
    out: dict[tuple[str, str], tuple] = {}
    for protocol, part in ok.groupby("protocol", sort=True):
        if baseline not in set(part["method"]) or "progress_m" not in part:
            continue
        b = scene_means(part[part["method"] == baseline], "progress_m", ttc_cap_s)
        for method in sorted(set(part["method"])):
            m = scene_means(part[part["method"] == method], "progress_m", ttc_cap_s)
            both = pd.concat([m, b], axis=1, keys=["m", "b"]).dropna()
            out[(protocol, method)] = ((1.0, 1.0, 1.0, "") if method == baseline else
                                       fieller_ratio_ci(both["m"].to_numpy(np.float64), both["b"].to_numpy(np.float64)))
    return out


def _short_protocol(protocol: Any) -> str:
    return str(protocol).removesuffix("_loop")


def _per_method(table: Any, text: Any) -> str:
    """``method value, ...``; ``method/protocol value`` when the table holds several protocols."""
    several = "protocol" in table and table["protocol"].nunique() > 1
    return ", ".join(f"{row['method']}{'/' + _short_protocol(row['protocol']) if several else ''} {text(row)}"
                     for _, row in table.iterrows())


def _name_width(names: Any) -> int:
    """A method column's width: its longest name, at least 8."""
    return max([8, *(len(str(n)) for n in names)])


CELL = 27
"""Width of one ``mean [95% CI]`` cell of the text table."""


def _ci_cell(row: Any, column: str, paper: bool = False) -> str:
    low, high = row.get(f"{column}_ci_low", np.nan), row.get(f"{column}_ci_high", np.nan)
    text = f"{row.get(column, np.nan):6.2f} [{low:5.2f},{high:6.2f}]"
    if paper:
        value = row.get(f"paper_{column}", np.nan)
        text += f" | {'-' if np.isnan(value) else f'{value:.2f}':>5}"
    return text


def _percent_cell(row: Any, column: str) -> str:
    share, reason = row.get(column, np.nan), row.get(f"{column}_reason", "")
    if not isinstance(reason, str):
        reason = ""
    if reason or not np.isfinite(share):
        return f"- ({reason or 'undefined'})"
    return (f"{100 * share:5.1f} [{100 * row[f'{column}_ci_low']:5.1f},"
            f"{100 * row[f'{column}_ci_high']:6.1f}]")


def format_table_one(table: Any, ttc_cap_s: float, explain: bool = False) -> str:
    """Table I as text, every header with its unit: the paper's columns (ours [95% CI] | paper); the headline
    block, at-fault columns beside progress (m and % of NOAP's, paired over scenes); the gap shares.

    ``n`` is two counts: episodes (``eps``) and the scenes the CIs are over. Without ``explain`` one line
    points to the rules (``table_one_notes``); with it they follow the table.
    """
    if len(table) == 0:
        return "no episodes"
    w = _name_width(table["method"])
    lead = f"{'protocol':<8} {'method':<{w}} {'eps':>4} {'scn':>4} {'fail':>4} "
    blank = f"{'':<8} {'':<{w}} {'':>4} {'':>4} {'':>4} "

    def start(row: Any) -> str:
        protocol = _short_protocol(row["protocol"]) if "protocol" in row else "open"
        return f"{protocol:<8} {row['method']:<{w}} {row['episodes']:>4} {row['scenes']:>4} {row['failed']:>4} "

    lines = [lead + " ".join(f"{TABLE_I_HEADERS[c]:>{CELL}}" for c in TABLE_I_COLUMNS)
             + f" {'collisions [eps]':>17}",
             blank + " ".join(f"{'ours [95% CI] | paper':>{CELL}}" for _ in TABLE_I_COLUMNS) + f" {'(at fault)':>17}"]
    for _, row in table.iterrows():
        collisions = f"{row.get('collision', np.nan):.0f} ({row.get('collision_at_fault', np.nan):.0f})"
        lines.append(start(row) + " ".join(f"{_ci_cell(row, c, paper=True):>{CELL}}" for c in TABLE_I_COLUMNS)
                     + f" {collisions:>17}")
    lines.append("")
    headline = [c for c in (*AT_FAULT_COLUMNS, *PROGRESS_COLUMNS) if c in table]
    lines.append(blank + " ".join(f"{(AT_FAULT_HEADERS | PROGRESS_HEADERS)[c]:>{CELL}}" for c in headline)
                 + f" {PROGRESS_HEADERS['progress_share_noap']:>{CELL}}")
    lines.append(blank + " ".join(f"{'ours [95% CI]':>{CELL}}" for _ in headline)
                 + f" {'paired over scenes [CI]':>{CELL}}")
    for _, row in table.iterrows():
        lines.append(start(row) + " ".join(f"{_ci_cell(row, c):>{CELL}}" for c in headline)
                     + f" {_percent_cell(row, 'progress_share_noap'):>{CELL}}")
    share_columns = [c for c in GAP_COLUMNS if f"gap_share_{c}" in table]
    if share_columns:
        lines.append("")
        lines.append(blank + " ".join(f"{GAP_HEADERS.get(c, c) + ' [-]':>{CELL}}" for c in share_columns))
        for _, row in table.iterrows():
            if str(row["method"]) in (GAP_BASELINE, GAP_BOUND) or not isinstance(
                    row.get(f"gap_share_{share_columns[0]}_reason"), str):
                continue
            cells = [share_text(row[f"gap_share_{c}"], row[f"gap_share_{c}_ci_low"], row[f"gap_share_{c}_ci_high"],
                                row[f"gap_share_{c}_reason"]) for c in share_columns]
            lines.append(start(row) + " ".join(f"{x:>{CELL}}" for x in cells))
    if explain:
        lines += ["", *table_one_notes(table, ttc_cap_s)]
    else:
        lines.append(f"eps: episodes; scn: scenes, over which the CIs are; TTC cap {ttc_cap_s:g} s. The rules behind "
                     "each column: riskmap run --explain, or the report (riskmap report RUN_DIR).")
    return "\n".join(lines)


def table_one_notes(table: Any, ttc_cap_s: float) -> list[str]:
    """The rules behind each column of ``format_table_one``, one paragraph each, with the run's own counts."""
    lines = [f"Gap share: a method's share of the {GAP_BASELINE} -> {GAP_BOUND} gap (0 = {GAP_BASELINE}, "
             f"1 = {GAP_BOUND}, the full-observability bound), mean(method - {GAP_BASELINE}) / "
             f"mean({GAP_BOUND} - {GAP_BASELINE}) over the scenes all three finished; 95% CI: Fieller's interval "
             "(paired over scenes). A dash where it is undefined: the gap's own 95% CI (percentile bootstrap over "
             "scenes) holds 0, or Fieller's interval is unbounded. Shares of counts only (at-fault critical "
             "moments, at-fault collision rate, critical moments), never of a capped TTC, whose gap the cap sets "
             "(riskmap report paired prints the gap itself).",
             f"Progress: metres along the reference path, mean over scenes; % of NOAP: mean(method) / "
             f"mean({GAP_BASELINE}) over the scenes both finished, Fieller's 95% CI. A safer row that drives less "
             "is not better until compared at matched progress.",
             "Counts: eps = episodes (scenes x seeds), scn = scenes with a finished episode; every mean and CI is "
             "over scenes (a scene's seeds averaged first), so scn, not eps, is the n of a CI."]
    cap = f"{ttc_cap_s:g} s"
    lines.append("Columns: TTC_min, TTC_avg, Risk Score and Critical Moments (first block) count every agent, as the "
                 "paper's do; the at-fault block (second) and collisions in brackets count only what nuPlan's rule "
                 "puts on the ego: a moving ego against an agent ahead of it, beside it (crossing its path) or "
                 "stopped; not a follower running into it from behind, nor anything while the ego stands still.")
    lines.append("Means over scenes (seeds of a scene averaged first), 95% CI: percentile bootstrap over scenes; "
                 "paper: WOMD, 100 validation scenes, open loop (its numbers stand beside both protocols' rows).")
    ok = table["episodes"] - table["failed"]
    lines.append(
        "TTC_min: per episode the minimum finite TTC over steps and agents. Cap rule: an episode with no finite "
        f"TTC (or a minimum above the cap) enters at the cap {cap}; no finite TTC: "
        + _per_method(table, lambda r: f"{r['ttc_min_none']} of {ok[r.name]}")
        + "; mean over episodes with a finite TTC only: "
        + _per_method(table, lambda r: f"{r['ttc_min_finite_s']:.2f} s") + ".")
    lines.append(
        f"TTC_avg (paper): per episode the mean of the finite TTCs <= {cap}, pooled over steps and ego-agent pairs; "
        "share of pairs with one: " + _per_method(table, lambda r: f"{100 * r['ttc_pair_fraction']:.1f} %")
        + "; episodes with none, left out: " + _per_method(table, lambda r: f"{r['ttc_avg_none']}")
        + f". Cap-substituted mean (never-meeting pairs at {cap}): "
        + _per_method(table, lambda r: f"{r['ttc_avg_capped_s']:.2f} s") + ".")
    lines.append(
        "Risk Score: sum_i risk(t_i) v(t_i) dt with risk(t_i) the ground-truth field at the ego at step i "
        "(the paper's static field by default, the time slice under field_kind = 'time'; the row's risk_field "
        "says which); logged futures only, summed over the horizon: "
        + _per_method(table, lambda r: f"{r['risk_score_static']:.2f}") + ".")
    lines.append("TTC_min / Critical Moments over agents ahead of the ego only (log-replay followers left out): "
                 + _per_method(table, lambda r: f"{r['ttc_min_ahead_s']:.2f} s / {r['critical_moments_ahead']:.2f}")
                 + ".")
    return lines


PAIRED_COLUMNS = ("ttc_min_s", "critical_moments", "risk_score", "ttc_avg_s", "ttc_min_at_fault_s",
                  "critical_moments_at_fault", "ttc_avg_at_fault_s", "collision_at_fault", "hidden_ttc_min_s",
                  "progress_m")
FINITE_PAIR_COLUMNS = ("ttc_min_s", "ttc_min_at_fault_s", "hidden_ttc_min_s")
"""Episode minimum TTCs, infinite where the ego met no one: paired also by DESIGN.md's rule (below)."""
FINITE_PAIR_FIELDS = ("finite_scenes", "finite_mean_diff", "finite_ci_low", "finite_ci_high", "no_finite_method",
                      "no_finite_baseline", "no_finite_both")


def _protocols(episodes: Any) -> Any:
    """The rows with a ``protocol`` column (rows of runs that have none count as ``open_loop``)."""
    return episodes if "protocol" in episodes else episodes.assign(protocol="open_loop")


def hidden_critical_scenes(episodes: Any, method: str, threshold_s: float = 3.0,
                           protocol: str | None = None) -> list[str]:
    """Scenario ids where ``method`` came within ``threshold_s`` of TTC to a hidden agent (any seed).

    The scenes where occlusion mattered to that method (default: the paper's critical-moment 3 s), the
    regime an occlusion-aware planner is meant to improve. Failed episodes are left out. ``protocol``
    keeps that protocol's rows only (None: every row).
    """
    episodes = _protocols(episodes)
    ok = episodes[(episodes["status"] == "ok") & (episodes["method"] == method)]
    if protocol is not None:
        ok = ok[ok["protocol"] == protocol]
    if "hidden_ttc_min_s" not in ok:
        return []
    hit = ok[ok["hidden_ttc_min_s"].to_numpy(np.float64) < threshold_s]
    return sorted(set(hit["scenario_id"]))


def paired_differences(episodes: Any, pairs: list[tuple[str, str]], ttc_cap_s: float,
                       columns: tuple[str, ...] = PAIRED_COLUMNS) -> Any:
    """Per-scene paired differences ``method - baseline`` of each column, with a 95 % bootstrap CI, per protocol.

    A scene is paired with itself under the same protocol only: a run holding both protocols is
    reported protocol by protocol (an open-loop row is never averaged with a closed-loop one). Per
    scene, each method's seeds are averaged first (``scene_means``, the cap rule of Table I); only
    scenes where both methods have a value enter. Columns per row: ``protocol``, ``method``,
    ``baseline``, ``metric``, ``scenes``, ``mean_diff``, ``ci_low``, ``ci_high``, ``median_diff``,
    ``median_ci_low``, ``median_ci_high`` (the median's 95 % bootstrap CI, for capped TTCs whose mean a
    few scenes at the cap dominate), ``higher`` / ``equal`` / ``lower`` (scenes where the method's value
    is above / equal to (within 1e-9) / below the baseline's). Failed episodes are left out. A pair is
    reported under every protocol where both methods finished episodes; a method with no finished
    episode under any protocol raises ValueError.

    The minimum TTCs (``FINITE_PAIR_COLUMNS``) are also paired by DESIGN.md's TTC_min rule, averaged over
    episodes with a finite TTC and the rest counted, in ``FINITE_PAIR_FIELDS``: the mean difference and its
    CI over the scenes where both methods have a finite TTC (per scene, the mean over the seeds that have one,
    each finite TTC above the cap at the cap), and the scenes where only the method, only the baseline, or both
    have none in any seed.
    Where one side of a few scenes never meets anyone, the capped mean swings with the cap and these show by
    how much; other columns get NaN there.
    """
    import pandas as pd

    episodes = _protocols(upgrade_legacy_columns(episodes))
    ok = episodes[episodes["status"] == "ok"]
    known = set(ok["method"])
    for method, baseline in pairs:
        for name in (method, baseline):
            if name not in known:
                raise ValueError(f"paired_differences: no finished episode of method {name!r}; known: {sorted(known)}")
    rows = []
    for protocol, part in ok.groupby("protocol", sort=True):
        here = set(part["method"])
        for method, baseline in pairs:
            if method not in here or baseline not in here:
                continue
            for column in columns:
                a = scene_means(part[part["method"] == method], column, ttc_cap_s)
                b = scene_means(part[part["method"] == baseline], column, ttc_cap_s)
                both = pd.concat([a, b], axis=1, keys=["a", "b"]).dropna()
                diff = (both["a"] - both["b"]).to_numpy(np.float64)
                low, high = bootstrap_ci(diff)
                median_low, median_high = bootstrap_ci(diff, statistic="median")
                finite = _finite_pairs(part[part["method"] == method], part[part["method"] == baseline], column,
                                       ttc_cap_s)
                rows.append({"protocol": protocol, "method": method, "baseline": baseline, "metric": column,
                             "scenes": int(diff.size), "mean_diff": float(diff.mean()) if diff.size else np.nan,
                             "ci_low": low, "ci_high": high,
                             "median_diff": float(np.median(diff)) if diff.size else np.nan,
                             "median_ci_low": median_low, "median_ci_high": median_high,
                             "higher": int(np.sum(diff > 1e-9)), "equal": int(np.sum(np.abs(diff) <= 1e-9)),
                             "lower": int(np.sum(diff < -1e-9)), **finite})
    return pd.DataFrame(rows, columns=["protocol", "method", "baseline", "metric", "scenes", "mean_diff", "ci_low",
                                       "ci_high", "median_diff", "median_ci_low", "median_ci_high", "higher",
                                       "equal", "lower", *FINITE_PAIR_FIELDS])


def paired_records(table: Any) -> list[dict[str, Any]]:
    """``paired_differences`` rows as JSON-ready dicts: scene counts as ints, NaN as None, and the finite-pair
    fields only on the metrics that have them (``FINITE_PAIR_COLUMNS``), so no count reads 3.0 or NaN."""
    counts = {"scenes", "higher", "equal", "lower", "finite_scenes", "no_finite_method", "no_finite_baseline",
              "no_finite_both"}
    records = []
    for row in table.to_dict(orient="records"):
        if row.get("metric") not in FINITE_PAIR_COLUMNS:
            row = {k: v for k, v in row.items() if k not in FINITE_PAIR_FIELDS}
        records.append({k: _json_value(v, as_int=k in counts) for k, v in row.items()})
    return records


def _json_value(value: Any, as_int: bool) -> Any:
    if isinstance(value, float) and np.isnan(value):
        return None
    return int(value) if as_int else value


def _finite_pairs(method_episodes: Any, baseline_episodes: Any, column: str, ttc_cap_s: float) -> dict[str, float]:
    """``FINITE_PAIR_FIELDS`` of one pair and column (``paired_differences``); NaN for other columns."""
    import pandas as pd

    if column not in FINITE_PAIR_COLUMNS:
        return dict.fromkeys(FINITE_PAIR_FIELDS, np.nan)
    both = pd.concat([_finite_scene_means(method_episodes, column, ttc_cap_s),
                      _finite_scene_means(baseline_episodes, column, ttc_cap_s)],
                     axis=1, keys=["a", "b"]).dropna()  # scenes where both methods have a value (inf or finite)
    finite_a, finite_b = np.isfinite(both["a"].to_numpy()), np.isfinite(both["b"].to_numpy())
    diff = (both["a"] - both["b"]).to_numpy(np.float64)[finite_a & finite_b]
    low, high = bootstrap_ci(diff)
    return {"finite_scenes": int(diff.size), "finite_mean_diff": float(diff.mean()) if diff.size else np.nan,
            "finite_ci_low": low, "finite_ci_high": high, "no_finite_method": int(np.sum(~finite_a & finite_b)),
            "no_finite_baseline": int(np.sum(finite_a & ~finite_b)),
            "no_finite_both": int(np.sum(~finite_a & ~finite_b))}


def _finite_scene_means(episodes: Any, column: str, ttc_cap_s: float) -> Any:
    """Per scenario id, the mean of ``column`` over the seeds with a finite value, each at most ``ttc_cap_s``
    (DESIGN.md's TTC_min rule; no TTC escapes the cap); ``inf`` where every seed with a value has none finite
    (the ego met no one), NaN where no seed has one."""
    import pandas as pd

    values = episodes[column].to_numpy(np.float64) if column in episodes else np.full(len(episodes), np.nan)
    finite = pd.Series(np.where(np.isfinite(values), np.minimum(values, ttc_cap_s), np.nan), index=episodes.index)
    present = pd.Series(~np.isnan(values), index=episodes.index)
    groups = episodes["scenario_id"]
    means = finite.groupby(groups, sort=True).mean()
    has_value = present.groupby(groups, sort=True).any()
    return means.where(means.notna() | ~has_value, np.inf)


GAP_COLUMNS = ("critical_moments_at_fault", "collision_at_fault", "critical_moments")
"""The measures whose NOAP-to-full-obs gap a method's share is reported of: counts only (at-fault critical
moments, the at-fault collision rate, all-agent critical moments). No TTC: a capped TTC's gap is set by the cap
(a scene that meets no one enters at it), and the finite rule's gap by which scenes all three met someone, so
neither share is a share of a gain (``gap_closed`` refuses them)."""
GAP_HEADERS = {"critical_moments_at_fault": "gap share: Crit. M. a.f.", "collision_at_fault": "coll. a.f.",
               "critical_moments": "Crit. M."}
NO_SHARE_COLUMNS = frozenset({*CAPPED_COLUMNS, *FINITE_VARIANTS, "ttc_avg_s", "ttc_avg_at_fault_s",
                              "ttc_avg_conflict_s"})
"""TTC columns: ``gap_closed`` gives no share of them (see ``GAP_COLUMNS``)."""


def fieller_ratio_ci(numerator: np.ndarray, denominator: np.ndarray, level: float = 0.95
                     ) -> tuple[float, float, float, str]:
    """mean(numerator) / mean(denominator) of paired per-scene values, with Fieller's confidence interval.

    Fieller (1954), "Some problems in interval estimation", J. R. Stat. Soc. B 16(2):175-185; in the form of
    Franz (2007), "Ratios: a short guide to confidence limits and proper use" (arXiv:0710.2024). With the n paired
    values' means x, y, their sample (co)variances s_xx, s_yy, s_xy divided by n (the variances of the
    means) and t the two-sided Student-t quantile at n - 1 degrees of freedom, the interval is the set of
    ratios r with (x - r y)^2 <= t^2 (s_xx - 2 r s_xy + r^2 s_yy):

    1. a = y^2 - t^2 s_yy,  b = -2 (x y - t^2 s_xy),  c = x^2 - t^2 s_xx;
    2. a <= 0 (g = t^2 s_yy / y^2 >= 1: the denominator's own t interval holds 0): the set is unbounded,
       no interval (NaN, with the reason);
    3. else the interval is the roots (-b -+ sqrt(b^2 - 4ac)) / 2a (b^2 - 4ac >= 0 whenever a > 0).

    Unlike a percentile bootstrap of the ratio, it cannot blow up: it is bounded exactly when the
    denominator is clearly non-zero, and says so otherwise. Non-finite pairs are dropped first.

    Returns:
        (ratio, low, high, reason): reason is "" when the ratio and its interval are defined, else a few words
        ("Fieller CI unbounded", "denominator 0", "1 scene(s), need 2").
    """
    from scipy.stats import t as student_t

    numerator, denominator = np.asarray(numerator, np.float64), np.asarray(denominator, np.float64)
    keep = np.isfinite(numerator) & np.isfinite(denominator)
    numerator, denominator = numerator[keep], denominator[keep]
    n = numerator.size
    if n < 2:
        return (np.nan, np.nan, np.nan, f"{n} scene(s), need 2")
    x, y = float(numerator.mean()), float(denominator.mean())
    if y == 0:
        return (np.nan, np.nan, np.nan, "denominator 0")
    covariance = np.cov(numerator, denominator, ddof=1) / n  # (2, 2): variances of the two means
    s_xx, s_xy, s_yy = covariance[0, 0], covariance[0, 1], covariance[1, 1]
    t2 = float(student_t.ppf((1 + level) / 2, n - 1)) ** 2
    a, b, c = y * y - t2 * s_yy, -2.0 * (x * y - t2 * s_xy), x * x - t2 * s_xx  # step 1
    if a <= 0:  # step 2
        return (x / y, np.nan, np.nan, "Fieller CI unbounded")
    root = np.sqrt(max(b * b - 4 * a * c, 0.0))  # step 3
    return (x / y, float((-b - root) / (2 * a)), float((-b + root) / (2 * a)), "")


def gap_closed(episodes: Any, ttc_cap_s: float, baseline: str = GAP_BASELINE, bound: str = GAP_BOUND,
               columns: tuple[str, ...] = GAP_COLUMNS) -> Any:
    """Per protocol, method and measure: the share of the ``baseline``-to-``bound`` gap the method closes.

    On the scenes where the method, the baseline and the bound all have a value (seeds averaged per
    scene), share = mean(method - baseline) / mean(bound - baseline): 0 is the baseline, 1 the bound.
    ``gap`` (with ``gap_ci_low`` / ``gap_ci_high``, a percentile bootstrap over scenes) is
    mean(bound - baseline). The share is undefined (NaN, and ``share_reason`` says why) where the gap's CI
    holds zero ("gap CI holds 0"), or where Fieller's interval (``fieller_ratio_ci``, the share's 95 % CI) is
    unbounded ("Fieller CI unbounded").
    Protocols without both references give no rows; the references' own rows (0 and 1) are left out.
    Only counts have shares (``GAP_COLUMNS``): a TTC column (``NO_SHARE_COLUMNS``) raises ValueError.
    """
    import pandas as pd

    refused = [c for c in columns if c in NO_SHARE_COLUMNS]
    if refused:
        raise ValueError(f"gap_closed: no share of a TTC ({', '.join(refused)}): a capped TTC's gap is set by the "
                         f"cap; shares are of counts such as {', '.join(GAP_COLUMNS)}")
    episodes = _protocols(upgrade_legacy_columns(episodes))
    ok = episodes[episodes["status"] == "ok"]
    rows = []
    for protocol, part in ok.groupby("protocol", sort=True):
        methods = [m for m in dict.fromkeys(part["method"]) if m not in (baseline, bound)]
        if baseline not in set(part["method"]) or bound not in set(part["method"]):
            continue
        for column in columns:
            b = scene_means(part[part["method"] == baseline], column, ttc_cap_s)
            u = scene_means(part[part["method"] == bound], column, ttc_cap_s)
            for method in sorted(methods):
                m = scene_means(part[part["method"] == method], column, ttc_cap_s)
                both = pd.concat([m, b, u], axis=1, keys=["m", "b", "u"]).dropna()
                both = both[np.isfinite(both.to_numpy(np.float64)).all(axis=1)]
                gap = (both["u"] - both["b"]).to_numpy(np.float64)
                gap_low, gap_high = bootstrap_ci(gap)
                share, low, high, reason = fieller_ratio_ci((both["m"] - both["b"]).to_numpy(np.float64), gap)
                if gap.size and gap_low <= 0 <= gap_high:
                    reason = "gap CI holds 0"
                if reason:
                    share, low, high = np.nan, np.nan, np.nan
                rows.append({"protocol": protocol, "method": method, "metric": column, "scenes": int(gap.size),
                             "gap": float(gap.mean()) if gap.size else np.nan, "gap_ci_low": gap_low,
                             "gap_ci_high": gap_high, "share": share, "share_ci_low": low, "share_ci_high": high,
                             "share_reason": reason})
    return pd.DataFrame(rows, columns=["protocol", "method", "metric", "scenes", "gap", "gap_ci_low", "gap_ci_high",
                                       "share", "share_ci_low", "share_ci_high", "share_reason"])


def share_text(share: float, low: float, high: float, reason: str, width: int = 6) -> str:
    """A share with its CI, or a dash with the reason it is undefined."""
    if reason or not np.isfinite(share):
        return f"- ({reason or 'undefined'})"
    return f"{share:+{width}.2f} [{low:+.2f}, {high:+.2f}]"


def format_gap_closed(table: Any, baseline: str = GAP_BASELINE, bound: str = GAP_BOUND) -> str:
    """``gap_closed`` as text: per protocol the gap itself, then each method's share of it (or why none)."""
    if len(table) == 0:
        return (f"Share of the {baseline} -> {bound} gap: not available (the run needs {baseline}, {bound} and "
                "another method under one protocol).")
    lines = [f"Share of the {baseline} -> {bound} gap closed (0 = {baseline}, 1 = {bound}; mean(method - {baseline}) / "
             f"mean({bound} - {baseline}) over scenes; gap 95% CI: percentile bootstrap over scenes; share 95% CI: "
             "Fieller's; a dash where the gap's CI holds 0; counts only, no TTC)"]
    w = _name_width(table["method"])
    for (protocol, metric), part in table.groupby(["protocol", "metric"], sort=False):
        first = part.iloc[0]
        lines.append(f"{_short_protocol(protocol):<6} {metric:<26} gap {first['gap']:+8.3f} "
                     f"[{first['gap_ci_low']:+7.3f}, {first['gap_ci_high']:+7.3f}] n={first['scenes']} scenes")
        for _, r in part.iterrows():
            lines.append(f"{'':<6} {'':<26} {r['method']:>{w}} "
                         + share_text(r["share"], r["share_ci_low"], r["share_ci_high"], r.get("share_reason", "")))
    return "\n".join(lines)


def format_paired(table: Any, ttc_cap_s: float) -> str:
    """``paired_differences`` as text, one line per (protocol, pair, metric)."""
    lines = [f"Per-scene paired differences (method - baseline, each scene with itself under the same protocol; seeds "
             f"averaged per scene; TTC cap {ttc_cap_s:g} s; 95% CI of the mean and of the median: percentile bootstrap "
             "over scenes; scenes higher / equal / lower)"]
    wm, wb = _name_width(table["method"]), _name_width(table["baseline"])
    for _, r in _protocols(table).iterrows():
        lines.append(f"{_short_protocol(r['protocol']):<6} {r['method']:>{wm}} - {r['baseline']:<{wb}} "
                     f"{r['metric']:<26} {r['mean_diff']:+9.3f} "
                     f"[{r['ci_low']:+8.3f}, {r['ci_high']:+8.3f}]  median {r['median_diff']:+8.3f} "
                     f"[{r['median_ci_low']:+7.3f}, {r['median_ci_high']:+7.3f}]  "
                     f"n={r['scenes']:<3} "
                     f"{r['higher']}/{r['equal']}/{r['lower']}")
        if r["metric"] in FINITE_PAIR_COLUMNS:
            lines.append(f"{'':<6} {'':>{wm}}   {'':<{wb}} {'  finite pairs':<26} "
                         f"{r['finite_mean_diff']:+9.3f} [{r['finite_ci_low']:+8.3f}, {r['finite_ci_high']:+8.3f}]  "
                         f"n={int(r['finite_scenes'])}; no finite TTC: "
                         f"{r['method']} only {int(r['no_finite_method'])}, "
                         f"{r['baseline']} only {int(r['no_finite_baseline'])}, both {int(r['no_finite_both'])}")
    return "\n".join(lines)
