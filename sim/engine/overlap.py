"""No train/eval overlap: which evaluation scenes the shipped learned models have seen.

Every shipped checkpoint (``risk/checkpoints/*.pt``: the risk nets and the OPBP predictor;
``scenarios/checkpoints/*.pt``: the diffusion generator) records the content hashes of its training
and validation scenes (``scenarios.provenance.scenes_record``). ``model_overlap`` compares a run's
scene hashes (the manifest's, ``sim.engine.runner.scenario_hash``) with each record: the run's manifest keeps
the result (``RunManifest.model_overlap``) and ``riskmap run`` warns naming every evaluation scene a
model has seen. A checkpoint without a record is reported as ``scenes_known: false``, never as clean.
torch is imported only to read the checkpoints.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from scenarios.provenance import checkpoint_scenes_record, scene_hash, seen_scene_hashes

__all__ = ["builtin_evaluation_corpora", "builtin_evaluation_hashes", "evaluation_scenes_among", "model_overlap",
           "model_scenes", "overlap_warnings", "run_checkpoints", "scene_hash", "shipped_checkpoints"]

ROOT = Path(__file__).resolve().parents[2]
SHIPPED_CHECKPOINT_DIRS = (ROOT / "risk" / "checkpoints", ROOT / "scenarios" / "checkpoints")
"""Where the shipped learned models live (every ``*.pt`` there is one)."""
RISK_CHECKPOINT_ENV = "RISKMAP_RISK_CHECKPOINT_DIR"  # risk.learned's override of the risk nets' directory

TORCH_MISSING = "torch is not installed"
"""``model_overlap``'s ``unread`` on an install without the ``ml`` extra."""

_RECORDS: dict[tuple[str, int, int], dict[str, str] | None] = {}


def shipped_checkpoints() -> list[Path]:
    """Every learned model a run may load: the shipped ``*.pt`` files, and those of ``$RISKMAP_RISK_CHECKPOINT_DIR``."""
    dirs = list(SHIPPED_CHECKPOINT_DIRS)
    if os.environ.get(RISK_CHECKPOINT_ENV):
        dirs.append(Path(os.environ[RISK_CHECKPOINT_ENV]))
    return sorted({p.resolve() for d in dirs if d.is_dir() for p in d.glob("*.pt")})


def run_checkpoints(config: Any) -> list[Path]:
    """Every learned model a run of ``config`` (a ``RunConfig``) may load: the shipped ones (``shipped_checkpoints``)
    and any its config names, a diffusion generator's ``[hidden] checkpoint`` or a method's ``checkpoint``."""
    named = [config.hidden.checkpoint, *(getattr(config.method_config(method), "checkpoint", "")
                                         for method in config.methods)]  # only the methods that run
    return sorted({*shipped_checkpoints(), *(Path(path).resolve() for path in named if path)})


def builtin_evaluation_corpora(progress: bool = False) -> list[Path]:
    """Every built-in evaluation corpus (built on first use): no learned model may train on their scenes."""
    from sim.corpora import BUILTIN_CORPUS_NAMES, default_corpus

    return [default_corpus(progress=progress, name=name) for name in BUILTIN_CORPUS_NAMES]


def builtin_evaluation_hashes(progress: bool = False) -> dict[str, str]:
    """scene hash -> scene id of every scene of every built-in evaluation corpus."""
    from scenarios.womd import iter_scenarios

    paths = [str(p) for p in builtin_evaluation_corpora(progress)]
    return {scene_hash(s): s.scenario_id for s in iter_scenarios(paths)}


def evaluation_scenes_among(scene_hashes: Iterable[str], progress: bool = False) -> list[str]:
    """The ids (sorted) of the built-in evaluation scenes whose hash is among ``scene_hashes``: a training or
    validation set must hold none."""
    evaluation = builtin_evaluation_hashes(progress)
    return sorted(evaluation[h] for h in set(scene_hashes) if h in evaluation)


def model_scenes(path: str | os.PathLike[str]) -> dict[str, str] | None:
    """hash -> scene id of the scenes the checkpoint at ``path`` was trained and validated on (None: unknown)."""
    path = Path(path)
    stat = path.stat()
    key = (str(path.resolve()), stat.st_size, stat.st_mtime_ns)
    if key not in _RECORDS:
        import torch

        checkpoint = torch.load(path, map_location="cpu", weights_only=False)
        _RECORDS[key] = seen_scene_hashes(checkpoint_scenes_record(checkpoint)) if isinstance(checkpoint, dict) \
            else None
    return _RECORDS[key]


def _name(path: Path) -> str:
    try:
        return str(path.relative_to(ROOT))
    except ValueError:
        return str(path)


def model_overlap(scenario_hashes: Mapping[str, str], checkpoints: list[Path] | None = None) -> dict[str, Any]:
    """Per checkpoint: whether its scenes are known, how many it has, and the evaluation scenes it has seen.

    Args:
        scenario_hashes: evaluation scene id -> ``scenario_hash`` (a run manifest's).
        checkpoints: the models to check (default ``shipped_checkpoints()``; a run's: ``run_checkpoints``).

    Returns:
        ``{model: {"scenes_known": bool, "model_scenes": int | None, "evaluation_scenes_seen": int | None,
        "seen": [evaluation scene ids]}}``, models by path relative to the repository; without torch (an install
        without the ``ml`` extra) or a file that cannot be read, the model is unknown with ``"unread"`` saying why.
    """
    by_hash: dict[str, list[str]] = {}
    for scene_id, digest in scenario_hashes.items():
        by_hash.setdefault(str(digest), []).append(str(scene_id))
    report: dict[str, Any] = {}
    for path in checkpoints if checkpoints is not None else shipped_checkpoints():
        unknown = {"scenes_known": False, "model_scenes": None, "evaluation_scenes_seen": None, "seen": []}
        try:
            seen = model_scenes(path)
        except Exception as error:  # what cannot be read is reported, never counted as clean
            report[_name(path)] = {**unknown, "unread": _unread_reason(error)}
            continue
        if seen is None:
            report[_name(path)] = unknown
            continue
        hits = sorted(s for digest in seen if digest in by_hash for s in by_hash[digest])
        report[_name(path)] = {"scenes_known": True, "model_scenes": len(seen), "evaluation_scenes_seen": len(hits),
                               "seen": hits}
    return report


def _unread_reason(error: Exception) -> str:
    """Why a checkpoint could not be read: torch missing (an install without the ``ml`` extra, which can load no
    model either), or the file itself (named by the caller)."""
    if isinstance(error, ImportError) and (error.name or "").split(".")[0] == "torch":
        return TORCH_MISSING
    return f"cannot read it ({type(error).__name__}: {error})"


def overlap_warnings(report: Mapping[str, Any], limit: int = 8) -> list[str]:
    """One line per model that has seen evaluation scenes (naming them) or whose scenes are unknown."""
    lines = []
    for model, entry in report.items():
        if entry.get("unread") == TORCH_MISSING:
            lines.append(f"{model}: not checked ({TORCH_MISSING}; a run without it cannot load the model either)")
        elif entry.get("unread"):
            lines.append(f"{model}: not checked, {entry['unread']}; it may have seen evaluation scenes")
        elif not entry.get("scenes_known"):
            lines.append(f"{model}: its training scenes are unknown (no scene record); it may have seen "
                         "evaluation scenes")
        elif entry.get("evaluation_scenes_seen"):
            seen = entry["seen"]
            more = f" and {len(seen) - limit} more" if len(seen) > limit else ""
            lines.append(f"{model}: trained or validated on {len(seen)} evaluation scene(s) of this run: "
                         f"{', '.join(seen[:limit])}{more}")
    return lines
