"""The Parquet results store: atomic files, resumable runs, manifest checks."""

from __future__ import annotations

import numpy as np
import pytest

import results
from results.store import ResultStore, RunManifest, config_hash


def _row(scenario_id: str, seed: int = 0, **extra) -> dict:
    return {"scenario_id": scenario_id, "method": "noap", "protocol": "open", "seed": seed,
            "status": "ok", "error": None, "ttc_min_s": 2.5, **extra}


def test_round_trip_and_load_as_dataframe(tmp_path) -> None:
    store = ResultStore(tmp_path / "run")
    store.open(RunManifest.create({"a": 1}, {"s1": "h1", "s2": "h2"}, [0]))
    store.write_episode(_row("s2"), {"t_s": np.arange(3) * 0.1, "ego_speed_mps": np.ones(3)})
    store.write_episode(_row("s1"), {"t_s": np.arange(2) * 0.1, "ego_speed_mps": np.zeros(2)})
    frame = results.load(tmp_path / "run")
    assert frame["scenario_id"].tolist() == ["s1", "s2"]
    assert frame["ttc_min_s"].tolist() == [2.5, 2.5]
    steps = results.load_steps(tmp_path / "run")
    assert len(steps) == 5 and set(steps["scenario_id"]) == {"s1", "s2"}
    assert list(steps.columns[:4]) == ["scenario_id", "method", "protocol", "seed"]


def test_rewriting_an_episode_does_not_duplicate_it(tmp_path) -> None:
    store = ResultStore(tmp_path)
    store.open(RunManifest.create({}, {}, [0]))
    store.write_episode(_row("s1"))
    store.write_episode(_row("s1"))
    assert len(results.load(tmp_path)) == 1
    assert store.completed_keys() == {"s1__noap__open__s0"}


def test_half_written_temporaries_are_ignored(tmp_path) -> None:
    store = ResultStore(tmp_path)
    store.open(RunManifest.create({}, {}, [0]))
    store.write_episode(_row("s1"))
    (tmp_path / "episodes" / ".s2__noap__open__s0.parquet.123.tmp").write_bytes(b"PAR1 cut short")
    assert len(results.load(tmp_path)) == 1
    assert store.completed_keys() == {"s1__noap__open__s0"}


def test_resume_with_another_config_is_refused(tmp_path) -> None:
    store = ResultStore(tmp_path)
    store.open(RunManifest.create({"w": 1}, {"s1": "h"}, [0]))
    resumed = store.open(RunManifest.create({"w": 1}, {"s2": "g"}, [1]))
    assert resumed.scenario_hashes == {"s1": "h", "s2": "g"} and resumed.seeds == (0, 1)
    with pytest.raises(ValueError, match="config"):
        store.open(RunManifest.create({"w": 2}, {}, [0]))
    with pytest.raises(ValueError, match="changed"):
        store.open(RunManifest.create({"w": 1}, {"s1": "other"}, [0]))


def test_manifest_records_versions_and_hash() -> None:
    manifest = RunManifest.create({"b": 2, "a": 1}, {}, [3])
    assert manifest.config_hash == config_hash({"a": 1, "b": 2})
    assert "numpy" in manifest.library_versions and manifest.code_version
    assert RunManifest.from_json(manifest.to_json()) == manifest


def test_load_of_a_non_run_directory_is_a_clear_error(tmp_path) -> None:
    with pytest.raises(ValueError, match="not a run directory"):
        results.load(tmp_path)
