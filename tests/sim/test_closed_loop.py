"""The closed loop in SUMO on tiny scenes: stopping, hidden agents, right of way, determinism, faults, pairing."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from results.metrics import compute_metrics
from scenarios.model import Lane, RoadMap, Scenario, Tracks, TrafficSignals
from scenarios.womd import write_scenarios
from sim.config import ClosedLoopConfig, OpenLoopConfig, RunConfig, run_hidden
from sim.engine.runner import run, run_episode
from sim.planning.methods import make_planner
from sim.protocols.closed_loop import run_closed_loop

pytestmark = pytest.mark.sumo

STEPS = 91
DT = 0.1


def _straight_scene(agents: list[tuple[float, float]], scenario_id: str = "road", lanes: bool = True) -> Scenario:
    """A 200 m straight one-lane road along +x; agents as (x0 [m], speed [m/s]) on it, the first the ego."""
    n = len(agents)
    t = np.arange(STEPS) * DT
    xy = np.stack([np.column_stack([x0 + v * t, np.zeros(STEPS)]) for x0, v in agents])
    vel = np.stack([np.tile([v, 0.0], (STEPS, 1)) for _, v in agents])
    tracks = Tracks(ids=np.arange(n), object_type=np.ones(n, np.int8), xy_m=xy, z_m=np.zeros((n, STEPS)),
                    yaw_rad=np.zeros((n, STEPS)), vel_mps=vel, length_m=np.full((n, STEPS), 4.5),
                    width_m=np.full((n, STEPS), 2.0), height_m=np.full((n, STEPS), 1.6),
                    valid=np.ones((n, STEPS), bool))
    lane = np.column_stack([np.arange(-20.0, 200.5, 0.5), np.zeros(441), np.zeros(441)])
    road = RoadMap(lanes=(Lane(1, lane, speed_limit_mph=25.0),) if lanes else ())
    return Scenario(scenario_id=scenario_id, timestamps_s=t, current_index=10, tracks=tracks, sdc_index=0,
                    road_map=road, signals=TrafficSignals.empty(STEPS))


@pytest.fixture(scope="module")
def junction_scene() -> Scenario:
    """A T-junction of the built-in corpus's map set with recorded SUMO traffic (the corpus scene t14)."""
    import tempfile

    from networks.convert import convert_scenario
    from scenarios.synthetic import build_map
    from sim.corpora import DEFAULT_CORPUS_SCENES
    from sim.corpus import CorpusConfig, build_scene

    config = CorpusConfig(family="all", n=DEFAULT_CORPUS_SCENES, seed=0, scenes_per_map=5)
    map_scenario = build_map("t_junction", 0, 1)
    net = convert_scenario(map_scenario, tempfile.mkdtemp(prefix="riskmap-test-"))
    scene = build_scene(map_scenario, 14, config, net)
    assert isinstance(scene, Scenario), scene
    return scene


def test_a_parked_car_sumo_cannot_take_stays_as_a_static_box_that_occludes() -> None:
    scene = _straight_scene([(0.0, 10.0), (40.0, 0.0)])
    tracks = scene.tracks
    xy = tracks.xy_m.copy()
    xy[1, :, 1] = 6.0  # parked 6 m beside the one-lane road: no lane under it
    scene = dataclasses.replace(scene, tracks=dataclasses.replace(tracks, xy_m=xy))
    config = RunConfig(protocols=("closed",), closed_loop=ClosedLoopConfig(max_steps=10, write_outputs=False))
    kept, _, kept_result = run_closed_loop(scene, make_planner("noap"), 0, config)
    dropped_config = dataclasses.replace(config, closed_loop=dataclasses.replace(config.closed_loop,
                                                                                 static_unplaced=False))
    dropped, _, dropped_result = run_closed_loop(scene, make_planner("noap"), 0, dropped_config)
    assert kept_result.row["vehicles_static"] == 1 and dropped_result.row["vehicles_rejected"] == 1
    assert [p["status"] for p in json.loads(kept_result.row["placements_json"])] == ["static"]
    # SUMO puts it on the lane; the placement check finds it 6 m off and removes it, after which it is
    # either gone or a static box at its logged pose.
    assert kept.agent_valid[0].all() and not dropped.agent_valid[0, 3:].any()
    np.testing.assert_allclose(kept.agent_xy_m[0, 3:], np.broadcast_to([40.0, 6.0], kept.agent_xy_m[0, 3:].shape))
    # It hides what is behind it: some rays end at it rather than at the sensor's range.
    assert kept_result.row["_fov_distance_m"][-1].min() < config.fov.range_m - 5.0
    assert dropped_result.row["_fov_distance_m"][-1].min() == pytest.approx(config.fov.range_m)


def test_an_ego_that_must_stop_for_a_visible_stopped_vehicle_stops() -> None:
    scene = _straight_scene([(0.0, 10.0), (60.0, 0.0)])
    log, ego, result = run_closed_loop(scene, make_planner("noap"), 0, RunConfig(protocols=("closed",)))
    metrics = compute_metrics(log)
    assert ego.ego_index == 0 and result.row["vehicles_rejected"] == 0
    assert metrics["collision"] == 0 and result.row["sumo_collisions"] == 0
    assert log.agent_visible[0, 20:].all()  # in range from 50 m on, nothing hides it
    assert np.linalg.norm(log.ego_vel_mps[-1]) < 0.5  # came to a stop
    assert 0.3 < metrics["min_distance_m"] < 15.0  # behind it, not short of it by a block
    np.testing.assert_allclose(log.agent_xy_m[0, -1], [60.0, 0.0], atol=0.3)  # held where it stands


def test_a_hidden_agent_is_unseen_at_insertion_and_seen_later(junction_scene) -> None:
    config = RunConfig(protocols=("closed",), hidden=run_hidden(generator="rule", num_agents=3))
    log, _, result = run_closed_loop(junction_scene, make_planner("noap"), 0, config)
    hidden = [h for h in json.loads(result.row["hidden_agents_json"]) if h["kind"] == "hidden"]
    inserted = [h for h in hidden if h["status"] in ("placed", "replaced", "released")]
    assert inserted, hidden
    first_visible = json.loads(result.row["hidden_first_visible_json"])
    seen_later = 0
    for agent in inserted:
        row = int(np.flatnonzero(log.agent_ids == agent["id"])[0])
        at = round(agent["insert_t_s"] / DT)
        assert not log.agent_visible[row, at]  # the ego could not see it where it entered
        if log.agent_visible[row].any():
            seen_later += 1
            assert first_visible[str(agent["id"])] > agent["insert_t_s"]
    assert seen_later >= 1


def test_sumo_yields_at_a_junction_as_its_network_says(junction_scene) -> None:
    """On the T-junction, the vehicle whose link has no priority waits for the one whose link has it."""
    import tempfile

    from networks.convert import convert_scenario
    from scenarios.synthetic import build_map
    from sim.sumo import SumoSimulation, _libsumo

    net = convert_scenario(build_map("t_junction", 0, 1), tempfile.mkdtemp(prefix="riskmap-test-"))
    libsumo = _libsumo()
    with SumoSimulation(net, step_length_s=DT, seed=1, extra_args=("--collision.check-junctions", "true")) as sim:
        routes = sim.enumerate_routes()
        priority: dict[tuple[str, str], bool] = {}
        for route in routes:
            lane = f"{route.edges[0]}_0"
            for link in libsumo.lane.getLinks(lane):
                if libsumo.lane.getEdgeID(link[0]) == route.edges[1]:
                    priority[route.edges[:2]] = bool(link[1])
        minor = next(r for r in routes if priority.get(r.edges[:2]) is False)
        junction = libsumo.edge.getToJunction(minor.edges[0])
        major = next(r for r in routes if priority.get(r.edges[:2]) is True and r.kind == "straight"
                     and libsumo.edge.getToJunction(r.edges[0]) == junction)
        for name, route in (("minor", minor), ("major", major)):
            length = libsumo.lane.getLength(f"{route.edges[0]}_0")
            sim.add_vehicle(name, route.edges, depart_pos_m=max(length - 30.0, 0.0), depart_speed_mps=8.0)
        entered: dict[str, float] = {}
        for _ in range(200):
            sim.step()
            for name in ("minor", "major"):
                if name in libsumo.vehicle.getIDList() and libsumo.vehicle.getLaneID(name).startswith(":"):
                    entered.setdefault(name, sim.time_s)
        assert "minor" in entered and "major" in entered
        assert entered["major"] < entered["minor"]


def test_same_seed_same_numbers_and_seeds_drive_the_traffic(junction_scene) -> None:
    config = RunConfig(protocols=("closed",), closed_loop=ClosedLoopConfig(max_steps=30, write_outputs=False))
    rows = [run_episode(junction_scene, "noap", seed, config, protocol="closed")[0] for seed in (0, 0, 1)]
    assert all(r["status"] == "ok" for r in rows), [r["error"] for r in rows]
    timings = ("wall_time_s", "solve_time_median_ms", "step_median_ms", "traceback")
    keys = [k for k in rows[0] if k not in timings]

    def same(a: object, b: object) -> bool:
        return a == b or (isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b))

    assert [k for k in keys if not same(rows[0][k], rows[1][k])] == []
    assert rows[0]["sumo_seed"] != rows[2]["sumo_seed"]


@pytest.mark.slow
def test_workers_give_the_same_rows_and_a_sumo_failure_is_a_row(tmp_path) -> None:
    scenes = [_straight_scene([(0.0, 8.0), (40.0, 6.0)], "road-a"), _straight_scene([(0.0, 8.0)], "no-map", False),
              _straight_scene([(0.0, 9.0), (50.0, 5.0)], "road-b")]
    path = tmp_path / "scenes.tfrecord"
    write_scenarios(path, scenes)
    config = RunConfig(protocols=("closed",), seeds=(0, 1), closed_loop=ClosedLoopConfig(max_steps=20),
                       open_loop=OpenLoopConfig(plan_steps=20))
    alone = run([str(path)], tmp_path / "one", config, progress=False, workers=1).set_index("scenario_id")
    pooled = run([str(path)], tmp_path / "two", config, progress=False, workers=2).set_index("scenario_id")
    assert (alone.loc["no-map", "status"] == "failed").all()
    assert alone.loc["no-map", "error"].str.contains("network").all()
    assert (alone.drop("no-map")["status"] == "ok").all()
    timings = ("wall_time_s", "solve_time_median_ms", "step_median_ms", "traceback")
    columns = [c for c in alone.columns if c not in timings]
    assert alone[columns].sort_values(["method", "seed"]).equals(pooled[columns].sort_values(["method", "seed"]))
    assert (tmp_path / "one" / "sumo" / "road-a__noap__closed_loop__s0" / "replay.sumocfg").is_file()
    assert (tmp_path / "one" / "sumo" / "road-a__noap__closed_loop__s0" / "fcd.xml").is_file()


def test_paired_open_and_closed_rows_share_scene_seed_ego_and_hidden_agents(junction_scene) -> None:
    config = RunConfig(protocols=("open", "closed"), seeds=(3,),
                       hidden=run_hidden(generator="rule", num_agents=2))
    open_row, _ = run_episode(junction_scene, "noap", 3, config, protocol="open")
    closed_row, _ = run_episode(junction_scene, "noap", 3, config, protocol="closed")
    assert open_row["status"] == closed_row["status"] == "ok", (open_row["error"], closed_row["error"])
    for key in ("scenario_id", "seed", "ego_id", "scenario_hash", "config_hash", "hidden_generator"):
        assert open_row[key] == closed_row[key]
    ids = [sorted(h["id"] for h in json.loads(r["hidden_agents_json"])) for r in (open_row, closed_row)]
    assert ids[0] == ids[1] and len(ids[0]) >= 2
    other_seed, _ = run_episode(junction_scene, "noap", 4, config, protocol="open")
    assert other_seed["hidden_first_visible_json"] != open_row["hidden_first_visible_json"] or \
        other_seed["ttc_min_s"] != open_row["ttc_min_s"]


def test_a_seed_that_drives_nothing_is_refused() -> None:
    with pytest.raises(ValueError, match="drives nothing"):
        RunConfig(protocols=("open",), seeds=(0, 1, 2))
    with pytest.raises(ValueError, match="open_loop"):
        RunConfig(protocols=("open", "closed"), seeds=(0, 1))
    RunConfig(protocols=("open", "closed"), seeds=(0, 1), hidden=run_hidden(generator="rule"))
    RunConfig(protocols=("closed",), seeds=(0, 1))  # SUMO's drivers are random
    quiet = ClosedLoopConfig(sigma=0.0, speed_dev=0.0)
    with pytest.raises(ValueError, match="closed_loop"):
        RunConfig(protocols=("closed",), seeds=(0, 1), closed_loop=quiet)
    with pytest.raises(ValueError, match="unknown generator"):
        RunConfig(hidden=run_hidden(generator="nope"))
    assert dataclasses.replace(RunConfig(), seeds=(5,)).seeds == (5,)


def _rejected_scene() -> Scenario:
    """The straight road cut in two lanes whose successor link spans a 3 m gap: SUMO cannot keep that link
    (links_preserved_frac 0 < 0.95), so the converter builds the network and rejects it."""
    scene = _straight_scene([(0.0, 10.0), (40.0, 8.0)], scenario_id="gapped-link")
    near = np.column_stack([np.arange(-20.0, 100.5, 0.5), np.zeros(241), np.zeros(241)])
    far = np.column_stack([np.arange(103.0, 200.5, 0.5), np.zeros(195), np.zeros(195)])
    road = RoadMap(lanes=(Lane(1, near, speed_limit_mph=25.0, exit_lanes=np.array([2])),
                          Lane(2, far, speed_limit_mph=25.0, entry_lanes=np.array([1]))))
    return scene.replace(road_map=road)


def test_a_rejected_network_fails_unless_accepted_and_then_its_rows_are_flagged() -> None:
    scene = _rejected_scene()
    config = RunConfig(protocols=("closed",), closed_loop=ClosedLoopConfig(max_steps=10, write_outputs=False))
    refused, _ = run_episode(scene, "noap", 0, config, protocol="closed")
    assert refused["status"] == "failed" and "rejected the network" in refused["error"]
    assert "--accept-rejected-networks" in refused["error"]
    accepting = dataclasses.replace(config, closed_loop=dataclasses.replace(config.closed_loop,
                                                                            accept_rejected_networks=True))
    assert accepting.hash != config.hash and config.hash == RunConfig(
        protocols=("closed",), closed_loop=ClosedLoopConfig(max_steps=10, write_outputs=False)).hash
    row, _ = run_episode(scene, "noap", 0, accepting, protocol="closed")
    assert row["status"] == "ok", row["error"]
    assert row["network_accepted"] is False
    fidelity = json.loads(row["network_fidelity_json"])
    assert fidelity["accepted"] is False and any("links" in reason for reason in fidelity["reasons"])


def _bike_lane_first_scene() -> Scenario:
    """A two-lane road whose lane 0 is a WOMD bike lane (bicycle-only in SUMO); the ego starts on the car
    lane nearer the road's start than its own length, where SUMO would be handed departLane 0."""
    from scenarios.model import LaneNeighbor, LaneType

    scene = _straight_scene([(-19.0, 8.0)], scenario_id="bike-lane-first")
    xy = scene.tracks.xy_m.copy()
    xy[..., 1] = 3.5
    n = 441
    bike = np.column_stack([np.arange(-20.0, 200.5, 0.5), np.zeros(n), np.zeros(n)])
    car = np.column_stack([np.arange(-20.0, 200.5, 0.5), np.full(n, 3.5), np.zeros(n)])
    road = RoadMap(lanes=(Lane(1, bike, lane_type=LaneType.BIKE_LANE, speed_limit_mph=15.0,
                               left_neighbors=(LaneNeighbor(2, 0, n - 1, 0, n - 1),)),
                          Lane(2, car, speed_limit_mph=25.0, right_neighbors=(LaneNeighbor(1, 0, n - 1, 0, n - 1),))))
    return scene.replace(tracks=dataclasses.replace(scene.tracks, xy_m=xy), road_map=road)


def test_the_ego_departs_on_a_lane_its_class_may_use() -> None:
    config = RunConfig(protocols=("closed",), closed_loop=ClosedLoopConfig(max_steps=10, write_outputs=False))
    row, _ = run_episode(_bike_lane_first_scene(), "noap", 0, config, protocol="closed")
    assert row["status"] == "ok", row["error"]  # main: "Invalid departLane definition for vehicle 'ego'"
    assert row["ego_route"] and row["progress_m"] > 5.0


@pytest.mark.slow
@pytest.mark.shared
def test_every_real_scene_the_converter_accepts_runs_closed_loop_with_noap(womd_record_path, tmp_path) -> None:
    """The three real scenes of ../shared/womd (about 30 s on two cores)."""
    import results
    from networks.convert import convert_scenario
    from scenarios.womd import iter_scenarios

    shards = sorted(womd_record_path.parent.glob("*.tfrecord"))
    accepted = {s.scenario_id for s in iter_scenarios(shards)
                if convert_scenario(s, tmp_path / "nets" / s.scenario_id).report.accepted}
    frame = run([str(p) for p in shards], tmp_path / "run", RunConfig(protocols=("closed",)), progress=False)
    rows = frame[frame["scenario_id"].isin(accepted)]
    assert len(rows) == len(accepted) == 3
    assert (rows["status"] == "ok").all(), rows.loc[rows["status"] != "ok", "error"].tolist()
    assert len(results.load(tmp_path / "run")) == 3


@pytest.mark.parametrize(("logged_speed", "low", "high"), [("log", 5.7, 6.3), ("limit", 9.0, 11.5)])
def test_a_logged_car_below_the_limit_keeps_its_logged_speed(logged_speed, low, high) -> None:
    # 6 m/s on a 25 mph (11.2 m/s) road: SUMO left to itself speeds it up to the limit
    scene = _straight_scene([(0.0, 5.0), (30.0, 6.0)])
    closed = ClosedLoopConfig(max_steps=60, write_outputs=False, sigma=0.0, speed_dev=0.0, logged_speed=logged_speed)
    log, _, _ = run_closed_loop(scene, make_planner("noap"), 0, RunConfig(protocols=("closed",), closed_loop=closed))
    speed = np.linalg.norm(log.agent_vel_mps[0, -1])
    assert low < speed < high


def test_a_straight_car_beside_a_right_turn_connector_is_routed_straight(tmp_path) -> None:
    # At the left turn's junction the outer lane's straight and right-turn connectors leave side by side:
    # the route of a car that goes straight through must go straight, not onto the right turn's exit.
    from scenarios.critical_scenes import build_critical_scene
    from sim.protocols.closed_loop import _RouteMatcher, scene_network
    from sim.sumo import SumoSimulation

    scene = build_critical_scene("critical_left_turn", 11, 0)
    net, _, _ = scene_network(scene, tmp_path / "net")
    tracks = scene.tracks
    with SumoSimulation(net) as sim:
        matcher = _RouteMatcher(sim, np.radians(60.0))
        for a in range(tracks.num_agents):
            valid = np.flatnonzero(tracks.valid[a])
            xy, yaw = tracks.xy_m[a, valid], tracks.yaw_rad[a, valid]
            if np.linalg.norm(xy[-1] - xy[0]) < 5.0:
                continue
            route = matcher.route(xy, yaw, float(tracks.length_m[a, valid[0]]))
            last_edge = sim.road_at(xy[-1], float(yaw[-1]), float(tracks.length_m[a, valid[0]]))[0]
            assert last_edge.startswith(":") or last_edge in route, (int(tracks.ids[a]), route, last_edge)


def test_a_logged_car_cruises_at_its_logged_speed_whatever_factor_sumo_draws() -> None:
    # The speed-factor spread models a population's unknown desired speeds; a logged car's is known, so its
    # cruise does not move with the seed under "log", while under "limit" the drawn factor still spreads it.
    scene = _straight_scene([(0.0, 5.0), (30.0, 6.0)])

    def cruise(logged_speed: str, seed: int) -> float:
        closed = ClosedLoopConfig(max_steps=60, write_outputs=False, sigma=0.0, speed_dev=0.1,
                                  logged_speed=logged_speed)
        log, _, _ = run_closed_loop(scene, make_planner("noap"), seed, RunConfig(protocols=("closed",),
                                                                              closed_loop=closed))
        return float(np.linalg.norm(log.agent_vel_mps[0, -1]))

    logged = [cruise("log", seed) for seed in range(4)]
    limited = [cruise("limit", seed) for seed in range(4)]
    assert max(logged) - min(logged) < 0.05 and min(logged) > 5.5
    assert max(limited) - min(limited) > 0.2


def test_the_step_split_adds_up_to_each_step_and_costs_nothing_when_off(junction_scene) -> None:
    from sim import timing

    config = RunConfig(protocols=("closed",), closed_loop=ClosedLoopConfig(max_steps=30))
    plain_log, _, _ = run_closed_loop(junction_scene, make_planner("noap"), 0, config)
    timing.enable()
    try:
        log, _, timed = run_closed_loop(junction_scene, make_planner("noap"), 0, config)
    finally:
        steps, episodes = timing.disable()
    wall = timed.row["_step_wall_s"]
    assert len(steps) == wall.size and len(episodes) == 1
    np.testing.assert_allclose([sum(step[p] for p in timing.PHASES) for step in steps], wall, rtol=1e-9, atol=1e-12)
    for phase in ("sumo_step", "libsumo", "perception", "obstacles", "qp_setup", "qp_solve", "glue"):
        assert all(step[phase] > 0 for step in steps), phase  # every step does each of these
    assert all(0 < sum(step["cpu:" + p] for p in timing.PHASES) <= 1.05 * sum(step[p] for p in timing.PHASES) + 1e-4
               for step in steps)  # a step's CPU time is at most its wall time (with the clocks' resolution)
    assert episodes[0]["loop"] == pytest.approx(wall.sum(), rel=0.2)  # the loop is its steps, plus its last read
    assert episodes[0]["log"] > 0 and episodes[0]["traffic"] > 0
    assert timing.disable() == ([], [])  # off: nothing recorded
    np.testing.assert_array_equal(log.ego_xy_m, plain_log.ego_xy_m)  # the timers change no number
    np.testing.assert_array_equal(log.agent_xy_m, plain_log.agent_xy_m)
