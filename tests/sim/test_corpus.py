"""The SUMO-recorded scene corpus: tiny corpora built with 1 and 2 workers, re-checked scene by scene."""

from __future__ import annotations

import dataclasses
import functools
import json
import multiprocessing
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from networks.convert import convert_scenario
from scenarios import geometry
from scenarios.model import Lane, ObjectType, RoadMap, Scenario, SignalState, Tracks, TrafficSignals
from scenarios.selection import CONFLICT_TYPES, INTERACTION_TYPES, choose_ego, occluded_interactions
from scenarios.synthetic import SignalProgram, junction_lane_ids
from scenarios.womd import read_scenarios
from sim.corpus import (
    CONVERSION,
    FAMILY_INTERACTION_TYPES,
    NUM_STEPS,
    SUMO_ERROR,
    WORKER_DIED,
    CorpusBuildError,
    CorpusConfig,
    Rejection,
    build_corpus,
    build_scene,
    read_index,
    synthetic_map,
)
from sim.traffic import SignalRecorder, install_signal_programs

pytestmark = pytest.mark.sumo

# One map of each family (map m is family m mod 4), one slot each: left_turn is signalised.
SMALL = CorpusConfig(family="all", n=4, seed=0, scenes_per_map=1, warmup_s=20.0, shard_size=3)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("corpus-network-cache")


@pytest.fixture(scope="module")
def corpus_one(tmp_path_factory, cache_dir):
    out = tmp_path_factory.mktemp("corpus-1-worker")
    return out, build_corpus(dataclasses.replace(SMALL, workers=1), out, progress=False, cache_dir=cache_dir)


@pytest.fixture(scope="module")
def corpus_two(tmp_path_factory, cache_dir):
    out = tmp_path_factory.mktemp("corpus-2-workers")
    return out, build_corpus(dataclasses.replace(SMALL, workers=2), out, progress=False, cache_dir=cache_dir)


@pytest.fixture(scope="module")
def scenes(corpus_one) -> list[Scenario]:
    _, summary = corpus_one
    return read_scenarios([str(p) for p in summary.shards])


def _corpus_files(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file()}


def _program(map_scenario: Scenario) -> SignalProgram:
    spec = map_scenario.metadata["params"]["signal"]
    return SignalProgram(green_s=tuple(spec["green_s"]), yellow_s=spec["yellow_s"], all_red_s=spec["all_red_s"],
                         offset_s=spec["offset_s"])


def test_tiny_corpus_writes_n_decodable_scenes_in_shards(corpus_one, scenes):
    out, summary = corpus_one
    assert summary.num_scenes == SMALL.n == len(scenes)
    assert [p.name for p in summary.shards] == ["scenes-00000.tfrecord.gz", "scenes-00001.tfrecord.gz"]
    rows = read_index(out)
    accepted = [r for r in rows if r["status"] == "ok"]
    assert [r["scenario_id"] for r in accepted] == [s.scenario_id for s in scenes]
    assert '"scene_id"' not in (out / "index.jsonl").read_text()  # one name, the results' (scenario_id)
    assert len(rows) - len(accepted) == summary.num_rejected
    assert len({s.scenario_id for s in scenes}) == len(scenes)
    for scene, row in zip(scenes, accepted, strict=True):
        assert scene.scenario_id == f"{row['map_id']}-t{row['traffic_seed']}"
        assert scene.num_steps == NUM_STEPS and scene.current_index == 10
        np.testing.assert_allclose(scene.timestamps_s, np.arange(NUM_STEPS) * 0.1, atol=1e-9)
        assert scene.metadata["traffic"]["traffic_seed"] == row["traffic_seed"]
        assert scene.metadata["family"] == row["family"]
        assert (scene.tracks.object_type == ObjectType.VEHICLE).all()
        assert len(scene.road_map.occluders) > 0  # the map's occluders are kept


def test_an_index_written_before_the_rename_reads_its_scene_ids_as_scenario_ids(tmp_path):
    old_rows = [{"status": "ok", "scene_id": "left_turn-s0-00000-t1", "attempts": []},
                {"status": "rejected", "scene_id": "t_junction-s0-00001-t3", "kind": "sumo_error",
                 "attempts": [{"scene_id": "t_junction-s0-00001-t3", "traffic_seed": 3, "kind": "sumo_error",
                               "reason": "SUMO failed"}]}]
    (tmp_path / "index.jsonl").write_text("".join(json.dumps(r) + "\n" for r in old_rows))
    rows = read_index(tmp_path)
    assert [r["scenario_id"] for r in rows] == ["left_turn-s0-00000-t1", "t_junction-s0-00001-t3"]
    assert rows[1]["attempts"][0]["scenario_id"] == "t_junction-s0-00001-t3"
    assert not any("scene_id" in r or any("scene_id" in a for a in r["attempts"]) for r in rows)


def test_every_scene_has_an_sdc_with_a_real_occluded_interaction(corpus_one, scenes):
    out, _ = corpus_one
    rows = [r for r in read_index(out) if r["status"] == "ok"]
    for scene, row in zip(scenes, rows, strict=True):
        sdc = scene.sdc_index
        assert sdc >= 0 and scene.tracks_to_predict.tolist() == [sdc]
        assert int(scene.tracks.ids[sdc]) == row["ego_id"]
        found = occluded_interactions(scene, sdc, SMALL.selection)  # re-checked on the decoded scene
        assert found, scene.scenario_id
        assert sorted({i.other_id for i in found}) == scene.objects_of_interest.tolist() == row["hidden_agent_ids"]
        assert min(i.hidden_steps for i in found) >= SMALL.selection.min_hidden_steps
        assert row["gap_m"] < SMALL.selection.conflict_distance_m
        assert 0.0 <= row["time_gap_s"] <= SMALL.selection.max_time_gap_s
        # every interaction is typed, the same way on the decoded scene, and none is following or passing
        assert [i["type"] for i in row["interactions"]] == [i.interaction_type for i in found]
        assert {i["type"] for i in row["interactions"]} <= set(CONFLICT_TYPES)
        preferred = FAMILY_INTERACTION_TYPES.get(row["family"], ())
        primary = max(row["interactions"], key=lambda i: (i["type"] in preferred, i["hidden_steps"], -i["other_id"]))
        assert (row["interaction_type"], row["hidden_steps"]) == (primary["type"], primary["hidden_steps"])


def test_the_summary_counts_the_interaction_types_of_the_written_scenes(corpus_one):
    out, summary = corpus_one
    rows = [r for r in read_index(out) if r["status"] == "ok"]
    mix = summary.type_mix
    assert set(mix["interactions"]) == set(INTERACTION_TYPES)
    assert sum(mix["interactions"].values()) == sum(len(r["interactions"]) for r in rows)
    assert sum(mix["scenes"].values()) == summary.num_scenes == sum(sum(f.values()) for f in mix["by_family"].values())
    assert mix["interactions"]["following"] == mix["interactions"]["passing"] == 0
    assert {f: sum(t.values()) for f, t in mix["ego_turns"].items()} == {
        f: sum(t.values()) for f, t in mix["by_family"].items()}
    assert all(r["ego_turn"] in ("left", "straight", "right", "uturn") for r in rows)
    for kind in CONFLICT_TYPES:
        assert mix["scenes_with"][kind] == sum(any(i["type"] == kind for i in r["interactions"]) for r in rows)


def test_the_prefilter_keeps_every_candidate_with_a_conflict_and_the_stored_ego_is_the_choice(scenes):
    from scenarios.selection import _candidates, may_conflict, path_conflicts, stored_choice

    for scene in scenes:
        unlabelled = scene.replace(sdc_index=-1, tracks_to_predict=np.zeros(0, np.int64),
                                   prediction_difficulty=np.zeros(0, np.int8))
        candidates = _candidates(unlabelled, SMALL.selection)
        kept = set(may_conflict(unlabelled, candidates, SMALL.selection))
        assert {c for c in candidates if path_conflicts(unlabelled, c, SMALL.selection)} <= kept
        preferred = FAMILY_INTERACTION_TYPES.get(scene.metadata["family"], ())
        chosen, stored = choose_ego(unlabelled, SMALL.selection, preferred_types=preferred), stored_choice(scene)
        assert chosen is not None and stored is not None
        assert chosen.ego_index == stored.ego_index == scene.sdc_index
        assert [(i.other_id, i.interaction_type) for i in chosen.interactions] == [
            (i.other_id, i.interaction_type) for i in stored.interactions]


def test_boxes_lie_on_the_womd_lanes_and_move_along_their_yaw(scenes):
    for scene in scenes:
        tracks = scene.tracks
        lanes = [lane.xy_m for lane in scene.road_map.lanes]
        points = tracks.xy_m[tracks.valid]  # (N, 2)
        distance = geometry.distance_to_polylines(points, lanes)
        assert np.median(distance) < 1.0, scene.scenario_id
        assert np.quantile(distance, 0.95) < 2.0, scene.scenario_id
        # presence is one contiguous block per vehicle (no teleports)
        starts = np.diff(tracks.valid.astype(np.int8), axis=1) == 1
        assert (starts.sum(axis=1) + tracks.valid[:, 0] == 1).all()
        # between consecutive valid steps a moving box advances along its yaw at its speed
        both = tracks.valid[:, 1:] & tracks.valid[:, :-1] & (tracks.speed_mps[:, :-1] > 3.0)  # (A, T-1)
        step = np.diff(tracks.xy_m, axis=1)[both]  # (M, 2)
        heading = np.stack([np.cos(tracks.yaw_rad[:, :-1]), np.sin(tracks.yaw_rad[:, :-1])], axis=-1)[both]
        along = np.einsum("mk,mk->m", step, heading)
        assert np.median(along / np.linalg.norm(step, axis=1)) > 0.99
        speed = 0.5 * (tracks.speed_mps[:, :-1] + tracks.speed_mps[:, 1:])[both]
        np.testing.assert_allclose(np.median(np.linalg.norm(step, axis=1) / (speed * 0.1)), 1.0, atol=0.05)
        low, high = SMALL.demand.length_m
        assert low - 1e-6 <= tracks.length_m[tracks.valid].min() <= tracks.length_m[tracks.valid].max() <= high + 1e-6


def test_signal_states_follow_the_maps_full_cycle_on_its_connector_lanes(scenes):
    signalised = [s for s in scenes if s.metadata["family"] == "left_turn"]
    assert signalised
    for scene in signalised:
        signals = scene.signals
        assert signals.lane_ids.size > 0
        assert set(signals.lane_ids.tolist()) <= junction_lane_ids(scene)
        assert signals.reported.all()
        assert set(np.unique(signals.state).tolist()) <= {int(SignalState.GO), int(SignalState.CAUTION),
                                                          int(SignalState.STOP)}
        (light,) = scene.metadata["traffic"]["signals"].values()
        assert light["source"] == "synthetic_program"
        program = _program(scene)
        # recorded step k ends at SUMO time warmup + (k + 1) dt; its state is the program's mid-step one
        t_s = light["phase_offset_s"] + SMALL.warmup_s + (np.arange(NUM_STEPS) + 0.5) * 0.1
        expected = np.stack([program.states(group, t_s) for group in (0, 1)])  # (2, T)
        for column in signals.state.T:
            assert (expected == column[None, :]).all(axis=1).any()


def test_installed_programs_run_the_maps_whole_cycle_in_sumo(tmp_path, cache_dir):
    from sim.sumo import SumoSimulation

    map_scenario = synthetic_map(SMALL, 0)  # left_turn
    net = convert_scenario(map_scenario, tmp_path / "net", cache_dir=cache_dir)
    program = _program(map_scenario)
    cycle_steps = round((sum(program.green_s) + 2 * (program.yellow_s + program.all_red_s)) / 0.1)
    with SumoSimulation(net) as sim:
        installed = install_signal_programs(sim, net, map_scenario, np.random.default_rng(7))
        recorder = SignalRecorder(sim, net, map_scenario)
        recorded = []
        for _ in range(cycle_steps + 50):  # one cycle and a bit: the program repeats
            sim.step()
            recorded.append(recorder.record())
    (light,) = installed.values()
    assert light["source"] == "synthetic_program"
    recorded = np.stack(recorded)  # (T, S)
    t_s = light["phase_offset_s"] + (np.arange(len(recorded)) + 0.5) * 0.1  # the middle of each step
    expected = np.stack([program.states(group, t_s) for group in (0, 1)])  # (2, T)
    groups = set()
    for column, lane_id in zip(recorded.T, map_scenario.signals.lane_ids, strict=True):
        agreement = (expected == column[None, :]).mean(axis=1)
        assert agreement.max() == 1.0, int(lane_id)
        groups.add(int(agreement.argmax()))
        assert {int(SignalState.GO), int(SignalState.CAUTION), int(SignalState.STOP)} == set(column.tolist())
    assert groups == {0, 1}  # both directions get their green


def test_same_config_gives_the_same_bytes_for_one_and_two_workers(corpus_one, corpus_two):
    out_one, summary_one = corpus_one
    out_two, summary_two = corpus_two
    files_one, files_two = _corpus_files(out_one), _corpus_files(out_two)
    assert set(files_one) == set(files_two) >= {"index.jsonl", "manifest.json", "scenes-00000.tfrecord.gz"}
    for name, data in files_one.items():
        assert data == files_two[name], name
    assert summary_one.rejected == summary_two.rejected


def _map_with_a_broken_middle(config: CorpusConfig, map_index: int) -> Scenario:
    """Synthetic maps, except map 1: one single-point lane, which the converter rejects."""
    if map_index != 1:
        return synthetic_map(config, map_index)
    lane = Lane(id=1, xyz_m=np.zeros((1, 3)))
    return Scenario(scenario_id="broken-map", timestamps_s=np.arange(91) * 0.1, current_index=10,
                    tracks=Tracks.empty(91), sdc_index=-1, road_map=RoadMap(lanes=(lane,)),
                    signals=TrafficSignals.empty(91))


def test_an_unconvertible_map_is_a_rejection_row_and_the_rest_is_written(tmp_path, cache_dir):
    config = CorpusConfig(family="narrow_road", n=2, scenes_per_map=1, warmup_s=20.0, workers=0)
    summary = build_corpus(config, tmp_path, progress=False, cache_dir=cache_dir,
                           map_builder=_map_with_a_broken_middle)
    assert summary.num_scenes == 2
    rows = read_index(tmp_path)
    broken = [r for r in rows if r["map_index"] == 1]
    assert len(broken) == 1 and broken[0]["status"] == "rejected" and broken[0]["kind"] == CONVERSION
    assert "rejected the map" in broken[0]["reason"]
    assert summary.rejection_counts.get(CONVERSION) == 1
    written = read_scenarios([str(p) for p in summary.shards])
    assert [s.metadata["index"] for s in written] == [r["map_index"] for r in rows if r["status"] == "ok"]
    assert 1 not in [s.metadata["index"] for s in written]


def test_a_sumo_failure_is_a_rejection_and_the_next_scene_still_runs(tmp_path, cache_dir):
    config = CorpusConfig(family="narrow_road", n=1, warmup_s=20.0)
    map_scenario = synthetic_map(config, 0)
    net = convert_scenario(map_scenario, tmp_path / "net", cache_dir=cache_dir)
    missing = dataclasses.replace(net, net_path=tmp_path / "missing.net.xml")
    rejection = build_scene(map_scenario, 0, config, missing)
    assert isinstance(rejection, Rejection) and rejection.kind == SUMO_ERROR
    assert "SUMO did not start" in rejection.reason
    for traffic_seed in range(config.max_attempts):
        scene = build_scene(map_scenario, traffic_seed, config, net)  # libsumo recovered in this process
        if isinstance(scene, Scenario):
            break
    assert isinstance(scene, Scenario)
    assert scene.tracks.num_agents > 0


def _map_that_kills_its_worker(marker: str, config: CorpusConfig, map_index: int) -> Scenario:
    """Map 1 SIGKILLs the worker process building it (as a segfaulting libsumo would): once while
    ``marker`` does not exist, every time when ``marker`` is empty. Never kills the test process."""
    in_worker = multiprocessing.parent_process() is not None
    if in_worker and map_index == 1 and (not marker or not os.path.exists(marker)):
        if marker:
            Path(marker).write_text("killed")
        os.kill(os.getpid(), signal.SIGKILL)
    return synthetic_map(config, map_index)


def test_a_dead_worker_is_replaced_and_the_corpus_is_unchanged(tmp_path, cache_dir):
    config = CorpusConfig(family="narrow_road", n=3, scenes_per_map=1, warmup_s=20.0, workers=2)
    clean = build_corpus(dataclasses.replace(config, workers=0), tmp_path / "clean", progress=False,
                         cache_dir=cache_dir)
    builder = functools.partial(_map_that_kills_its_worker, str(tmp_path / "killed"))
    summary = build_corpus(config, tmp_path / "killed-once", progress=False, cache_dir=cache_dir,
                           map_builder=builder)
    assert (tmp_path / "killed").is_file()
    assert summary.pool_restarts == 1
    assert summary.num_scenes == clean.num_scenes == 3
    assert _corpus_files(tmp_path / "killed-once") == _corpus_files(tmp_path / "clean")


def test_a_map_that_always_kills_its_worker_is_a_rejection_row(tmp_path, cache_dir):
    config = CorpusConfig(family="narrow_road", n=2, scenes_per_map=1, warmup_s=20.0, workers=2)
    summary = build_corpus(config, tmp_path, progress=False, cache_dir=cache_dir,
                           map_builder=functools.partial(_map_that_kills_its_worker, ""))
    assert summary.num_scenes == 2
    assert summary.rejection_counts == {WORKER_DIED: 1}
    rows = read_index(tmp_path)
    assert [(r["map_index"], r["status"]) for r in rows] == [(0, "ok"), (1, "rejected"), (2, "ok")]
    assert summary.pool_restarts >= 2  # once with others in flight, once alone


def _every_map_kills_its_worker(config: CorpusConfig, map_index: int) -> Scenario:
    """Every map SIGKILLs its worker (as a script that re-runs its own work in each worker would)."""
    if multiprocessing.parent_process() is not None:
        os.kill(os.getpid(), signal.SIGKILL)
    return synthetic_map(config, map_index)


def test_a_build_whose_every_worker_dies_raises_and_leaves_no_manifest_to_trust(tmp_path, cache_dir):
    config = CorpusConfig(family="narrow_road", n=1, scenes_per_map=1, warmup_s=20.0, workers=1, max_maps=1)
    with pytest.raises(CorpusBuildError, match=r"built no scene from 1 map\(s\).*worker_died"):
        build_corpus(config, tmp_path, progress=False, cache_dir=cache_dir, map_builder=_every_map_kills_its_worker)
    assert not (tmp_path / "manifest.json").exists()  # a later call builds again, instead of reading 0 scenes


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="family"):
        CorpusConfig(family="roundabout")
    with pytest.raises(ValueError, match="scenes_per_map"):
        CorpusConfig(scenes_per_map=0)
    with pytest.raises(ValueError, match="warmup_s"):
        CorpusConfig(warmup_s=20.05)
    with pytest.raises(ValueError, match="flow_vph_per_lane"):
        dataclasses.replace(SMALL.demand, flow_vph_per_lane=(900.0, 100.0))


def test_a_left_turn_slot_retries_seeds_for_an_oncoming_left_turn_and_falls_back_to_the_first_scene(cache_dir):
    from scenarios.selection import ONCOMING_LEFT_TURN
    from sim.corpus import NOT_PREFERRED, build_map_slots

    config = CorpusConfig(family="left_turn", n=1, seed=0, warmup_s=30.0, workers=0)
    assert FAMILY_INTERACTION_TYPES["left_turn"] == (ONCOMING_LEFT_TURN,)
    once, retried = (build_map_slots(dataclasses.replace(config, preferred_attempts=k), 0, (4,), str(cache_dir))[0]
                     for k in (1, 3))
    assert once.data is not None and retried.data is not None
    assert once.row["interaction_type"] != ONCOMING_LEFT_TURN  # this slot's first scene is another conflict
    skipped = [a for a in retried.row["attempts"] if a["kind"] == NOT_PREFERRED]
    assert skipped, "the retry never found a second scene"
    assert all(a["traffic_seed"] > once.row["traffic_seed"] for a in skipped)
    if retried.row["interaction_type"] == ONCOMING_LEFT_TURN:
        assert retried.row["traffic_seed"] > once.row["traffic_seed"]
    else:  # none of the seeds had one: the first scene is kept, byte for byte
        assert retried.row["traffic_seed"] == once.row["traffic_seed"] and retried.data == once.data
    tried = sorted([a["traffic_seed"] for a in retried.row["attempts"]] + [retried.row["traffic_seed"]])
    assert tried == list(range(4 * config.max_attempts, 4 * config.max_attempts + len(tried)))  # each seed once
