"""Content-hash cache of built networks, so repeated conversions do not re-run netconvert.

The key hashes the map (the scenario re-encoded by ``scenarios.womd.encode_scenario`` with its
tracks, id and labels stripped; the signal log stays, since it shapes the programs), the
network-relevant options and ``converter_fingerprint()`` (the SUMO release and the source of
``networks/``). Entries are written into a temporary
directory beside the cache entry and renamed into place, so a reader never sees half an entry.

A network's measurement (its lane map and fidelity report, ``networks.fidelity``) is kept beside it under
``measured/``, keyed by the network's key, the scene's exact tracks and id, the thresholds and the source of the
code that measures (``networks/`` and ``scenarios/geometry.py``, ``scenarios/model.py``): the episodes of a scene
in another process, or another sweep, read it instead of measuring it again (about 30 ms a scene).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import pickle
import shutil
import uuid
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from scenarios.model import Scenario, Tracks
from scenarios.provenance import atomic_write, cache_path
from scenarios.womd import encode_scenario

CONVERTER_VERSION = "1"
COMPLETE_MARKER = "build.json"


def default_cache_dir() -> Path:
    """``$RISKMAP_CACHE_DIR/networks`` if set, else ``~/.cache/riskmap/networks``."""
    return cache_path("networks")


@functools.lru_cache(maxsize=1)
def converter_fingerprint() -> str:
    """What else decides a built network: the SUMO release and the converter's own source code.

    A cached network is reused only by the same netconvert and the same conversion code, so an
    upgrade or an edit of ``networks/`` never serves a stale ``.net.xml``.
    """
    digest = hashlib.sha256(CONVERTER_VERSION.encode())
    try:
        digest.update(metadata.version("eclipse-sumo").encode())
    except metadata.PackageNotFoundError:
        digest.update(b"eclipse-sumo: unknown")
    for source in sorted(Path(__file__).parent.glob("*.py")):
        digest.update(source.name.encode())
        digest.update(source.read_bytes())
    return digest.hexdigest()[:16]


def map_bytes(scenario: Scenario) -> bytes:
    """The scenario's map and signal log, serialised (no tracks, id or labels)."""
    stripped = scenario.replace(
        scenario_id="map", tracks=Tracks.empty(scenario.num_steps), sdc_index=-1,
        tracks_to_predict=np.zeros(0, np.int64), prediction_difficulty=np.zeros(0, np.int8),
        objects_of_interest=np.zeros(0, np.int64), metadata_json="")
    return encode_scenario(stripped)


def cache_key(scenario: Scenario, options: dict[str, Any]) -> str:
    digest = hashlib.sha256()
    digest.update(converter_fingerprint().encode())
    digest.update(json.dumps(options, sort_keys=True, default=str).encode())
    digest.update(map_bytes(scenario))
    return digest.hexdigest()[:32]


def lookup(cache_dir: Path, key: str) -> Path | None:
    """The complete entry for ``key``, or None."""
    entry = cache_dir / key
    return entry if (entry / COMPLETE_MARKER).is_file() else None


def new_staging_dir(cache_dir: Path, key: str) -> Path:
    cache_dir.mkdir(parents=True, exist_ok=True)
    staging = cache_dir / f".{key}.{uuid.uuid4().hex[:8]}.tmp"
    staging.mkdir()
    return staging


def commit(staging: Path, cache_dir: Path, key: str) -> Path:
    """Rename a finished staging directory into place; a concurrent writer's entry wins ties."""
    entry = cache_dir / key
    if entry.exists() and lookup(cache_dir, key) is None:
        shutil.rmtree(entry, ignore_errors=True)  # a broken entry (no completion marker)
    try:
        os.rename(staging, entry)
    except OSError:
        shutil.rmtree(staging, ignore_errors=True)
        if lookup(cache_dir, key) is None:
            raise
    return entry


MEASURED_DIR = "measured"


@functools.lru_cache(maxsize=1)
def _measure_fingerprint() -> str:
    """The converter's fingerprint and the source of what the measurement imports from ``scenarios/``."""
    digest = hashlib.sha256(converter_fingerprint().encode())
    scenarios_dir = Path(__file__).resolve().parent.parent / "scenarios"
    for name in ("geometry.py", "model.py"):
        digest.update(name.encode())
        digest.update((scenarios_dir / name).read_bytes())
    return digest.hexdigest()[:16]


def measure_key(network_key: str, scenario: Scenario, thresholds: Any) -> str:
    """The key of a network's measurement on ``scenario``: exact, not quantised (a report measured on other floats
    is another report): the network's key (the map), the scene's id, ego and every track array's bytes, the
    thresholds (a dataclass) and ``_measure_fingerprint()``."""
    digest = hashlib.sha256()
    digest.update(_measure_fingerprint().encode())
    digest.update(network_key.encode())
    digest.update(json.dumps([scenario.scenario_id, int(scenario.sdc_index), int(scenario.current_index),
                              dataclasses.asdict(thresholds)], sort_keys=True, default=str).encode())
    digest.update(np.ascontiguousarray(scenario.timestamps_s).tobytes())
    for field in dataclasses.fields(scenario.tracks):
        value = np.asarray(getattr(scenario.tracks, field.name))
        digest.update(f"{field.name}:{value.dtype.str}:{value.shape}".encode())
        digest.update(np.ascontiguousarray(value).tobytes())
    return digest.hexdigest()[:32]


def load_measured(cache_dir: Path, key: str) -> Any | None:
    """The kept measurement for ``key`` (what ``store_measured`` was given), or None (absent or unreadable)."""
    path = cache_dir / MEASURED_DIR / f"{key}.pkl"
    try:
        with path.open("rb") as stream:
            return pickle.load(stream)
    except FileNotFoundError:
        return None
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError):
        return None  # a broken or outdated file: measured again and replaced


def store_measured(cache_dir: Path, key: str, value: Any) -> None:
    """Keep a measurement (written to a temporary file and renamed: a reader never sees half of one)."""
    data = pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)
    atomic_write(cache_dir / MEASURED_DIR / f"{key}.pkl", lambda temporary: temporary.write_bytes(data))
