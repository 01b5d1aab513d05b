"""Choosing the optimizer's risk weight on a validation corpus, by a criterion stated before the sweep (issue 18).

``tune_w_risk`` runs NOAP and the learned methods over a grid of ``optimizer.w_risk`` on validation scenes (one
resumable sweep, ``sim.engine.sweep``), applies ``CRITERION`` to the rows and writes ``selection.json``: the
criterion, the grid, the per-weight table, the choice, the checkpoints' data hashes and the overlap counts.
It refuses validation scenes that are in a built-in evaluation corpus: a weight tuned on the scenes it is
judged on would be a peek.

Why this criterion (chosen before any sweep, recorded with the shipped ``risk/checkpoints/w_risk_selection.json``):
the risk term exists to keep the ego away from hidden agents, and the hidden agents' TTC_min says how close
they came; a planner can always raise it by not driving, so the weights that cost more than a tenth of NOAP's
progress are out. The cap keeps one hazard-free episode (no finite TTC) from outweighing the rest: above
10 s a TTC is no conflict at urban speeds.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from scenarios.provenance import code_version, write_text_atomic
from sim.config import RunConfig

W_RISK_KNOB = "optimizer.w_risk"
SELECTION_FILE = "selection.json"
DEFAULT_GRID = (0.25, 0.5, 1.0, 2.0, 5.0, 15.0)
TTC_CAP_S = 10.0  # [s] hidden-agent TTC_min above this counts as this (no conflict at urban speeds)
PROGRESS_FLOOR = 0.9  # a weight must keep this share of NOAP's mean progress
CRITERION = ("the w_risk of the grid with the highest mean hidden-agent TTC_min of {method} (each episode's "
             "capped at {cap:g} s; one without a finite TTC counts as the cap), among the weights whose mean "
             "progress is >= {floor:g} x NOAP's on the same scenes and seeds; ties go to the smaller weight. "
             "Protocol {protocol}.")


@dataclass(frozen=True)
class WeightRow:
    """One method at one weight, averaged over the validation episodes both it and NOAP finished.

    Attributes:
        w_risk: the weight [1/(m/s)^2].
        method: the planner.
        episodes: episodes averaged.
        hidden_ttc_min_capped_s: mean hidden-agent TTC_min, capped at ``TTC_CAP_S`` [s].
        progress_m: mean progress [m].
        progress_vs_noap: ``progress_m`` / NOAP's on the same episodes [-].
        critical_moments_at_fault: mean at-fault critical moments [steps].
        collisions_at_fault: at-fault collisions [episodes].
        eligible: keeps >= ``PROGRESS_FLOOR`` of NOAP's progress.
    """

    w_risk: float
    method: str
    episodes: int
    hidden_ttc_min_capped_s: float
    progress_m: float
    progress_vs_noap: float
    critical_moments_at_fault: float
    collisions_at_fault: int
    eligible: bool


@dataclass(frozen=True)
class WeightSelection:
    """The outcome of a w_risk sweep: the choice (None: no weight is eligible), NOAP's row and every weight's."""

    method: str
    protocol: str
    chosen_w_risk: float | None
    noap: dict[str, float]
    rows: tuple[WeightRow, ...]
    criterion: str
    provenance: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"criterion": self.criterion, "method": self.method, "protocol": self.protocol,
                "chosen_w_risk": self.chosen_w_risk, "grid": sorted({r.w_risk for r in self.rows}),
                "noap": self.noap, "sweep": [dataclasses.asdict(r) for r in self.rows], **self.provenance}


def _capped(values: Any, cap_s: float) -> Any:
    import numpy as np

    values = np.asarray(values, dtype=float)
    return np.where(np.isfinite(values), np.minimum(values, cap_s), cap_s)


def select_weight(rows: Any, method: str, protocol: str = "open_loop", cap_s: float = TTC_CAP_S,
                  floor: float = PROGRESS_FLOOR, methods: Sequence[str] | None = None) -> WeightSelection:
    """Apply ``CRITERION`` to a w_risk sweep's rows (``results.load_sweep``).

    Every method is compared with NOAP on the (scene, seed) pairs both finished at that weight; ``method`` is
    the one the choice is made on, the others of ``methods`` are reported beside it.

    Raises:
        ValueError: the rows hold no finished NOAP or ``method`` episode of ``protocol``.
    """
    column = f"knob.{W_RISK_KNOB}"
    if column not in rows:
        raise ValueError(f"the rows have no {column} column: not a w_risk sweep")
    frame = rows[(rows["status"] == "ok") & (rows["protocol"] == protocol)]
    noap = frame[frame["method"] == "noap"].drop_duplicates(["scenario_id", "seed"])
    if noap.empty:
        raise ValueError(f"no finished noap episode of protocol {protocol!r}: the criterion needs NOAP's progress")
    noap = noap.set_index(["scenario_id", "seed"])
    table: list[WeightRow] = []
    for name in [method, *[m for m in (methods or ()) if m != method]]:
        for weight, group in sorted(frame[frame["method"] == name].groupby(column), key=lambda kv: kv[0]):
            group = group.set_index(["scenario_id", "seed"])
            common = group.index.intersection(noap.index)
            if not len(common):
                continue
            ours, base = group.loc[common], noap.loc[common]
            ratio = float(ours["progress_m"].mean() / base["progress_m"].mean())
            table.append(WeightRow(
                w_risk=float(weight), method=name, episodes=len(common),
                hidden_ttc_min_capped_s=float(_capped(ours["hidden_ttc_min_s"], cap_s).mean()),
                progress_m=float(ours["progress_m"].mean()), progress_vs_noap=ratio,
                critical_moments_at_fault=float(ours["critical_moments_at_fault"].mean()),
                collisions_at_fault=int(ours["collision_at_fault"].astype(bool).sum()),
                eligible=ratio >= floor))
    if not any(r.method == method for r in table):
        raise ValueError(f"no finished {method!r} episode of protocol {protocol!r} paired with NOAP")
    eligible = [r for r in table if r.method == method and r.eligible]
    best = max(eligible, key=lambda r: (round(r.hidden_ttc_min_capped_s, 9), -r.w_risk)) if eligible else None
    noap_row = {"episodes": len(noap),
                "hidden_ttc_min_capped_s": float(_capped(noap["hidden_ttc_min_s"], cap_s).mean()),
                "progress_m": float(noap["progress_m"].mean()),
                "critical_moments_at_fault": float(noap["critical_moments_at_fault"].mean())}
    return WeightSelection(method=method, protocol=protocol, chosen_w_risk=None if best is None else best.w_risk,
                           noap=noap_row, rows=tuple(table),
                           criterion=CRITERION.format(method=method, cap=cap_s, floor=floor, protocol=protocol))


def weight_spec(scene_paths: Sequence[str], grid: Sequence[float], methods: Sequence[str], protocol: str,
                seeds: Sequence[int], base: RunConfig | None = None) -> Any:
    """The sweep of NOAP and ``methods`` over ``optimizer.w_risk`` = ``grid`` on ``scene_paths``."""
    from sim.engine.sweep import Design, Knob, SceneSpec, SweepSpec, points

    if not grid or any(not (isinstance(w, int | float) and math.isfinite(w) and w >= 0) for w in grid):
        raise ValueError(f"--grid: expected finite weights >= 0, got {list(grid)}")
    base = dataclasses.replace(base or RunConfig(), methods=tuple(dict.fromkeys(["noap", *methods])),
                               protocols=(protocol,), seeds=tuple(seeds))
    spec = SweepSpec(name="w-risk", scenes=SceneSpec(paths=tuple(scene_paths)), base=base,
                     knobs=(Knob(W_RISK_KNOB, tuple(float(w) for w in sorted(set(grid)))),), design=Design(),
                     source="riskmap tune w-risk")
    points(spec)  # every weight makes a valid config, or this raises naming it
    return spec


def record_path(path: str | Path) -> str:
    """``path`` as a selection record keeps it: relative to the repository when inside it (the shipped
    checkpoints), else its name alone, so the record holds no machine's temporary folders; the data hashes
    and scene hashes beside it say which files they were."""
    from sim.engine.overlap import ROOT

    resolved = Path(path).resolve()
    try:
        return resolved.relative_to(ROOT).as_posix()
    except ValueError:
        return resolved.name


def _checkpoint_record() -> dict[str, Any]:
    """name -> path (``record_path``), data hash and training-scene count of the risk nets the learned methods
    load now."""
    import torch

    from risk.learned import checkpoint_path
    from scenarios.provenance import checkpoint_scenes_record, seen_scene_hashes

    record: dict[str, Any] = {}
    for name in ("learned-raw", "learned-augmented"):
        path = checkpoint_path(name)
        if path.is_file():
            checkpoint = torch.load(path, map_location="cpu", weights_only=False)
            seen = seen_scene_hashes(checkpoint_scenes_record(checkpoint)) or {}
            record[name] = {"path": record_path(path), "data": str(checkpoint.get("data_hash", "")),
                            "training_scenes": len(seen)}
    return record


def tune_w_risk(scene_paths: Sequence[str], out_dir: str | Path, grid: Sequence[float] = DEFAULT_GRID,
                method: str = "ours", also: Sequence[str] = ("o-risk",), protocol: str = "open_loop",
                seeds: Sequence[int] = (0,), base: RunConfig | None = None, workers: int = 2,
                engine: str = "local", progress: bool = True,
                log: Callable[[str], None] | None = None) -> WeightSelection:
    """Sweep w_risk on validation scenes, choose by ``CRITERION``, write ``out_dir/selection.json``.

    Raises:
        ValueError: a validation scene is in a built-in evaluation corpus, or the sweep gave no pair to judge.
    """
    from results.store import load_sweep
    from scenarios.womd import iter_scenarios
    from sim.engine.overlap import evaluation_scenes_among, model_overlap, run_checkpoints, scene_hash
    from sim.engine.sweep import run_sweep

    hashes = {s.scenario_id: scene_hash(s) for s in iter_scenarios([str(p) for p in scene_paths])}
    peeked = evaluation_scenes_among(hashes.values(), progress)
    if peeked:
        raise ValueError(f"{len(peeked)} validation scene(s) are in a built-in evaluation corpus (for example "
                         f"{', '.join(peeked[:4])}): choose the weight on scenes no evaluation uses")
    spec = weight_spec(scene_paths, grid, [method, *also], protocol, seeds, base)
    out_dir = Path(out_dir)
    result = run_sweep(spec, out_dir, engine=engine, workers=workers, progress=progress, log=log)
    selection = select_weight(load_sweep(out_dir), method, protocol, methods=also)
    overlap = model_overlap(hashes, run_checkpoints(spec.base))
    provenance = {
        "scenes": {"paths": [record_path(p) for p in scene_paths], "count": len(hashes),
                   "hashes": dict(sorted(hashes.items()))},
        "evaluation_scenes_in_validation": 0,
        "checkpoints": _checkpoint_record(),
        "validation_scenes_seen_by_models": {record_path(k) if Path(k).is_absolute() else k: v["evaluation_scenes_seen"]
                                             for k, v in overlap.items()},
        "sweep_dir": record_path(out_dir), "failed_episodes": len(result.failures), "seeds": list(seeds),
        "code_version": code_version(),
    }
    selection = dataclasses.replace(selection, provenance=provenance)
    write_text_atomic(out_dir / SELECTION_FILE, json.dumps(selection.to_dict(), indent=1, sort_keys=True) + "\n")
    return selection


def format_selection(selection: WeightSelection) -> str:
    """The sweep as a text table with the choice marked."""
    noap = selection.noap
    lines = [f"w_risk selection ({selection.protocol}): {selection.criterion}",
             f"noap: {noap['episodes']} episodes, hidden TTC_min {noap['hidden_ttc_min_capped_s']:.2f} s, "
             f"progress {noap['progress_m']:.1f} m, CM a.f. {noap['critical_moments_at_fault']:.2f}",
             f"{'method':<8} {'w_risk':>7} {'episodes':>8} {'hidden TTC_min':>14} {'progress':>9} {'vs noap':>8} "
             f"{'CM a.f.':>8} {'coll. a.f.':>10}"]
    for r in selection.rows:
        mark = " <- chosen" if r.method == selection.method and r.w_risk == selection.chosen_w_risk else \
            ("" if r.eligible else "  (progress below the floor)")
        lines.append(f"{r.method:<8} {r.w_risk:>7g} {r.episodes:>8d} {r.hidden_ttc_min_capped_s:>12.2f} s "
                     f"{r.progress_m:>7.1f} m {r.progress_vs_noap:>8.2f} {r.critical_moments_at_fault:>8.2f} "
                     f"{r.collisions_at_fault:>10d}{mark}")
    if selection.chosen_w_risk is None:
        lines.append(f"no weight keeps the progress floor: nothing chosen for {selection.method}")
    return "\n".join(lines)
