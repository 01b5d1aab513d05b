"""The one episode loop (``sim.protocols.episode.run_episode``) that both protocols run: its order of calls, its end
conditions and its record, on a tiny hand-built scene with the real NOAP planner."""

from __future__ import annotations

import numpy as np

from scenarios.visibility import FovConfig
from sim.config import OpenLoopConfig
from sim.planning.methods import make_planner
from sim.planning.perception import EgoTask
from sim.protocols.episode import END_GOAL, END_ROUTE, END_TIME, run_episode, setup_ego
from sim.protocols.open_loop import LogReplayWorld, run_open_loop
from tests.sim.test_open_loop import _scene, _track


class _Watched(LogReplayWorld):
    """The log replay, recording the loop's calls; it can end the episode at a step or lose its ego."""

    def __init__(self, *args, end_at: int | None = None, gone_at: int | None = None) -> None:
        super().__init__(*args)
        self.calls: list[tuple[str, int]] = []
        self.end_at, self.gone_at = end_at, gone_at

    def observe(self, i):  # type: ignore[no-untyped-def]
        self.calls.append(("observe", i))
        return None if i == self.gone_at else super().observe(i)

    def end_reason(self, i, observation):  # type: ignore[no-untyped-def]
        return END_GOAL if i == self.end_at else None

    def act(self, i, plan, observation):  # type: ignore[no-untyped-def]
        self.calls.append(("act", i))
        super().act(i, plan, observation)

    def advance(self, i):  # type: ignore[no-untyped-def]
        self.calls.append(("advance", i))


def _world(**kwargs) -> tuple[_Watched, EgoTask]:  # type: ignore[no-untyped-def]
    scene = _scene([_track(0.0, 0.0, 8.0, 0.0), _track(30.0, 3.5, -8.0, 0.0)])
    ego = setup_ego(scene, OpenLoopConfig(), 0)
    world = _Watched(scene, ego, 0, 20, 0, FovConfig(), **kwargs)
    task = EgoTask(scenario_id=scene.scenario_id, path=ego.path, desired_speed_mps=ego.desired_speed_mps,
                   goal_s_m=ego.path.length_m, road_map=scene.road_map)
    return world, task


def test_the_loop_observes_every_step_and_acts_on_all_but_the_last() -> None:
    world, task = _world()
    record = run_episode(world, make_planner("noap"), task, FovConfig())
    assert record.end_reason == END_TIME and record.steps == world.num_steps == 21
    expected = [call for i in range(20) for call in (("observe", i), ("act", i), ("advance", i))] + [("observe", 20)]
    assert world.calls == expected
    assert record.planner_ok[:-1].all() and np.isnan(record.solve_time_s[-1]) and np.all(record.solve_time_s[:-1] > 0)
    assert np.all(np.diff(record.ego_s_m) >= 0) and record.ego_s_m[0] == 0.0
    assert world.visible[:, 0].any()  # the oncoming car is in sight: the world heard what the sensor saw


def test_an_end_condition_stops_the_loop_before_it_plans_and_a_lost_ego_one_step_earlier() -> None:
    world, task = _world(end_at=7)
    record = run_episode(world, make_planner("noap"), task, FovConfig())
    assert record.end_reason == END_GOAL and record.steps == 8
    assert world.calls[-1] == ("observe", 7) and ("act", 7) not in world.calls
    world, task = _world(gone_at=5)
    record = run_episode(world, make_planner("noap"), task, FovConfig())
    assert record.end_reason == END_ROUTE and record.steps == 5
    assert np.all(record.ego_s_m[5:] == 0.0)


def test_the_open_loop_is_the_log_replay_world_in_the_one_loop() -> None:
    scene = _scene([_track(0.0, 0.0, 8.0, 0.0), _track(30.0, 3.5, -8.0, 0.0)])
    log, _ = run_open_loop(scene, make_planner("noap"), ego_index=0, config=OpenLoopConfig(plan_steps=20))
    world, task = _world()
    record = run_episode(world, make_planner("noap"), task, FovConfig())
    np.testing.assert_array_equal(log.ego_s_m, record.ego_s_m)
    np.testing.assert_array_equal(log.agent_visible, world.visible)
