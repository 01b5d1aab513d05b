"""``riskmap generate`` and ``riskmap report generation`` on a tiny hand-built scene."""

from __future__ import annotations

import json

import numpy as np

from results.generation import GenerationStats, agent_min_ttc_s
from scenarios.drivable import build_drivable_area
from scenarios.generated_scenes import generated_track_flags, without_generated_tracks
from scenarios.generators import make_generator
from scenarios.hidden import HiddenAgent
from scenarios.model import arrays_equal
from scenarios.womd import read_scenarios, write_scenarios
from sim.cli import main
from tests.scenarios.crossroads import crossroads_scenario


def _shard(tmp_path):
    path = tmp_path / "in.tfrecord"
    write_scenarios(path, [crossroads_scenario()])
    return path


def test_generate_writes_flagged_tracks_that_plain_readers_read(tmp_path, capsys) -> None:
    shard = _shard(tmp_path)
    assert main(["generate", "--generator", "rule", "--scenes", str(shard), "--out", str(tmp_path / "out"),
                 "--seed", "3", "--agents", "4", "--quiet"]) == 0
    assert "wrote 1 scene(s) with 4 rule hidden agent(s)" in capsys.readouterr().out
    scene = read_scenarios(tmp_path / "out" / "scenes-rule-s3.tfrecord.gz")[0]
    original = read_scenarios(shard)[0]  # as stored (WOMD keeps sizes, yaw and velocity as float32)
    assert scene.tracks.num_agents == original.tracks.num_agents + 4
    flags = generated_track_flags(scene)
    assert [f["sample_index"] for f in flags] == [0, 0, 0, 0] and all(f["generated"] for f in flags)
    assert scene.metadata["hidden_agents"]["generator"] == "rule"
    assert all(f["initial"]["lane_id"] == 200 and "hidden" in f["initial"]["reason"] for f in flags)
    rows = {int(i): r for r, i in enumerate(scene.tracks.ids)}
    for flag in flags:
        row = rows[flag["track_id"]]
        assert scene.tracks.valid[row, :81].all() and not scene.tracks.valid[row, 81:].any()
        start = np.asarray(flag["initial"]["xy_m"])
        np.testing.assert_allclose(scene.tracks.xy_m[row, 0], start, atol=1e-9)
    # The scene without its generated tracks is the original, and generation is seeded.
    stripped = without_generated_tracks(scene)
    assert arrays_equal(stripped.tracks, original.tracks)
    assert main(["generate", "--generator", "rule", "--scenes", str(shard), "--out", str(tmp_path / "again"),
                 "--seed", "3", "--agents", "4", "--quiet"]) == 0
    again = read_scenarios(tmp_path / "again" / "scenes-rule-s3.tfrecord.gz")[0]
    np.testing.assert_array_equal(again.tracks.xy_m, scene.tracks.xy_m)


def test_log_generation_flags_the_logged_agent_in_place(tmp_path, capsys) -> None:
    assert main(["generate", "--generator", "log", "--scenes", str(_shard(tmp_path)), "--out", str(tmp_path),
                 "--quiet"]) == 0
    scene = read_scenarios(tmp_path / "scenes-log-s0.tfrecord.gz")[0]
    assert scene.tracks.num_agents == 2
    assert [(f["track_id"], f["generated"]) for f in generated_track_flags(scene)] == [(2, False)]


def test_report_generation_json_keys_and_table(tmp_path, capsys) -> None:
    shard = _shard(tmp_path)
    assert main(["report", "generation", "--scenes", str(shard), "--generator", "log", "rule", "--json",
                 "--quiet"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert list(rows) == ["log", "rule"]
    for row in rows.values():
        assert {"ttc_s", "onroad_rate_pct", "offroad_dist_m", "interacting_agents"} <= set(row)
    assert rows["log"]["hidden_agents"] == 1 and rows["log"]["onroad_rate_pct"] == 100.0
    assert rows["log"]["interacting_agents"] == 1.0  # the crossing car
    assert rows["rule"]["interacting_agents"] > rows["log"]["interacting_agents"]
    assert main(["report", "generation", "--scenes", str(shard), "--generator", "log", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "Log-Replay" in text and "70.36" in text and "Definitions" in text


def test_table_two_columns_on_hand_made_agents() -> None:
    scenario = crossroads_scenario(with_hidden_car=False)
    drivable = build_drivable_area(scenario.road_map)
    t = 0.1 * np.arange(81)
    # Future 0 heads north on the crossing lane into the ego (x = 20 at t = 5 s); future 1 sits in the building.
    on_lane = np.column_stack([np.full(81, 20.0), -40.0 + 8.0 * t])
    off_road = np.tile([0.0, -30.0], (81, 1))
    agent = HiddenAgent(agent_id=9, initial=None, t_s=t, xy_m=np.stack([on_lane, off_road]),
                        yaw_rad=np.full((2, 81), np.pi / 2),
                        vel_mps=np.stack([np.tile([0.0, 8.0], (81, 1)), np.zeros((81, 2))]),
                        weights=np.array([0.75, 0.25]), source="rule", first_visible_step=np.array([-1, -1]))
    ttc = agent_min_ttc_s(scenario, 0, agent)
    assert 0.0 <= ttc < 0.75 * 10.0 + 0.25 * 100.0  # the crossing future collides within its window
    np.testing.assert_allclose(ttc, 0.75 * agent_min_ttc_s(scenario, 0, agent.__class__(
        **{**agent.__dict__, "xy_m": agent.xy_m[:1], "yaw_rad": agent.yaw_rad[:1], "vel_mps": agent.vel_mps[:1],
           "weights": np.ones(1), "first_visible_step": agent.first_visible_step[:1], "valid": agent.valid[:1]}))
        + 0.25 * 100.0)
    stats = GenerationStats()
    stats.add_scene(scenario, 0, [agent], drivable, add_to_logged=True)
    row = stats.summary()
    np.testing.assert_allclose(row["onroad_rate_pct"], 75.0)
    np.testing.assert_allclose(row["offroad_dist_m"], float(drivable.signed_distance_m(np.array([0.0, -30.0]))))
    assert row["offroad_dist_m"] > 15.0  # 18 m west of the crossing lane's kerb
    assert row["interacting_agents"] == 1.0


def test_the_drivable_area_follows_lanes_and_stops_at_kerbs() -> None:
    area = build_drivable_area(crossroads_scenario().road_map)
    sd = area.signed_distance_m(np.array([[0.0, 0.0], [20.0, -30.0], [60.0, 10.0], [0.0, -3.0], [26.0, -30.0],
                                          [500.0, 0.0], [0.0, 10.0]]))
    assert sd[0] < -1.0 and sd[1] < 0  # lane centres
    np.testing.assert_allclose(sd[2], 10.0 - 4.35, atol=0.5)  # no kerb there: lane + shoulder
    np.testing.assert_allclose(sd[6], 10.0 - 2.0, atol=0.5)  # the kerb at y = 2 bounds the road
    assert sd[3] > 0.5  # beyond the kerb at y = -2, within the shoulder's reach
    np.testing.assert_allclose(sd[4], 4.0, atol=0.5)  # 4 m east of the kerb at x = 22
    assert sd[5] > 300.0  # far off the raster


def test_the_generators_names_the_diffusion_module_when_it_is_missing() -> None:
    try:
        make_generator("diffusion")
    except ImportError as error:
        assert "diffusion" in str(error)
