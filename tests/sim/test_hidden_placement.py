"""Requested hidden agents are placed, or the row says why: counts, reasons, ``min_placed``, SUMO's tolerance."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from scenarios.hidden import HiddenAgent, HiddenAgentConfig
from scenarios.model import Lane, RoadMap, Scenario, Tracks, TrafficSignals
from scenarios.womd import write_scenarios
from sim.config import ClosedLoopConfig, RunConfig, run_hidden
from sim.engine.runner import run_episode
from sim.planning.methods import make_planner
from sim.protocols.hidden_agents import HIDDEN_ID_BASE, HiddenChoice

STEPS = 91
DT = 0.1


def _open_road(scenario_id: str = "open-road") -> Scenario:
    """The ego alone on a 200 m straight one-lane road along +x at 10 m/s: nothing hides any lane point."""
    t = np.arange(STEPS) * DT
    xy = np.column_stack([10.0 * t, np.zeros(STEPS)])[None]
    tracks = Tracks(ids=np.arange(1), object_type=np.ones(1, np.int8), xy_m=xy, z_m=np.zeros((1, STEPS)),
                    yaw_rad=np.zeros((1, STEPS)), vel_mps=np.tile([10.0, 0.0], (1, STEPS, 1)),
                    length_m=np.full((1, STEPS), 4.5), width_m=np.full((1, STEPS), 2.0),
                    height_m=np.full((1, STEPS), 1.6), valid=np.ones((1, STEPS), bool))
    lane = np.column_stack([np.arange(-20.0, 200.5, 0.5), np.zeros(441), np.zeros(441)])
    return Scenario(scenario_id=scenario_id, timestamps_s=t, current_index=10, tracks=tracks, sdc_index=0,
                    road_map=RoadMap(lanes=(Lane(1, lane, speed_limit_mph=25.0),)), signals=TrafficSignals.empty(STEPS))


def _generated(row: dict) -> list[dict]:
    return [e for e in json.loads(row["hidden_agents_json"]) if e["kind"] == "hidden"]


def test_min_placed_is_checked_and_defaults_to_every_requested_agent() -> None:
    assert HiddenAgentConfig(num_agents=3).required == 3
    assert HiddenAgentConfig(num_agents=3, min_placed=1).required == 1
    assert HiddenAgentConfig(num_agents=1, min_placed=2).required == 1  # never more than requested
    assert HiddenAgentConfig(generator="none", num_agents=3).required == 0
    for bad in (-1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="min_placed"):
            HiddenAgentConfig(min_placed=bad)
    assert RunConfig(hidden=run_hidden(generator="rule")).hash != \
        RunConfig(hidden=run_hidden(generator="rule", min_placed=0)).hash
    assert RunConfig().hash == RunConfig(hidden=run_hidden(min_placed=None)).hash


@pytest.mark.parametrize("protocol", ["open_loop", pytest.param("closed_loop", marks=pytest.mark.sumo)])
def test_an_episode_that_places_too_few_fails_with_a_reason_per_agent_unless_min_placed(protocol) -> None:
    scene = _open_road()
    closed = ClosedLoopConfig(max_steps=20, write_outputs=False)
    config = RunConfig(protocols=(protocol,), hidden=run_hidden(generator="rule", num_agents=2), closed_loop=closed)
    row, steps = run_episode(scene, "noap", 0, config)
    assert row["status"] == "failed" and steps is None
    assert row["error"].startswith("HiddenAgentShortfall: placed 0 of 2 requested hidden agents, 2 required")
    assert row["hidden_agents_requested"] == 2 and row["hidden_agents_placed"] == 0
    entries = _generated(row)
    assert len(entries) == 2 and not any(e["placed"] for e in entries)  # one entry per requested agent
    assert all(e["status"] == "not_sampled" and "no blind zone at step 0" in e["reason"] for e in entries)
    ids = ", ".join(str(e["id"]) for e in entries)
    assert f"agent {ids}: not_sampled: not found in the ego's blind zones: no blind zone at step 0" in row["error"]

    allowed = dataclasses.replace(config, hidden=dataclasses.replace(config.hidden, min_placed=0))
    row, steps = run_episode(scene, "noap", 0, allowed)
    assert row["status"] == "ok" and steps is not None and row["hidden_agents_placed"] == 0
    assert len(_generated(row)) == 2


@pytest.mark.sumo
def test_the_placed_count_leaves_out_the_logged_interactor(builtin_corpus) -> None:
    from scenarios.womd import iter_scenarios

    scene = next(s for s in iter_scenarios(str(builtin_corpus)) if s.scenario_id == "left_turn-s0-00000-t1")
    config = RunConfig(protocols=("closed_loop",), hidden=run_hidden(generator="rule", num_agents=1),
                       closed_loop=ClosedLoopConfig(write_outputs=False))
    row, _ = run_episode(scene, "noap", 0, config)
    entries = json.loads(row["hidden_agents_json"])
    logged = [e for e in entries if e["kind"] == "log" and e["status"] == "placed"]
    assert logged, entries  # the scene's logged occluded interactor is in SUMO ...
    assert row["status"] == "ok" and row["hidden_agents_requested"] == 1
    assert row["hidden_agents_placed"] == row["hidden_agents_inserted"] == 1  # ... and not counted
    assert sum(e["placed"] for e in _generated(row)) == 1


def _agent_beside_the_lane(offset_m: float) -> HiddenAgent:
    """A generated agent 100 m ahead of the ego (beyond its 50 m range), driving +x at 5 m/s, ``offset_m``
    beside the lane's centre line, over the whole window."""
    t = DT * np.arange(STEPS)
    xy = np.column_stack([100.0 + 5.0 * t, np.full(STEPS, offset_m)])[None]
    return HiddenAgent(HIDDEN_ID_BASE, None, t, xy, np.zeros((1, STEPS)), np.tile([5.0, 0.0], (1, STEPS, 1)),
                       np.ones(1), "rule", np.full(1, -1), 0)


@pytest.mark.sumo
@pytest.mark.parametrize(("offset_m", "placed"), [(0.5, True), (2.5, False)])
def test_an_agent_sumo_holds_farther_than_the_tolerance_from_its_pose_is_not_placed(monkeypatch, offset_m,
                                                                                      placed) -> None:
    from sim.protocols import closed_loop

    agent = _agent_beside_the_lane(offset_m)
    monkeypatch.setattr(closed_loop, "choose_hidden_agents",
                        lambda *args, **kwargs: HiddenChoice("rule", 0, (agent,), requested=1))
    config = RunConfig(protocols=("closed_loop",), hidden=run_hidden(generator="rule", num_agents=1),
                       closed_loop=ClosedLoopConfig(max_steps=20, write_outputs=False))
    log, _, result = closed_loop.run_closed_loop(_open_road(), make_planner("noap"), 0, config)
    row = result.row
    (entry,) = _generated(row)
    assert row["hidden_agents_placed"] == int(placed) and entry["placed"] is placed
    row_of_agent = list(log.agent_ids).index(HIDDEN_ID_BASE)
    if placed:
        assert entry["status"] == "placed"
        np.testing.assert_allclose(log.agent_xy_m[row_of_agent, 5, 1], offset_m, atol=0.6)
    else:  # SUMO snaps it onto the lane, 2.5 m from its pose, twice: never recorded off its pose
        assert entry["status"] == "rejected", entry
        assert "SUMO put it 2.50 m, 0 deg off its pose (tolerance 1.5 m, 30 deg)" in entry["reason"]
        assert entry["reason"].endswith("not placed")
        assert not log.agent_valid[row_of_agent].any()


def test_a_sweep_warns_of_a_point_that_placed_no_hidden_agent(tmp_path) -> None:
    from sim.engine import sweep

    shard = tmp_path / "road.tfrecord"
    write_scenarios(shard, [_open_road()])
    spec = sweep.spec_from_dict({"methods": ["noap"], "protocols": ["open_loop"], "scenes": {"paths": [str(shard)]},
                                 "config": {"open_loop": {"plan_steps": 10},
                                            "hidden": {"generator": "rule", "min_placed": 0}},
                                 "grid": {"hidden.num_agents": [1, 2]}}, "placement test")
    result = sweep.run_sweep(spec, tmp_path / "sweep", workers=1, progress=False)
    assert result.failed == 0 and len(result.placement_warnings) == 2
    assert "placed none of the 2 hidden agents its 1 episode(s) requested" in result.placement_warnings[1]
    assert result.placement_warnings[0] in sweep.format_summary(result)
    # tallied as the rows were written: the same as the rows read back, and as a resumed sweep's, which runs nothing
    assert sweep.placement_warnings(tmp_path / "sweep", result.points) == result.placement_warnings
    again = sweep.run_sweep(spec, tmp_path / "sweep", workers=1, progress=False)
    assert again.skipped == again.total == 2 and again.placement_warnings == result.placement_warnings


@pytest.mark.shared
@pytest.mark.sumo
@pytest.mark.torch
def test_on_the_real_scenes_every_requested_agent_is_placed_or_has_its_reason(womd_record_path) -> None:
    """Diffusion agents, closed loop, one per scene, on the three real scenes: placed, or a failed row whose
    error names a reason for the agent (2 of 3 were placed, one 30.8 m off, and one scene had no entry). A placed
    agent enters the record on its generated pose."""
    pytest.importorskip("torch")
    from scenarios.womd import iter_scenarios

    paths = [str(womd_record_path), str(womd_record_path.parent / "womd_two_more_scenarios.tfrecord")]
    config = RunConfig(protocols=("closed_loop",), hidden=run_hidden(generator="diffusion", num_agents=1),
                       closed_loop=ClosedLoopConfig(write_outputs=False))
    placed = 0
    for scene in iter_scenarios(paths):
        row, _ = run_episode(scene, "noap", 0, config)
        entries = _generated(row)
        assert row["hidden_agents_requested"] == 1 and entries, scene.scenario_id
        assert all(e["placed"] or e["reason"] for e in entries), entries
        if row["hidden_agents_placed"] == 1:
            assert row["status"] == "ok"
            (good,) = [e for e in entries if e["placed"]]
            assert "off its pose" not in good["reason"] or "re-placed on its pose" in good["reason"]
            assert good["entry_off_m"] <= 1.5, good  # it entered the record on its generated pose
        else:
            assert row["status"] == "failed" and "HiddenAgentShortfall" in row["error"], row["error"]
        placed += row["hidden_agents_placed"]
    assert placed >= 2
