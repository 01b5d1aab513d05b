"""Benign twins and the mixed corpus (issue 28 item 3), and the hazard check's exit status (item 6)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from scenarios.identity import scenario_hash
from scenarios.womd import iter_scenarios
from sim.corpus import CRITICAL, CorpusConfig, build_corpus

pytestmark = pytest.mark.sumo
SEED = 11


def _scenes(out: Path) -> dict[str, object]:
    return {s.scenario_id: s for s in iter_scenarios([str(out)])}


def test_a_mixed_corpus_holds_the_critical_corpus_slots_or_their_benign_twins(tmp_path):
    plain = CorpusConfig(family=CRITICAL, n=4, seed=SEED, scenes_per_map=1, workers=0)
    mixed = CorpusConfig(family=CRITICAL, n=4, seed=SEED, scenes_per_map=1, workers=0, hazard_prevalence=0.5)
    build_corpus(plain, tmp_path / "plain", progress=False)
    build_corpus(mixed, tmp_path / "mixed", progress=False)
    critical, both = _scenes(tmp_path / "plain"), _scenes(tmp_path / "mixed")
    rows = [r for line in (tmp_path / "mixed" / "index.jsonl").read_text().splitlines()
            if (r := json.loads(line))["status"] == "ok"]
    hazard = {r["scenario_id"]: r["scene_hazard"] for r in rows}
    assert sorted(hazard) == sorted(both)
    for scene in both.values():  # each slot is what the seeded prevalence draw of its map says
        kind = mixed.slot_twin(int(scene.metadata["index"]))
        assert scene.metadata.get("twin", {}).get("kind", "critical") == kind
        assert hazard[scene.scenario_id] == ("critical" if kind == "critical" else "benign")
    for scene in both.values():
        twin = scene.metadata.get("twin")
        if twin is None:  # a critical slot: the very scene of the critical corpus
            assert scenario_hash(scene) == scenario_hash(critical[scene.scenario_id])
        else:  # a benign slot: a twin of the critical corpus's scene of that slot, with no interactor to meet
            assert twin["of"] in critical and scene.scenario_id == f"{twin['of']}-{twin['kind']}"
            assert scene.metadata["selection"]["interactions"] == []
    assert "hazard_prevalence" not in plain.to_dict() and mixed.to_dict()["hazard_prevalence"] == 0.5


def _riskmap(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "sim.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=600)


def test_a_critical_corpus_below_the_hazard_target_exits_1_naming_the_protocol(tmp_path):
    # the interactor arrives 3.5 s after the nominal ego: NOAP is through before it comes, so no hazard
    args = ["scenes", "build", "--family", "critical", "--n", "2", "--seed", str(SEED), "--scenes-per-map", "1",
            "--workers", "0", "--knob", "interactor_delay_s=3.5", "--hazard", "open", "--quiet"]
    low = _riskmap(*args, "--out", str(tmp_path / "low"), cwd=Path(__file__).parents[2])
    assert low.returncode == 1, low.stderr
    assert "falls below the hazard target" in low.stderr and "open_loop 0 %" in low.stderr
    kept = _riskmap(*args, "--out", str(tmp_path / "kept"), "--accept-low-hazard", cwd=Path(__file__).parents[2])
    assert kept.returncode == 0, kept.stderr
    assert "kept below the hazard target" in kept.stderr


def test_a_pool_at_interaction_share_zero_holds_no_logged_occluded_interaction(tmp_path):
    config = CorpusConfig(family="t_junction", n=3, seed=SEED, scenes_per_map=3, workers=0, pool="view_uncertainty",
                          interaction_share=0.0, max_attempts=8, preferred_attempts=1)
    summary = build_corpus(config, tmp_path / "pool", progress=False)
    assert summary.num_scenes == 3
    for scene in iter_scenarios([str(tmp_path / "pool")]):
        assert scene.metadata["selection"]["interactions"] == []
    assert config.to_dict()["interaction_share"] == 0.0
    with pytest.raises(ValueError, match="view_uncertainty pool only"):
        CorpusConfig(family="t_junction", interaction_share=0.1)


def test_a_pool_at_an_interaction_share_holds_exactly_its_quota_of_logged_occluded_interactions(tmp_path):
    # a per-slot draw alone gives a binomial count (200 slots at 0.05 gave 6); the writer keeps round(P n) exactly
    config = CorpusConfig(family="narrow_road", n=5, seed=SEED, scenes_per_map=5, workers=0, pool="view_uncertainty",
                          interaction_share=0.25, max_attempts=8, preferred_attempts=1)
    assert config.interaction_quota == 1  # 1.25 rounded; the first map's slots draw 2 that want one
    summary = build_corpus(config, tmp_path / "pool", progress=False)
    assert summary.num_scenes == 5
    scenes = list(iter_scenarios([str(tmp_path / "pool")]))
    assert sum(bool(s.metadata["selection"]["interactions"]) for s in scenes) == 1
    rows = [json.loads(line) for line in (tmp_path / "pool" / "index.jsonl").read_text().splitlines()]
    assert sum(r["status"] == "ok" and r["num_interactions"] > 0 for r in rows) == 1
    for row in rows:  # a slot that wanted the other kind, or came after its kind's quota filled, says so
        assert row["status"] == "ok" or row["kind"] == "interaction_share", row
    again = build_corpus(config, tmp_path / "again", progress=False)
    assert [scenario_hash(s) for s in iter_scenarios([str(again.out_dir)])] == [scenario_hash(s) for s in scenes]
    assert CorpusConfig(n=100, pool="view_uncertainty", interaction_share=0.05).interaction_quota == 5
    assert CorpusConfig(n=100, pool="view_uncertainty").interaction_quota is None
