"""No train/eval overlap: checkpoints record their scenes' hashes, runs count the evaluation scenes a model saw."""

from __future__ import annotations

import dataclasses
import sys

import pytest

from scenarios.provenance import RECORD_KEY, SCENE_HASH_NAME, checkpoint_scenes_record, scenes_record, seen_scene_hashes
from sim.engine.overlap import model_overlap, overlap_warnings, shipped_checkpoints
from sim.engine.runner import scenario_hash
from tests.scenarios.tiny import tiny_scenario

# Shipped models whose training scenes are not recorded yet, with the reason. Every other shipped model
# must record its scenes (test_every_shipped_model_records_its_scenes_and_has_seen_no_builtin_scene).
SCENES_UNKNOWN: dict[str, str] = {}  # every shipped model records its scenes


def test_a_record_holds_train_and_val_hashes_by_the_run_s_own_scene_hash() -> None:
    a, b = tiny_scenario("a"), tiny_scenario("b", num_steps=12)
    record = scenes_record([a], [b])
    assert record == {"hash": SCENE_HASH_NAME, "train": {"a": scenario_hash(a)}, "val": {"b": scenario_hash(b)}}
    assert seen_scene_hashes(record) == {scenario_hash(a): "a", scenario_hash(b): "b"}
    assert seen_scene_hashes(None) is None and seen_scene_hashes({**record, "hash": "md5"}) is None  # unknown
    assert checkpoint_scenes_record({RECORD_KEY: record}) == record  # the risk nets' layout
    assert checkpoint_scenes_record({"provenance": {RECORD_KEY: record}}) == record  # generator / OPBP
    assert checkpoint_scenes_record({"provenance": {"scenes": 40}}) is None


def test_each_data_key_digest_moves_with_what_its_data_depends_on() -> None:
    from scenarios.provenance import content_digest, encoding_digest, tracks_digest
    from scenarios.womd import decode_scenario, encode_scenario

    a, b = tiny_scenario("a"), tiny_scenario("b")
    copy = decode_scenario(encode_scenario(a))  # a round trip through the WOMD encoding is the same scene
    assert (encoding_digest(copy), content_digest(copy), tracks_digest([copy])) == \
        (encoding_digest(a), content_digest(a), tracks_digest([a]))
    moved_xy = a.tracks.xy_m.copy()
    moved_xy[0, 0, 0] += 0.5
    moved = dataclasses.replace(a, tracks=dataclasses.replace(a.tracks, xy_m=moved_xy))
    assert encoding_digest(moved) != encoding_digest(a) and content_digest(moved) != content_digest(a)
    assert tracks_digest([moved]) != tracks_digest([a])
    relabelled = dataclasses.replace(a, metadata_json='{"note": "other"}')  # the tracks' positions are the same
    assert content_digest(relabelled) != content_digest(a) and tracks_digest([relabelled]) == tracks_digest([a])
    assert tracks_digest([a, b]) != tracks_digest([b, a])  # an ordered list of scenes


@pytest.mark.torch
def test_overlap_counts_and_names_the_evaluation_scenes_a_model_has_seen(tmp_path) -> None:
    import torch

    seen, unseen = tiny_scenario("seen"), tiny_scenario("unseen", num_steps=12)
    renamed = dataclasses.replace(seen, scenario_id="same-content")  # another id, another encoding
    torch.save({"provenance": {RECORD_KEY: scenes_record([seen])}}, tmp_path / "model.pt")
    torch.save({"provenance": {"scenes": 1}}, tmp_path / "old.pt")
    run = {s.scenario_id: scenario_hash(s) for s in (seen, unseen, renamed)}
    report = model_overlap(run, [tmp_path / "model.pt", tmp_path / "old.pt"])
    model, old = report[str(tmp_path / "model.pt")], report[str(tmp_path / "old.pt")]
    assert model == {"scenes_known": True, "model_scenes": 1, "evaluation_scenes_seen": 1, "seen": ["seen"]}
    assert old["scenes_known"] is False and old["evaluation_scenes_seen"] is None
    lines = overlap_warnings(report)
    assert any("model.pt" in line and "1 evaluation scene(s)" in line and "seen" in line for line in lines)
    assert any("old.pt" in line and "unknown" in line for line in lines)


@pytest.mark.torch
@pytest.mark.sumo
def test_every_shipped_model_records_its_scenes_and_has_seen_no_builtin_scene(builtin_corpus) -> None:
    from scenarios.womd import iter_scenarios

    hashes = {s.scenario_id: scenario_hash(s) for s in iter_scenarios([str(builtin_corpus)])}
    report = model_overlap(hashes)
    assert {p for p in report} >= {"risk/checkpoints/scene_informer.pt", "scenarios/checkpoints/diffusion_default.pt"}
    assert len(report) == len(shipped_checkpoints())
    for model, entry in report.items():
        if not entry["scenes_known"]:
            assert model in SCENES_UNKNOWN, f"{model}: records no training scenes"
            continue
        assert entry["model_scenes"] > 0, model
        assert entry["evaluation_scenes_seen"] == 0, f"{model} has seen {entry['seen']}"


@pytest.mark.slow
@pytest.mark.torch
@pytest.mark.sumo
def test_no_shipped_model_has_seen_a_scene_of_any_builtin_corpus() -> None:
    """Every built-in evaluation corpus, the 100-scene critical one included (slow: builds it)."""
    from sim.engine.overlap import builtin_evaluation_hashes

    hashes = {scene_id: digest for digest, scene_id in builtin_evaluation_hashes(progress=False).items()}
    assert len(hashes) >= 140  # 100 critical + 40 legacy scenes
    for model, entry in model_overlap(hashes).items():
        assert entry["evaluation_scenes_seen"] == 0 or model in SCENES_UNKNOWN, f"{model} has seen {entry['seen']}"


def test_a_run_counts_the_overlap_of_every_checkpoint_its_config_names(tmp_path) -> None:
    """The shipped models, and a model the config names (a diffusion generator's ``[hidden] checkpoint``): a run
    counts what each has seen of its scenes (``sim.engine.runner.run`` keeps it in the manifest)."""
    from sim.config import RunConfig, run_hidden
    from sim.engine.overlap import run_checkpoints

    generator = tmp_path / "my-diffusion.pt"
    generator.write_bytes(b"weights")
    config = RunConfig(hidden=run_hidden(generator="diffusion", checkpoint=str(generator)))
    assert set(run_checkpoints(config)) == {*shipped_checkpoints(), generator.resolve()}
    assert run_checkpoints(RunConfig()) == shipped_checkpoints()
    # a method's table of a method the run does not run names nothing it loads
    idle = RunConfig(methods=("noap",), method_configs={"opbp": {"checkpoint": str(tmp_path / "absent.pt")}})
    assert run_checkpoints(idle) == shipped_checkpoints()


@pytest.mark.torch
def test_a_checkpoint_that_cannot_be_read_is_reported_unknown_naming_why(tmp_path) -> None:
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file")
    entry = model_overlap({"a": "h"}, [garbage])[str(garbage)]
    assert entry["scenes_known"] is False and entry["unread"].startswith("cannot read it (")
    assert overlap_warnings({str(garbage): entry}) == [f"{garbage}: not checked, {entry['unread']}; it may have "
                                                       "seen evaluation scenes"]


def test_without_torch_the_models_are_reported_unread_and_the_run_goes_on(tmp_path, monkeypatch) -> None:
    """An install without the ``ml`` extra cannot read a checkpoint (nor load one): the overlap says so per model
    instead of failing the run (``riskmap run --method noap`` used to stop at its manifest)."""
    model = tmp_path / "model.pt"
    model.write_bytes(b"weights")
    monkeypatch.setitem(sys.modules, "torch", None)
    report = model_overlap({"a": "h"}, [model])
    assert report[str(model)] == {"scenes_known": False, "model_scenes": None, "evaluation_scenes_seen": None,
                                  "seen": [], "unread": "torch is not installed"}
    assert overlap_warnings(report) == [f"{model}: not checked (torch is not installed; a run without it cannot "
                                        "load the model either)"]
