"""A method added from outside ``sim.planning.methods`` registers and runs through the runner and the CLI, in every
protocol, without touching any other file; the fair-input contract every method gets."""

from __future__ import annotations

import numpy as np
import pytest

import results
from scenarios.womd import write_scenarios
from sim.cli import main
from sim.config import OpenLoopConfig, RunConfig
from sim.engine.runner import run
from sim.planning.methods import PLANNERS, PlannerInput, make_planner, register_planner
from sim.planning.methods.base import Planner
from sim.protocols import PROTOCOLS, get_protocol, known_protocols
from tests.sim.test_open_loop import _scene, _track

SEEN: list[PlannerInput] = []


@register_planner("test-crawl")
class CrawlPlanner(Planner):
    """A toy method: creeps at 2 m/s whatever it sees."""

    def _plan(self, planner_input: PlannerInput):
        SEEN.append(planner_input)
        return self.optimizer.solve(self.base_problem(planner_input, desired_speed_mps=2.0))


def _shard(tmp_path):
    scenes = [_scene([_track(0.0, 0.0, 8.0, 0.0), _track(30.0, 3.0, 0.0, 0.0)], scenario_id="toy-0"),
              _scene([_track(0.0, 0.0, 6.0, 0.0)], scenario_id="toy-1")]
    path = tmp_path / "toy.tfrecord"
    write_scenarios(path, scenes)
    return path


def test_a_toy_method_runs_through_the_runner_in_every_protocol(tmp_path) -> None:
    SEEN.clear()
    config = RunConfig(protocols=tuple(PROTOCOLS) or ("open",), methods=("noap", "test-crawl"),
                       open_loop=OpenLoopConfig(plan_steps=20))
    frame = run([str(_shard(tmp_path))], tmp_path / "run", config, progress=False)
    assert (frame["status"] == "ok").all(), frame["error"].tolist()
    assert len(frame) == 2 * 2 * len(config.protocols)
    progress = frame.set_index(["protocol", "scenario_id", "method"])["progress_m"]
    for protocol in config.protocols:  # it really drove the ego, in every protocol
        assert progress[protocol, "toy-1", "test-crawl"] < progress[protocol, "toy-1", "noap"], protocol
    # What the method was handed: current states of what it sees, the FOV, the map, once.
    first = SEEN[0]
    assert first.fov.config == config.fov and first.fov.angles_rad.shape == (config.fov.num_rays,)
    assert first.fov.polygon_m.shape[1] == 2 and first.risk is None
    with_agent = next(p for p in SEEN if p.scenario_id == "toy-0")
    assert with_agent.visible.num_agents == 1
    np.testing.assert_allclose(with_agent.visible.xy_m[0], [30.0, 3.0])
    ego_map = with_agent.ego_frame_map
    assert ego_map.lanes_xy_m[0].shape[1] == 2
    assert len(ego_map.road_edges_xy_m) == len(with_agent.road_map.road_edges)
    assert len(ego_map.occluders_xy_m) == len(with_agent.road_map.occluders)


def test_a_toy_method_runs_through_the_cli(tmp_path, capsys) -> None:
    out = tmp_path / "cli"
    assert main(["run", "--scenes", str(_shard(tmp_path)), "--method", "test-crawl", "--out", str(out),
                 "--workers", "1", "--quiet"]) == 0
    assert "test-crawl" in capsys.readouterr().out
    assert set(results.load(out)["method"]) == {"test-crawl"}
    assert main(["list", "methods"]) == 0
    assert "test-crawl" in capsys.readouterr().out


def test_protocols_by_name_and_unknown_ones_are_refused_with_the_known_list() -> None:
    assert get_protocol("open").name == get_protocol("open_loop").name == "open_loop"
    assert RunConfig(protocols=("open",)).protocols == ("open_loop",)
    with pytest.raises(ValueError, match=r"known: .*open_loop"):
        RunConfig(protocols=("teleport",))
    assert "open" in known_protocols()


def test_methods_register_once_and_unknown_names_list_the_known() -> None:
    assert {"noap", "wc-phantom"} <= set(PLANNERS)
    with pytest.raises(ValueError, match="registered twice"):
        register_planner("noap")(CrawlPlanner)
    with pytest.raises(KeyError, match=r"known: .*noap"):
        make_planner("nope")


def test_the_ego_frame_map_puts_what_lies_ahead_on_plus_x() -> None:
    import math

    from scenarios.model import Lane, Occluder, RoadEdge, RoadMap
    from sim.planning.methods import EgoFrameMap

    road_map = RoadMap(lanes=(Lane(1, np.array([[0.0, 10.0, 0.0], [0.0, 20.0, 0.0]])),),
                       road_edges=(RoadEdge(2, np.array([[3.0, 10.0, 0.0], [3.0, 20.0, 0.0]])),),
                       occluders=(Occluder(3, np.array([[-1.0, 5.0], [1.0, 5.0], [1.0, 7.0], [-1.0, 7.0]])),))
    ego_map = EgoFrameMap.from_map(road_map, np.zeros(2), math.pi / 2)  # the ego looks north
    np.testing.assert_allclose(ego_map.lanes_xy_m[0], [[10.0, 0.0], [20.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(ego_map.road_edges_xy_m[0], [[10.0, -3.0], [20.0, -3.0]], atol=1e-12)
    assert ego_map.occluders_xy_m[0][:, 0].min() == pytest.approx(5.0)
    assert ego_map.lane_ids.tolist() == [1]
