"""``riskmap report DIR``: one self-contained HTML page for a run or a sweep, and the same numbers as frames.

``report_frames(DIR)`` (the pandas API) returns every table of the page as a DataFrame:

- ``table_one``: Table I per (point, protocol, method): means over scenes with 95 % bootstrap CIs,
  the all-agent columns, the at-fault ones (nuPlan's rule), collisions, the share of the
  NOAP-to-full-obs gap and the paper's numbers beside them (``results.tables.table_one``; ``point_id`` is "" for a run);
- ``paired``: per-scene paired differences (``results.tables.paired_differences``) per point and protocol;
- ``sweep_curves``: for a sweep, per (knob, value, protocol, method, metric) the mean over scenes and
  its CI, the other knobs pooled;
- ``per_scene``: one row per episode with its headline metrics and the paths of its files;
- ``table_two``: Table II when the directory holds ``table_two.json`` (``riskmap report generation --json``).

``write_report`` draws the figures (PNG, base64 inline; the episode animations as GIFs) into one
``report.html`` that needs no network and opens from disk. Only the record types, pandas and
matplotlib: the animations come from ``sim.animate`` when the caller passes ``animate``.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from results.store import (
    MANIFEST_NAME,
    ResultStore,
    episode_key,
    is_sweep,
    load,
    load_steps,
    point_dirs,
    sweep_info,
)
from results.tables import (
    AT_FAULT_COLUMNS,
    AT_FAULT_HEADERS,
    FINITE_PAIR_COLUMNS,
    GAP_BASELINE,
    GAP_BOUND,
    GAP_COLUMNS,
    PAPER_TABLE_I,
    PROGRESS_COLUMNS,
    PROGRESS_HEADERS,
    TABLE_I_COLUMNS,
    TABLE_I_HEADERS,
    paired_differences,
    paired_records,
    scene_means,
    table_one,
    table_one_notes,
)

REPORT_NAME = "report.html"
COLLISION_HEADERS = {"collision": "collisions [episodes]", "collision_at_fault": "at fault [episodes]"}
GAP_HEADERS = {"critical_moments_at_fault": "gap share: Crit. Moments a.f.", "collision_at_fault":
               "gap share: collisions a.f.", "critical_moments": "gap share: Crit. Moments"}
HIGHER_IS_BETTER = {"ttc_min_s": True, "ttc_avg_s": True, "risk_score": False, "critical_moments": False}
DEFAULT_PAIRS = (("ours", "noap"), ("o-risk", "noap"), ("ours", "o-risk"), ("srq-p", "noap"), ("opbp", "noap"),
                 ("full-obs", "noap"))
WORST_SCENES = 3


def _runs(run_dir: Path) -> dict[str, Path]:
    """point id -> run directory ("" -> the directory itself for a run)."""
    if is_sweep(run_dir):
        return point_dirs(run_dir)
    if not (run_dir / MANIFEST_NAME).is_file():
        raise ValueError(f"{run_dir}: neither a run (no {MANIFEST_NAME}) nor a sweep directory")
    return {"": run_dir}


def _cap(manifests: dict[str, Any], ttc_cap_s: float | None) -> float:
    if ttc_cap_s is not None:
        return float(ttc_cap_s)
    caps = {float(m.config.get("ttc_cap_s", 10.0)) for m in manifests.values()}
    return caps.pop() if len(caps) == 1 else max(caps)


def report_frames(run_dir: str | Path, ttc_cap_s: float | None = None,
                  pairs: tuple[tuple[str, str], ...] = DEFAULT_PAIRS) -> dict[str, Any]:
    """Every table of the report as a pandas DataFrame (see the module docstring); ``ttc_cap`` is a float."""
    import pandas as pd

    run_dir = Path(run_dir)
    runs = _runs(run_dir)
    manifests = {pid: ResultStore(d).manifest() for pid, d in runs.items()}
    cap = _cap(manifests, ttc_cap_s)
    episodes = {pid: load(d) for pid, d in runs.items()}
    knobs = sweep_info(run_dir)["knobs"] if is_sweep(run_dir) else []
    tables, paired_rows, scene_rows = [], [], []
    for pid, frame in episodes.items():
        if not len(frame):
            continue
        table = table_one(frame, cap)
        table.insert(0, "point_id", pid)
        tables.append(table)
        for _protocol, group in frame.groupby("protocol", sort=True):
            known = set(group.loc[group["status"] == "ok", "method"])
            usable = [p for p in pairs if p[0] in known and p[1] in known]
            if usable:
                diff = paired_differences(group, usable, cap)  # carries its protocol column
                diff.insert(0, "point_id", pid)
                paired_rows.append(diff)
        prefix = f"points/{pid}/" if pid else ""
        for row in frame.to_dict("records"):
            key = episode_key(row["scenario_id"], row["method"], row["protocol"], row["seed"])
            record = {"point_id": pid, **{f"knob.{k}": row.get(f"knob.{k}") for k in knobs},
                      "protocol": row["protocol"], "scenario_id": row["scenario_id"], "method": row["method"],
                      "seed": int(row["seed"]), "status": row["status"], "error": row.get("error")}
            for column in TABLE_I_COLUMNS:
                record[column] = float(row.get(column, np.nan)) if row["status"] == "ok" else np.nan
            record["episode_file"] = f"{prefix}episodes/{key}.parquet"
            replay = runs[pid] / "sumo" / key / "replay.sumocfg"
            record["replay_sumocfg"] = f"{prefix}sumo/{key}/replay.sumocfg" if replay.is_file() else ""
            scene_rows.append(record)
    frames: dict[str, Any] = {
        "ttc_cap_s": cap,
        "table_one": pd.concat(tables, ignore_index=True) if tables else pd.DataFrame(),
        "paired": pd.concat(paired_rows, ignore_index=True) if paired_rows else pd.DataFrame(),
        "per_scene": pd.DataFrame(scene_rows),
        "sweep_curves": _sweep_curves(episodes, knobs, cap),
        "table_two": _table_two(run_dir),
    }
    return frames


def _sweep_curves(episodes: dict[str, Any], knobs: list[str], cap: float) -> Any:
    import pandas as pd

    from results.tables import bootstrap_ci

    frames = [f for f in episodes.values() if len(f)]
    if not knobs or not frames:
        return pd.DataFrame()
    rows = pd.concat(frames, ignore_index=True)
    rows = rows[rows["status"] == "ok"]
    out = []
    for knob in knobs:
        column = f"knob.{knob}"
        for (value, protocol, method), group in rows.groupby([column, "protocol", "method"], sort=True):
            for metric in TABLE_I_COLUMNS:
                # one value per (scene, other knobs' point): the seeds of a scene averaged first
                per_point = [scene_means(g, metric, cap) for _, g in group.groupby("point_id")]
                values = np.concatenate([v.to_numpy(np.float64) for v in per_point]) if per_point else np.zeros(0)
                values = values[np.isfinite(values)]
                low, high = bootstrap_ci(values)
                out.append({"knob": knob, "value": value, "protocol": protocol, "method": method, "metric": metric,
                            "mean": float(values.mean()) if values.size else np.nan, "ci_low": low, "ci_high": high,
                            "n": int(values.size)})
    return pd.DataFrame(out)


def _table_two(run_dir: Path) -> Any:
    import pandas as pd

    path = run_dir / "table_two.json"
    if not path.is_file():
        return pd.DataFrame()
    data = json.loads(path.read_text())
    return pd.DataFrame([{"generator": name, **values} for name, values in data.items()])


def report_json(run_dir: str | Path, ttc_cap_s: float | None = None) -> dict[str, Any]:
    """``report_frames`` as JSON-ready data (lists of records), for ``riskmap report DIR --json``."""
    frames = report_frames(run_dir, ttc_cap_s)
    out: dict[str, Any] = {"ttc_cap_s": frames.pop("ttc_cap_s")}
    for name, frame in frames.items():
        if not len(frame):
            out[name] = []
        elif name == "paired":  # ints for counts, finite-pair fields only where they apply
            out[name] = paired_records(frame)
        else:
            out[name] = json.loads(frame.to_json(orient="records"))
    return out


# --------------------------------------------------------------------------------------------
# HTML
# --------------------------------------------------------------------------------------------


def _png(figure: Any) -> str:
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=90, bbox_inches="tight")
    plt.close(figure)
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode()


def _img(src: str, alt: str) -> str:
    return f'<img src="{src}" alt="{html.escape(alt)}">'


def _num(value: Any, digits: int = 2) -> str:
    try:
        value = float(value)
    except (TypeError, ValueError):
        return html.escape(str(value))
    if math.isnan(value):
        return "–"
    if math.isinf(value):
        return "∞" if value > 0 else "-∞"
    return f"{value:.{digits}f}"


def _with_ci(row: Any, column: str) -> str:
    return (f"{_num(row.get(column, np.nan))} <small>[{_num(row.get(f'{column}_ci_low', np.nan))}, "
            f"{_num(row.get(f'{column}_ci_high', np.nan))}]</small>")


def _unit(metric: str) -> str:
    """A metric's unit as an axis or header reads it (``results.metrics.METRICS``)."""
    from results.metrics import METRICS
    from results.plots import UNIT_WORDS

    unit = METRICS[metric].unit if metric in METRICS else "-"
    return UNIT_WORDS.get(unit, unit)


def _reason(row: Any, column: str) -> str:
    reason = row.get(f"{column}_reason", "")
    return reason if isinstance(reason, str) else ""


def _share_cell(row: Any, column: str, percent: bool = False) -> str:
    """A share with its CI, or a dash with the reason it is undefined (``results.tables.gap_closed``)."""
    value, reason = row.get(column, np.nan), _reason(row, column)
    if reason or not np.isfinite(float(value)):
        return (f'<td class="undefined" title="{html.escape(reason)}">– '
                f'<small>({html.escape(reason or "n/a")})</small></td>')
    scale, digits = (100.0, 1) if percent else (1.0, 2)
    return (f"<td>{_num(scale * value, digits)} <small>[{_num(scale * row[f'{column}_ci_low'], digits)}, "
            f"{_num(scale * row[f'{column}_ci_high'], digits)}]</small></td>")


def _table_one_html(table: Any, pid: str, protocol: str) -> str:
    """Table I of one point and protocol: the paper's columns (ours [CI] | paper), the at-fault ones beside
    progress (m, and % of NOAP's paired over scenes), collisions, and each method's share of the
    NOAP-to-full-obs gap where both references ran (a dash with the reason where it is undefined). Every
    header has its unit; ``episodes`` and ``scenes`` are both counted, the CIs being over scenes."""
    gap_columns = [c for c in GAP_COLUMNS if f"gap_share_{c}" in table]
    progress = [c for c in PROGRESS_COLUMNS if c in table]
    head = "".join(f"<th>{TABLE_I_HEADERS[c]}<br><small>ours [95% CI] | paper</small></th>" for c in TABLE_I_COLUMNS)
    head += "".join(f"<th>{AT_FAULT_HEADERS[c]}<br><small>[95% CI]</small></th>" for c in AT_FAULT_COLUMNS)
    head += "".join(f"<th>{PROGRESS_HEADERS[c]}<br><small>[95% CI]</small></th>" for c in progress)
    if "progress_share_noap" in table:
        head += (f"<th>{PROGRESS_HEADERS['progress_share_noap']}<br><small>paired over scenes [Fieller 95% CI]"
                 "</small></th>")
    head += "".join(f"<th>{COLLISION_HEADERS[c]}</th>" for c in COLLISION_HEADERS)
    head += "".join(f"<th>{GAP_HEADERS[c]} [–]<br><small>[Fieller 95% CI]</small></th>" for c in gap_columns)
    rows = []
    for _, row in table.iterrows():
        cells = []
        for c in TABLE_I_COLUMNS:
            attrs = (f'data-point="{html.escape(pid)}" data-protocol="{html.escape(protocol)}" '
                     f'data-method="{html.escape(str(row["method"]))}" data-metric="{c}"')
            paper = row[f"paper_{c}"]
            cells.append(f'<td><span class="t1" {attrs} data-value="{float(row[c])!r}">{_num(row[c])}</span> '
                         f'<small>[{_num(row[f"{c}_ci_low"])}, {_num(row[f"{c}_ci_high"])}]</small> | '
                         f'<span class="paper">{_num(paper)}</span></td>')
        cells += [f"<td>{_with_ci(row, c)}</td>" for c in (*AT_FAULT_COLUMNS, *progress)]
        if "progress_share_noap" in table:
            cells.append(_share_cell(row, "progress_share_noap", percent=True))
        cells += [f"<td>{_num(row.get(c, np.nan), 0)}</td>" for c in COLLISION_HEADERS]
        reference = str(row["method"]) in (GAP_BASELINE, GAP_BOUND)
        cells += ["<td><small>reference</small></td>" if reference else _share_cell(row, f"gap_share_{c}")
                  for c in gap_columns]
        rows.append(f"<tr><th>{html.escape(str(row['method']))}</th><td>{row['episodes']}</td>"
                    f"<td>{row['scenes']}</td><td>{row['failed']}</td>{''.join(cells)}</tr>")
    return (f'<table class="table-one" data-point="{html.escape(pid)}" data-protocol="{html.escape(protocol)}">'
            f"<tr><th>method</th><th>episodes</th><th>scenes<br><small>n of each CI</small></th><th>failed</th>"
            f"{head}</tr>{''.join(rows)}</table>")


def _paper_table() -> str:
    rows = "".join(f"<tr><th>{m}</th>" + "".join(f"<td>{v[c]:.2f}</td>" for c in TABLE_I_COLUMNS) + "</tr>"
                   for m, v in PAPER_TABLE_I.items())
    head = "".join(f"<th>{TABLE_I_HEADERS[c]}</th>" for c in TABLE_I_COLUMNS)
    return f"<table><tr><th>paper (WOMD, open loop)</th>{head}</tr>{rows}</table>"


def _finite_pairs_cell(row: Any) -> str:
    """A minimum TTC's pairing by DESIGN.md's rule (``results.tables.FINITE_PAIR_FIELDS``); empty elsewhere."""
    if row.metric not in FINITE_PAIR_COLUMNS:
        return ""
    return (f"{_num(row.finite_mean_diff, 3)} [{_num(row.finite_ci_low, 3)}, {_num(row.finite_ci_high, 3)}] "
            f"n={int(row.finite_scenes)}; {int(row.no_finite_method)} / {int(row.no_finite_baseline)} / "
            f"{int(row.no_finite_both)}")


def _forest(paired: Any, title: str) -> str:
    import tempfile

    import matplotlib.pyplot as plt

    from results.plots import paired_figure

    with tempfile.TemporaryDirectory() as folder:
        path = paired_figure(paired, Path(folder) / "forest.png", title=title)
        data = Path(path).read_bytes()
    plt.close("all")
    return "data:image/png;base64," + base64.b64encode(data).decode()


def _knob_figure(curves: Any, knob: str, metric: str) -> str:
    return _png(knob_figure(curves, knob, metric))


def knob_figure(curves: Any, knob: str, metric: str) -> Any:
    """One metric's mean over scenes (95 % CI) against one knob's values, per protocol, one line per method.

    TTC axes are symmetric-log (``results.plots.ttc_axis``) and say so in their label. Returns the figure.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from results.plots import is_ttc, ttc_axis

    data = curves[(curves["knob"] == knob) & (curves["metric"] == metric)]
    protocols = sorted(data["protocol"].unique())
    figure, axes = plt.subplots(1, len(protocols), figsize=(4.2 * len(protocols), 3.0), squeeze=False)
    for ax, protocol in zip(axes[0], protocols, strict=True):
        part = data[data["protocol"] == protocol]
        values = sorted(part["value"].unique(), key=lambda v: (isinstance(v, str), v))
        x = {v: i for i, v in enumerate(values)}
        methods = sorted(part["method"].unique())
        for j, (method, group) in enumerate(part.groupby("method", sort=True)):
            offset = (j - (len(methods) - 1) / 2) * 0.06
            xs = np.array([x[v] for v in group["value"]]) + offset
            mean = group["mean"].to_numpy(np.float64)
            err = np.vstack([mean - group["ci_low"].to_numpy(np.float64), group["ci_high"].to_numpy(np.float64) - mean])
            ax.errorbar(xs, mean, yerr=np.nan_to_num(err), marker="o", capsize=3, label=method)
        ax.set_xticks(range(len(values)), [str(v) for v in values])
        ax.set_xlabel(knob)
        ax.set_title(f"{protocol}", fontsize=9)
        label = TABLE_I_HEADERS[metric] + (" ↑" if HIGHER_IS_BETTER[metric] else " ↓")
        ax.set_ylabel(label + (f"\n({ttc_axis(ax)})" if is_ttc(metric) else ""))
        if is_ttc(metric):  # a TTC is never negative; headroom above a method at the cap
            highs = part["ci_high"].to_numpy(np.float64)
            ax.set_ylim(0.0, 1.8 * max(float(np.nanmax(highs)) if np.isfinite(highs).any() else 1.0, 1.0))
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7)
    figure.suptitle(f"{TABLE_I_HEADERS[metric]} across {knob} (mean over scenes, 95% CI)", fontsize=10, y=1.06)
    return figure


def profile_figure(panels: list[tuple[str, Any]], method: str, protocol: str) -> Any:
    """Velocity-distance profiles of ``method``'s worst scenes: one panel per scene, one line per episode.

    Each (method, seed) of a panel's step rows is its own line (a method's seeds joined into one line would
    draw a stroke from one episode's end back to the next one's start); ``method`` is drawn thick, one colour
    per method, its seeds in that colour. Returns the matplotlib figure.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, len(panels), figsize=(4.0 * len(panels), 3.0), squeeze=False)
    colours = plt.get_cmap("tab10")
    names = sorted({str(m) for _, part in panels for m in part["method"]})
    for ax, (title, part) in zip(axes[0], panels, strict=True):
        keys = ["method", "seed"] if "seed" in part else ["method"]
        order = [*keys, "step"] if "step" in part else keys
        labelled: set[str] = set()
        for key, group in part.sort_values(order, kind="stable").groupby(keys, sort=True):
            other = str(key[0] if isinstance(key, tuple) else key)
            ax.plot(group["ego_s_m"], group["ego_speed_mps"], color=colours(names.index(other) % 10),
                    linewidth=2.2 if other == method else 1.0, alpha=1.0 if other == method else 0.6,
                    label=None if other in labelled else other)
            labelled.add(other)
        ax.set_title(title, fontsize=8)
        ax.set_xlabel("distance along path [m]")
        ax.set_ylabel("speed [m/s]")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7, title="method (one line per seed)", title_fontsize=7)
    figure.suptitle(f"{method} ({protocol}): velocity-distance profiles of its {len(panels)} worst scenes "
                    "(lowest TTC_min), every method, one line per episode", fontsize=9, y=1.04)
    return figure


def _profile_figure(panels: list[tuple[str, Any]], method: str, protocol: str) -> str:
    return _png(profile_figure(panels, method, protocol))


CSS = """body{font-family:sans-serif;margin:2em;max-width:1400px;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em;font-size:13px}td,th{border:1px solid #ccc;padding:3px 6px}
th{background:#f3f3f3;text-align:left}small{color:#666}.paper{color:#777}img{max-width:100%;margin:4px 0}
figure{display:inline-block;margin:4px;vertical-align:top}
details{margin:0.5em 0}summary{cursor:pointer;font-weight:bold}.failed{color:#b00}code{font-size:12px}"""


def write_report(run_dir: str | Path, out: str | Path | None = None, ttc_cap_s: float | None = None,
                 animate: Callable[[Path, str, str, Path], Path] | None = None, max_animations: int = 15,
                 pairs: tuple[tuple[str, str], ...] = DEFAULT_PAIRS, progress: bool = False) -> Path:
    """Write ``report.html`` for the run or sweep at ``run_dir`` (default ``run_dir/report.html``).

    Args:
        animate: ``(episode run dir, episode key, scenario id, gif path) -> gif path`` for the closed-loop episodes
            of the worst scenes (e.g. ``sim.animate.animate_episode`` with the scene); None: no animations.
        max_animations: animations at most (each is one GIF inline).
        progress: a tqdm bar on stderr, one step per table and figure (a sweep's page takes minutes).
    """
    from tqdm import tqdm

    run_dir = Path(run_dir)
    out = Path(out) if out is not None else run_dir / REPORT_NAME
    bar = tqdm(total=1, desc="report", unit="part", disable=not progress, file=sys.stderr, dynamic_ncols=True)
    bar.set_postfix_str("tables")
    try:
        return _write_report(run_dir, out, ttc_cap_s, animate, max_animations, pairs, bar)
    finally:
        bar.close()


def _step(bar: Any, what: str) -> None:
    """One part of the page done (``write_report``'s progress bar)."""
    bar.set_postfix_str(what, refresh=False)
    bar.update(1)


def _write_report(run_dir: Path, out: Path, ttc_cap_s: float | None, animate: Any, max_animations: int,
                  pairs: tuple[tuple[str, str], ...], bar: Any) -> Path:
    frames = report_frames(run_dir, ttc_cap_s, pairs)
    curves, paired, per_scene = frames["sweep_curves"], frames["paired"], frames["per_scene"]
    knobs = sorted(set(curves["knob"])) if len(curves) else []
    methods = per_scene[per_scene["status"] == "ok"].groupby(["protocol", "method"]).ngroups if len(per_scene) else 0
    closed = (per_scene[(per_scene["status"] == "ok") & (per_scene["protocol"] == "closed_loop")]["method"].nunique()
              if len(per_scene) else 0)
    animations = min(max_animations, WORST_SCENES * closed) if animate is not None else 0
    bar.total = (1 + len(knobs) * len(TABLE_I_COLUMNS) + (paired.groupby(["point_id", "protocol"]).ngroups
                                                          if len(paired) else 0) + methods + animations + 1)
    _step(bar, "tables")
    cap = frames["ttc_cap_s"]
    runs = _runs(run_dir)
    sweep = is_sweep(run_dir)
    info = sweep_info(run_dir) if sweep else None
    labels = {p["point_id"]: ", ".join(f"{k} = {v}" for k, v in p["knobs"].items()) for p in info["points"]} \
        if info else {"": ""}
    parts = [f"<h1>riskmap {'sweep' if sweep else 'run'} report: {html.escape(run_dir.name)}</h1>",
             f"<p>{len(frames['per_scene'])} episode(s); TTC cap {cap:g} s. Means over scenes (a scene's seeds "
             "averaged first); 95% CI: percentile bootstrap over scenes. The paper's numbers (WOMD, 100 validation "
             "scenes, open loop) stand beside both protocols' rows.</p>"]
    # Table I
    parts.append("<h2>Table I</h2>")
    table = frames["table_one"]
    for pid in runs:
        sub = table[table["point_id"] == pid] if len(table) else table
        if sweep:
            parts.append(f"<h3>point {pid}: {html.escape(labels.get(pid, ''))}</h3>")
        for protocol, group in sub.groupby("protocol", sort=True) if len(sub) else []:
            parts.append(f"<h4>{html.escape(str(protocol))}</h4>" + _table_one_html(group, pid, str(protocol)))
    parts.append("<details><summary>the paper's Table I</summary>" + _paper_table() + "</details>")
    parts.append("<p><small>All-agent columns as the paper's; at-fault columns: TTC_min, TTC_avg and Critical "
                 "Moments over the (step, agent) pairs nuPlan's rule counts against the ego, beside progress; "
                 "collisions, and those at fault; gap share: the method's share of the NOAP-to-full-observability "
                 "gap (0 = NOAP, 1 = full-obs; where both ran; counts only), a dash with the reason where the gap's "
                 "own CI holds 0.</small></p>")
    if len(table):
        notes = "".join(f"<li>{html.escape(line)}</li>" for line in table_one_notes(table, cap))
        parts.append(f"<details><summary>how each column of Table I is computed</summary><ul>{notes}</ul></details>")
    # sweep curves
    curves = frames["sweep_curves"]
    if len(curves):
        parts.append("<h2>Across the knobs</h2>")
        for knob in info["knobs"]:
            for metric in TABLE_I_COLUMNS:
                parts.append(_img(_knob_figure(curves, knob, metric), f"{metric} across {knob}"))
                _step(bar, f"{metric} across {knob}")
    # paired
    paired = frames["paired"]
    if len(paired):
        parts.append("<h2>Paired differences (per scene, method − baseline)</h2>")
        for (pid, protocol), group in paired.groupby(["point_id", "protocol"], sort=False):
            title = f"{protocol}" + (f", point {pid}" if pid else "")
            parts.append(f"<details{' open' if not sweep else ''}><summary>{html.escape(title)}</summary>")
            parts.append(_img(_forest(group, title), f"forest plot {title}"))
            _step(bar, f"forest plot {title}")
            rows = "".join(f"<tr><td>{r.method} − {r.baseline}</td><td>{r.metric} [{_unit(r.metric)}]</td>"
                           f"<td>{_num(r.mean_diff, 3)}</td>"
                           f"<td>[{_num(r.ci_low, 3)}, {_num(r.ci_high, 3)}]</td><td>{_num(r.median_diff, 3)}</td>"
                           f"<td>[{_num(r.median_ci_low, 3)}, {_num(r.median_ci_high, 3)}]</td><td>{r.scenes}</td>"
                           f"<td>{r.higher}/{r.equal}/{r.lower}</td><td>{_finite_pairs_cell(r)}</td></tr>"
                           for r in group.itertuples())
            parts.append("<table><tr><th>pair</th><th>metric [unit]</th><th>mean diff</th><th>95% CI</th>"
                         "<th>median diff</th>"
                         "<th>95% CI</th><th>scenes</th><th>higher/equal/lower</th>"
                         "<th>finite pairs (a TTC above the cap at the cap): mean [95% CI] n; no finite TTC: "
                         "method / baseline / both</th>"
                         f"</tr>{rows}</table></details>")
    # Table II
    if len(frames["table_two"]):
        two = frames["table_two"]
        head = "".join(f"<th>{html.escape(c)}</th>" for c in two.columns)
        body = "".join("<tr>" + "".join(f"<td>{_num(v) if not isinstance(v, str) else html.escape(v)}</td>"
                                        for v in row) + "</tr>" for row in two.itertuples(index=False))
        parts.append(f"<h2>Table II (hidden-agent generation)</h2><table><tr>{head}</tr>{body}</table>")
    # worst scenes: profiles and animations
    parts.append(_worst_scenes(runs, frames["per_scene"], cap, animate, max_animations, out.parent, bar))
    # per-scene table
    parts.append(_per_scene_html(frames["per_scene"], run_dir, out.parent))
    # manifest
    parts.append("<h2>Manifest</h2>")
    for pid, directory in runs.items():
        manifest = ResultStore(directory).manifest()
        parts.append(f"<details><summary>{'point ' + pid if pid else 'run'}: code {html.escape(manifest.code_version)}"
                     f", config {manifest.config_hash}</summary><pre>"
                     + html.escape(json.dumps({"code_version": manifest.code_version,
                                               "library_versions": manifest.library_versions,
                                               "config": manifest.config, "seeds": manifest.seeds,
                                               "scenario_hashes": manifest.scenario_hashes}, indent=1, default=str))
                     + "</pre></details>")
    if info:
        parts.append("<details><summary>sweep spec and engine runs</summary><pre>"
                     + html.escape(json.dumps({"spec": info["spec"], "runs": info["runs"]}, indent=1, default=str))
                     + "</pre></details>")
    page = (f"<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>riskmap report "
            f"{html.escape(run_dir.name)}</title><style>{CSS}</style></head><body>{''.join(parts)}</body></html>")
    out.parent.mkdir(parents=True, exist_ok=True)
    temporary = out.with_name(f".{out.name}.tmp")
    temporary.write_text(page, encoding="utf-8")
    temporary.replace(out)
    bar.n = max(bar.total - 1, bar.n)  # parts that drew nothing (a failed animation) are done too
    _step(bar, "written")
    return out


def _worst_scenes(runs: dict[str, Path], per_scene: Any, cap: float, animate: Any, max_animations: int,
                  out_dir: Path, bar: Any) -> str:
    """Velocity-distance profiles and (closed loop) animations of each method's three worst scenes.

    Worst: lowest TTC_min (capped, seeds averaged), over every point of a sweep; a scene's panel shows
    every method at that scene and point, the method in question drawn thick.
    """
    rows = per_scene[per_scene["status"] == "ok"] if len(per_scene) else per_scene
    if not len(rows):
        return ""
    parts = ["<h2>Worst scenes per method</h2><p>Each method's three scenes with the lowest TTC_min (over every "
             "point of a sweep): velocity-distance profiles of every method there, and for the closed loop the "
             "episode animated (roads, occluders, field of view, hidden agents).</p>"]
    steps: dict[str, Any] = {}
    animations = 0
    for (protocol, method), group in rows.groupby(["protocol", "method"], sort=True):
        capped = group.assign(v=np.minimum(group["ttc_min_s"].to_numpy(np.float64), cap))
        worst = (capped.groupby(["point_id", "scenario_id"])["v"].mean().sort_values(kind="stable")
                 .index[:WORST_SCENES].tolist())  # [(point, scene)]
        panels = []
        for pid, scene in worst:
            if pid not in steps:
                steps[pid] = load_steps(runs[pid])
            frame = steps[pid]
            if len(frame) and "ego_s_m" in frame:
                panels.append((f"{scene}" + (f"\n{pid}" if pid else ""),
                               frame[(frame["scenario_id"] == scene) & (frame["protocol"] == protocol)]))
        if panels:
            parts.append(_img(_profile_figure(panels, method, protocol), f"profiles {method} {protocol}"))
        _step(bar, f"profiles {method} {protocol}")
        if animate is None or protocol != "closed_loop":
            continue
        for pid, scene in worst:
            if animations >= max_animations:
                break
            seed = int(group.loc[(group["scenario_id"] == scene) & (group["point_id"] == pid), "seed"].iloc[0])
            key = episode_key(scene, method, protocol, seed)
            gif = out_dir / ".report-animations" / f"{pid or 'run'}-{key}.gif"
            try:
                animate(runs[pid], key, scene, gif)
            except (ValueError, OSError) as error:
                parts.append(f'<p class="failed">no animation of {html.escape(key)}: '
                             f"{html.escape(str(error))}</p>")
                continue
            data = base64.b64encode(gif.read_bytes()).decode()
            gif.unlink()
            animations += 1
            _step(bar, f"animation {key}")
            parts.append(f"<figure>{_img('data:image/gif;base64,' + data, 'animation ' + key)}"
                         f"<figcaption><code>{html.escape(key)}</code>{' at ' + pid if pid else ''}</figcaption>"
                         "</figure>")
    folder = out_dir / ".report-animations"
    if folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()
    return "".join(parts)


def _per_scene_html(per_scene: Any, run_dir: Path, out_dir: Path) -> str:
    if not len(per_scene):
        return ""
    import os

    base = os.path.relpath(run_dir, out_dir)
    prefix = "" if base == "." else base + "/"
    knobs = [c for c in per_scene.columns if c.startswith("knob.")]
    head = "".join(f"<th>{html.escape(c)}</th>" for c in
                   ["point", *knobs, "protocol", "scene", "method", "seed", "status",
                    *(TABLE_I_HEADERS[c] for c in TABLE_I_COLUMNS), "files"])
    rows = []
    for r in per_scene.to_dict("records"):
        links = f'<a href="{html.escape(prefix + r["episode_file"])}">episode</a>'
        if r["replay_sumocfg"]:
            links += f' <a href="{html.escape(prefix + r["replay_sumocfg"])}">replay.sumocfg</a>'
        status = (html.escape(r["status"]) if r["status"] == "ok"
                  else f'<span class="failed" title="{html.escape(str(r["error"]))}">{html.escape(r["status"])}</span>')
        cells = [r["point_id"], *(r[k] for k in knobs), r["protocol"], r["scenario_id"], r["method"], r["seed"]]
        rows.append("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in cells) + f"<td>{status}</td>"
                    + "".join(f"<td>{_num(r[c])}</td>" for c in TABLE_I_COLUMNS) + f"<td>{links}</td></tr>")
    return (f"<h2>Episodes</h2><details><summary>{len(rows)} episode(s), each linked to its files</summary>"
            f"<table class=\"per-scene\"><tr>{head}</tr>{''.join(rows)}</table></details>")
