"""The occlusion-critical corpus and ``riskmap select`` (issue 17): tiny corpora only, never the 100 scenes."""

from __future__ import annotations

import dataclasses

import pandas as pd
import pytest

from scenarios import womd
from scenarios.critical import select_scene
from scenarios.critical_scenes import CRITICAL_FAMILIES, build_critical_scene
from sim.cli import main
from sim.corpora import DEFAULT_CORPUS, LEGACY_CORPUS, builtin_corpus_config, resolve_scene_paths
from sim.corpus import CRITICAL, CorpusConfig, build_corpus, read_index

SEED = 6  # no corpus uses it


def test_the_default_corpus_is_the_100_scene_critical_one_and_the_legacy_one_keeps_its_config() -> None:
    default = builtin_corpus_config()
    assert DEFAULT_CORPUS == "critical" and default.family == CRITICAL and default.n == 100
    assert default.scripted and default.scenes_per_map == 1 and default.seed == 0
    legacy = builtin_corpus_config(LEGACY_CORPUS)
    assert (legacy.family, legacy.n, legacy.seed, legacy.scenes_per_map) == ("all", 40, 0, 5)
    assert not legacy.scripted
    with pytest.raises(ValueError, match="unknown built-in corpus"):
        builtin_corpus_config("nope")
    assert resolve_scene_paths(["a/b.tfrecord"]) == ["a/b.tfrecord"]


def test_the_critical_families_take_turns_in_the_critical_corpus() -> None:
    config = CorpusConfig(family=CRITICAL, n=8, scenes_per_map=1)
    assert [config.family_of(m) for m in range(4)] == list(CRITICAL_FAMILIES)
    with pytest.raises(ValueError, match="is not 'all'"):
        CorpusConfig(family="critical_roundabout")


@pytest.mark.sumo
def test_a_tiny_critical_corpus_keeps_only_selected_scenes_with_their_evidence(tmp_path) -> None:
    config = CorpusConfig(family=CRITICAL, n=2, seed=SEED, scenes_per_map=1, workers=0)
    summary = build_corpus(config, tmp_path / "corpus", progress=False, cache_dir=tmp_path / "cache")
    assert summary.num_scenes == 2
    rows = [r for r in read_index(tmp_path / "corpus") if r["status"] == "ok"]
    assert {r["family"] for r in rows} <= set(CRITICAL_FAMILIES)
    scenes = womd.read_scenarios(summary.shards)
    for row, scene in zip(rows, scenes, strict=True):
        evidence = scene.metadata["critical_selection"]
        assert evidence["kept"] and row["critical"] == evidence
        assert int(scene.tracks.ids[scene.sdc_index]) == evidence["ego_id"] == row["ego_id"]
        assert {i["other_id"] for i in evidence["interactors"]} == set(scene.objects_of_interest.tolist())
        again = select_scene(scene)  # the stored verdict is the selection's, from the stored scene
        assert again.kept and again.ego_index == scene.sdc_index


def test_riskmap_select_writes_the_kept_scenes_and_a_row_per_scene(tmp_path, capsys) -> None:
    kept = []
    for attempt in range(6):
        try:
            scene = build_critical_scene("critical_narrow_road", SEED, 0, attempt)
        except ValueError:
            continue
        if select_scene(scene).kept:
            kept.append(scene)
            break
    assert kept, "no attempt gave a kept scene"
    plain = kept[0].replace(scenario_id="no-occluders",
                            road_map=dataclasses.replace(kept[0].road_map, occluders=()))
    shard = tmp_path / "in.tfrecord"
    womd.write_scenarios(shard, [kept[0], plain])
    assert main(["select", str(shard), "--out", str(tmp_path / "out"), "--egos", "sdc"]) == 0
    out = capsys.readouterr().out
    assert "1 of 2 scene(s) kept" in out
    table = pd.read_parquet(tmp_path / "out" / "selection.parquet")
    assert list(table["scenario_id"]) == [kept[0].scenario_id, "no-occluders"]
    assert list(table["kept"]) == [True, False]
    assert table.loc[1, "failed"] in ("hidden", "seen_late") and table.loc[1, "reason"].startswith("nearest")
    selected = womd.read_scenarios(tmp_path / "out" / "selected.tfrecord")
    assert [s.scenario_id for s in selected] == [kept[0].scenario_id]
    assert "critical_selection" in selected[0].metadata


@pytest.mark.shared
def test_riskmap_select_explains_the_real_scenes(tmp_path, womd_record_path, capsys) -> None:
    assert main(["select", str(womd_record_path), "--out", str(tmp_path)]) == 0
    table = pd.read_parquet(tmp_path / "selection.parquet")
    assert len(table) == 1 and table["reason"].str.len().gt(0).all()
    assert (table["kept"] | table["failed"].isin(["conflict", "conflict_type", "ego_reaches", "time_gap",
                                                    "hidden", "seen_late"])).all()
