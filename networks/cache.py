"""Content-hash cache of built networks, so repeated conversions do not re-run netconvert.

The key hashes the map (the scenario re-encoded by ``scenarios.womd.encode_scenario`` with its
tracks, id and labels stripped; the signal log stays, since it shapes the programs), the
network-relevant options and ``converter_fingerprint()`` (the SUMO release and the source of
``networks/``). Entries are written into a temporary
directory beside the cache entry and renamed into place, so a reader never sees half an entry.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import shutil
import uuid
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from scenarios.model import Scenario, Tracks
from scenarios.provenance import cache_path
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
