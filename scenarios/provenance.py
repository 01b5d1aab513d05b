"""Which scenes a learned model has seen: content hashes of its training and validation scenes.

Every shipped learned model (the risk nets, the diffusion generator, the OPBP predictor) stores a
``scenes_record`` of the scenes it was trained and validated on, keyed by scene id, valued by the
scene's content hash (``scene_hash``, the same hash a run's manifest gives each evaluation scene).
``riskmap run`` compares a run's scene hashes with every shipped model's record
(``sim.engine.overlap``): an evaluation scene a model has seen is counted in the manifest and named in a
warning. The hash is defined once, in ``scenarios.identity.scenario_hash`` (``scene_hash`` delegates to it, and
``sim.engine.runner`` re-exports it for the rows), so a change
to the hash changes every record and every run the same way (records name their hash, ``SCENE_HASH_NAME``).

The one home of provenance: the same module gives the code version a row or checkpoint records
(``code_version``), the cache root every cache lives under (``cache_path``), the atomic writes every
store and cache makes (``write_text_atomic``), and the checkpoint files every trainer writes and
reads (``write_checkpoint``, ``read_checkpoint``).

Besides the identity, three older digests key data already built and recorded, so each keeps its own
definition here (moving one to ``scene_hash`` would orphan every cache, data hash and checkpoint record
made with it, and the second also seeds OPBP's data RNG):

- ``encoding_digest``: the scene's exact WOMD encoding; the risk datasets' key (``risk.dataset``).
- ``content_digest``: the tracks, lanes, occluders and metadata; OPBP's data key and RNG seed
  (``risk.occlusion_data``).
- ``tracks_digest``: the ids and positions of a list of scenes; the generator's ``data_hash``
  (``scenarios.diffusion``).
"""

from __future__ import annotations

import hashlib
import os
import pickle
import subprocess
from collections.abc import Callable, Iterable, Mapping
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from scenarios.model import Scenario

SCENE_HASH_NAME = "canonical-16"
"""The name of the scene hash below, stored with every record so a record of another hash is not compared."""
RECORD_KEY = "scene_hashes"
"""Where a checkpoint keeps its ``scenes_record`` (top level, or in its ``provenance``)."""


def scene_hash(scenario: Scenario) -> str:
    """The scene's identity (``scenarios.identity.scenario_hash``: a canonical encoding, float noise below
    WOMD's precision does not change it)."""
    from scenarios.identity import scenario_hash

    return scenario_hash(scenario)


def encoding_digest(scenario: Scenario) -> str:
    """sha256 (16 hex) of the scene's WOMD encoding: any change the encoding keeps changes it (headings,
    velocities and box sizes are stored as float32, so a change below their precision does not)."""
    from scenarios.womd import encode_scenario

    return hashlib.sha256(encode_scenario(scenario)).hexdigest()[:16]


def content_digest(scenario: Scenario) -> str:
    """sha256 (16 hex) of what OPBP's samples of a scene depend on: its id, tracks, lanes, occluders, metadata."""
    digest = hashlib.sha256(scenario.scenario_id.encode())
    tracks = scenario.tracks
    for array in (tracks.ids, tracks.xy_m, tracks.yaw_rad, tracks.vel_mps, tracks.length_m, tracks.width_m,
                  tracks.valid):
        digest.update(np.ascontiguousarray(array).tobytes())
    for lane in scenario.road_map.lanes:
        digest.update(np.ascontiguousarray(lane.xy_m).tobytes() + np.asarray(lane.entry_lanes, np.int64).tobytes())
    for occluder in scenario.road_map.occluders:
        digest.update(np.ascontiguousarray(occluder.polygon_m).tobytes())
    digest.update(scenario.metadata_json.encode())
    return digest.hexdigest()[:16]


def tracks_digest(scenarios: Iterable[Scenario]) -> str:
    """sha256 (16 hex) over the scenes' ids and their tracks' positions, in order."""
    digest = hashlib.sha256()
    for scenario in scenarios:
        digest.update(scenario.scenario_id.encode())
        digest.update(np.ascontiguousarray(scenario.tracks.xy_m, np.float64).tobytes())
    return digest.hexdigest()[:16]


def scenes_record(train: Iterable[Scenario], val: Iterable[Scenario] = ()) -> dict[str, Any]:
    """What a checkpoint stores about its data: ``{"hash": name, "train": {id: hash}, "val": {id: hash}}``."""
    return {"hash": SCENE_HASH_NAME, "train": {s.scenario_id: scene_hash(s) for s in train},
            "val": {s.scenario_id: scene_hash(s) for s in val}}


def seen_scene_hashes(record: Mapping[str, Any] | None) -> dict[str, str] | None:
    """hash -> scene id of every scene a ``scenes_record`` names (train and val); None if the record is
    missing or of another hash (the model's scenes are then unknown)."""
    if not record or record.get("hash") != SCENE_HASH_NAME:
        return None
    seen: dict[str, str] = {}
    for split in ("train", "val"):
        for scene_id, digest in dict(record.get(split) or {}).items():
            seen[str(digest)] = str(scene_id)
    return seen


def checkpoint_scenes_record(checkpoint: Mapping[str, Any]) -> dict[str, Any] | None:
    """The ``scenes_record`` of a loaded checkpoint dictionary: top-level ``scene_hashes`` (the risk nets'
    layout) or ``provenance["scene_hashes"]`` (the generator's and the OPBP predictor's); None if it has none."""
    record = checkpoint.get(RECORD_KEY)
    if record is None:
        record = dict(checkpoint.get("provenance") or {}).get(RECORD_KEY)
    return dict(record) if isinstance(record, Mapping) else None



# --------------------------------------------------------------------------------------------
# Code version, cache root, atomic writes
# --------------------------------------------------------------------------------------------

PROJECT_ROOT = Path(__file__).resolve().parents[1]
CACHE_ENV = "RISKMAP_CACHE_DIR"


def code_version(repo_dir: str | os.PathLike[str] | None = None) -> str:
    """``<package version>+g<commit>[.dirty]`` when run from a git checkout, else the package version."""
    try:
        version = metadata.version("riskmap")
    except metadata.PackageNotFoundError:
        version = "unknown"
    repo = Path(repo_dir) if repo_dir else PROJECT_ROOT
    try:
        commit = subprocess.run(["git", "-C", str(repo), "rev-parse", "--short=12", "HEAD"],
                                capture_output=True, text=True, check=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return version
    return f"{version}+g{commit}" + (".dirty" if dirty else "")


def cache_path(name: str = "") -> Path:
    """``$RISKMAP_CACHE_DIR/<name>`` (default root ``~/.cache/riskmap``): where every cache of the project lives."""
    root = Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "riskmap")
    return root / name if name else root


TEMPORARY_SUFFIX = ".tmp"  # a writer's unfinished file: ".<name>.<pid>.tmp", renamed when complete


def atomic_write(path: str | os.PathLike[str], write: Callable[[Path], Any]) -> None:
    """``write(temporary)`` then rename onto ``path``, so ``path`` is whole or untouched (a killed writer or a
    full disk leaves the old file); an OSError names ``path`` and leaves no temporary."""
    path = Path(path)
    temporary = path.with_name(f".{path.name}.{os.getpid()}{TEMPORARY_SUFFIX}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write(temporary)
        os.replace(temporary, path)
    except OSError as error:
        temporary.unlink(missing_ok=True)
        reason = os.strerror(error.errno) if error.errno else str(error)  # pyarrow's text buries it
        raise OSError(error.errno, f"cannot write {path}: {reason}") from None


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to ``path`` whole or not at all."""
    atomic_write(path, lambda temporary: temporary.write_text(text))


# --------------------------------------------------------------------------------------------
# Checkpoint files (torch imported here only when one is written or read)
# --------------------------------------------------------------------------------------------


def write_checkpoint(path: str | os.PathLike[str], payload: Mapping[str, Any]) -> Path:
    """``payload`` (its ``format`` key names the kind) saved with torch, atomically."""
    import torch

    path = Path(path)
    atomic_write(path, lambda temporary: torch.save(dict(payload), temporary))
    return path


def read_checkpoint(path: str | os.PathLike[str], formats: Any, what: str,
                    weights_only: bool = True, safe_globals: Iterable[Any] = ()) -> dict[str, Any]:
    """The payload of a checkpoint whose ``format`` is ``formats`` (one value, or a tuple/list/set of them); a
    missing, cut, corrupt or foreign file raises ValueError naming it and ``what`` it should have been."""
    import torch

    path = Path(path)
    formats = tuple(formats) if isinstance(formats, tuple | list | set | frozenset) else (formats,)
    if not path.is_file():
        raise ValueError(f"{path}: no {what} checkpoint there")
    try:
        with torch.serialization.safe_globals(list(safe_globals)):
            payload = torch.load(path, map_location="cpu", weights_only=weights_only)
    except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError) as error:  # cut or corrupt
        raise ValueError(f"{path}: cannot read the {what} checkpoint ({type(error).__name__}: "
                         f"{str(error).split('. ')[0]}); corrupt, cut short or not a torch file") from None
    if not isinstance(payload, dict) or payload.get("format") not in formats:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        expected = " or ".join(map(str, formats))
        raise ValueError(f"{path}: not a {what} checkpoint of format {expected} (found {found!r})")
    return payload
