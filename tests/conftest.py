"""Shared test fixtures: the real WOMD record beside the checkout, tiny scenes."""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED_DIR = Path(__file__).resolve().parents[1].parent / "shared"
WOMD_RECORD = SHARED_DIR / "womd" / "motion_data_one_scenario.tfrecord"


@pytest.fixture(scope="session")
def womd_record_path() -> Path:
    """Path of the real WOMD record in ../shared/womd; skips when a clone has no ../shared."""
    if not WOMD_RECORD.is_file():
        pytest.skip(f"real WOMD record not found at {WOMD_RECORD} (../shared is absent)")
    return WOMD_RECORD


@pytest.fixture(scope="session")
def womd_scenario(womd_record_path):
    """The decoded real WOMD scenario (637f20cafde22ff8)."""
    from scenarios.womd import read_scenarios

    return read_scenarios(womd_record_path)[0]


@pytest.fixture(scope="session")
def builtin_corpus(tmp_path_factory) -> Path:
    """The legacy built-in scene corpus (``sim.corpora.default_corpus(name="legacy")``, 40 scenes), built
    once per session; the golden numbers are on it. Tests never build the 100-scene default corpus.

    It is reused from ``$RISKMAP_CACHE_DIR`` when set (its key includes the builder code, so a cached
    one is never stale), else built in a temporary cache.
    """
    import os

    from sim.corpora import default_corpus

    root = os.environ.get("RISKMAP_CACHE_DIR") or tmp_path_factory.mktemp("riskmap-cache")
    return default_corpus(progress=False, cache_dir=root, name="legacy")
