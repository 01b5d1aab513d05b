"""Whole shards -> one SUMO network per scenario, a report row per scenario, a summary table.

The work is split so that any executor can run it:

1. ``list_tasks`` scans the inputs (files, directories, globs; gzip or not) once in the caller and
   makes one small, picklable ``SceneTask`` per record: the shard path, the record index and its
   byte offset in the (uncompressed) stream. Records whose framing or CRC is broken, and repeated
   scenario ids, become failure rows at once.
2. ``convert_task`` (module level, for worker processes) reads its one record again at its
   offset, decodes it, converts it into ``<out>/<scenario_id>/`` and returns the report as a
   JSON-ready dict (plus ``source``, ``seconds`` and, when asked, the replay check and picture).
3. ``failure_row`` turns an error into a row with the same keys; ``summary_rows`` and
   ``write_summary`` make the summary table (Parquet, written under a temporary name and renamed).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from scenarios import tfrecord
from scenarios.womd import SceneRef, load_scene

REPORT_KEYS = ("scenario_id", "accepted", "reasons", "thresholds", "lane_shape_dev_mean_m",
               "lane_shape_dev_max_m", "links_preserved_frac", "tracks_matched_frac")


@dataclass(frozen=True)
class SceneTask:
    """One record to convert.

    Attributes:
        path: the shard.
        record_index: the record's index in the shard.
        offset_bytes: [bytes] where its header starts in the uncompressed stream.
        scenario_id: as peeked from the record ('' when it has none).
        out_dir: the network goes to ``out_dir/<scenario_id>/``.
        cache_dir: network cache ('' for the default).
        plot_path: a picture of the conversion is written here ('' for none).
        replay: also run the replay check (``networks.replay``).
    """

    path: str
    record_index: int
    offset_bytes: int
    scenario_id: str
    out_dir: str
    cache_dir: str = ""
    plot_path: str = ""
    replay: bool = False

    @property
    def source(self) -> str:
        return f"{self.path}#{self.record_index}"

    @property
    def scene(self) -> SceneRef:
        """The record as ``scenarios.womd`` references scenes (read with ``load_scene``)."""
        return SceneRef(self.path, self.record_index, self.offset_bytes, self.scenario_id)


def failure_row(key: str, source: str, error: str, scenario_id: str = "",
                traceback: str | None = None) -> dict[str, Any]:
    """A summary/report row for a scene that could not be converted (``accepted`` False, ``error`` set)."""
    return {"scenario_id": scenario_id or None, "accepted": False, "reasons": [f"error: {error}"],
            "thresholds": {}, "lane_shape_dev_mean_m": None, "lane_shape_dev_max_m": None,
            "links_preserved_frac": None, "tracks_matched_frac": None, "source": source, "key": key,
            "error": error, "traceback": traceback}


def list_tasks(paths: Iterable[str | os.PathLike[str]], out_dir: str | os.PathLike[str],
               scenario_ids: Iterable[str] | None = None, cache_dir: str | os.PathLike[str] | None = None,
               plot_path: str | os.PathLike[str] | None = None,
               replay: bool = False) -> tuple[dict[str, SceneTask], list[dict[str, Any]]]:
    """One task per record of ``paths`` (keyed by scenario id), and failure rows for bad records.

    Args:
        paths: files, directories, glob patterns.
        out_dir: networks go to ``out_dir/<scenario_id>/``.
        scenario_ids: keep only these; an id that no record has becomes a failure row.
        cache_dir: network cache.
        plot_path: picture of each conversion; with several scenes the scenario id is put before
            the suffix (``fig.png`` -> ``fig-<id>.png``).
        replay: run the replay check too.
    """
    wanted = list(dict.fromkeys(scenario_ids)) if scenario_ids is not None else None
    tasks: dict[str, SceneTask] = {}
    failures: list[dict[str, Any]] = []
    files: list[Path] = []
    for raw in paths:
        try:
            files += tfrecord.expand_paths([raw])
        except tfrecord.RecordError as error:
            failures.append(failure_row(str(raw), str(raw), error.reason))
    from scenarios.womd import peek_scenario_id

    seen: dict[str, str] = {}
    for path in files:
        errors: list[tfrecord.RecordError] = []
        for record in tfrecord.iter_records_resuming(path, errors):
            scenario_id = peek_scenario_id(record.data) or ""
            source = f"{path}#{record.index}"
            if wanted is not None and scenario_id not in wanted:
                continue
            if not scenario_id:
                failures.append(failure_row(source, source, "record has no scenario_id"))
                continue
            if scenario_id in seen:
                failures.append(failure_row(source, source, f"scenario id {scenario_id} repeats "
                                            f"(first in {seen[scenario_id]}); not converted twice", scenario_id))
                continue
            seen[scenario_id] = source
            tasks[scenario_id] = SceneTask(str(path), record.index, record.offset, scenario_id, str(out_dir),
                                           str(cache_dir or ""), "", replay)
        for error in errors:
            source = f"{error.path}#{error.index}" if error.index is not None else error.path
            failures.append(failure_row(source, source, error.reason))
    for scenario_id in wanted or ():
        if scenario_id not in tasks and scenario_id not in {f["scenario_id"] for f in failures}:
            failures.append(failure_row(scenario_id, "", f"no record with scenario id {scenario_id}", scenario_id))
    if plot_path:
        plot = Path(plot_path)
        for scenario_id, task in tasks.items():
            target = plot if len(tasks) == 1 else plot.with_name(f"{plot.stem}-{scenario_id}{plot.suffix}")
            tasks[scenario_id] = SceneTask(task.path, task.record_index, task.offset_bytes, task.scenario_id,
                                           task.out_dir, task.cache_dir, str(target), task.replay)
    return tasks, failures


def convert_task(task: SceneTask) -> dict[str, Any]:
    """Convert one record (see the module docstring); raises on an unreadable record or a failed build."""
    from networks.convert import convert_scenario

    start = time.perf_counter()
    scenario = load_scene(task.scene)  # names the file and record when it cannot be read
    out = Path(task.out_dir) / scenario.scenario_id
    net = convert_scenario(scenario, out, cache_dir=task.cache_dir or None)
    row: dict[str, Any] = net.report.to_dict()
    row["seconds"] = round(time.perf_counter() - start, 3)
    if task.replay and net.net_path is not None:
        from networks.replay import replay_check

        try:
            row["replay"] = replay_check(scenario, net).to_dict()
        except Exception as error:  # the network stands; only its replay failed
            row["replay"] = {"error": f"{type(error).__name__}: {error}"}
    if task.plot_path:
        from networks.plot import plot_conversion

        try:
            plot_conversion(scenario, net.net_path, net.report, task.plot_path)
            row["plot"] = task.plot_path
        except Exception as error:  # a picture that failed does not fail the conversion
            row["plot_error"] = f"{type(error).__name__}: {error}"
    row.update({"source": task.source, "key": task.scenario_id, "error": None, "traceback": None,
                "out_dir": str(out)})
    return row


def summary_rows(rows: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Flat rows for the summary table: one per scene, accepted / rejected / failed and why."""
    out = []
    for row in rows:
        status = "failed" if row.get("error") else ("accepted" if row.get("accepted") else "rejected")
        replay = row.get("replay") or {}
        out.append({
            "scenario_id": row.get("scenario_id"), "status": status, "accepted": bool(row.get("accepted")),
            "reasons": "; ".join(r for r in row.get("reasons") or [] if not str(r).startswith("error: ")),
            "error": row.get("error"), "source": row.get("source"),
            "num_womd_lanes": row.get("num_womd_lanes"), "num_lanes_dropped": len(row.get("lanes_dropped") or []),
            "num_links_lost": len(row.get("links_lost") or []),
            "losses": json.dumps(row.get("loss_counts") or {}, sort_keys=True),
            "lane_shape_dev_mean_m": row.get("lane_shape_dev_mean_m"),
            "lane_shape_dev_max_m": row.get("lane_shape_dev_max_m"),
            "links_preserved_frac": row.get("links_preserved_frac"),
            "tracks_matched_frac": row.get("tracks_matched_frac"),
            "num_tracks": row.get("num_tracks"), "num_tracks_off_map": row.get("num_tracks_off_map"),
            "replay_vehicles": replay.get("num_vehicles"),
            "replay_insertion_failures": replay.get("num_insertion_failures"),
            "replay_teleports": replay.get("num_teleports"), "replay_collisions": replay.get("num_collisions"),
            "replay_pos_err_median_m": replay.get("pos_err_median_m"),
            "replay_error": replay.get("error"),
            "seconds": row.get("seconds"),
        })
    return out


def write_summary(rows: list[dict[str, Any]], path: str | os.PathLike[str]) -> Path:
    """The summary table as Parquet (complete or absent: written as ``.<name>.tmp``, then renamed)."""
    import pandas as pd

    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    temporary = target.with_name(f".{target.name}.tmp")
    frame = pd.DataFrame(rows, columns=list(rows[0]) if rows else ["scenario_id", "status"])
    frame.to_parquet(temporary, index=False)
    os.replace(temporary, target)
    return target
