"""Fairness: every registered method gets the same sensor, optimizer, weights, distance and replanning.

DESIGN.md section 4 / issue 13 item 3: the methods differ only in what they add to the shared speed
optimizer's problem. This runs every registered method under every registered protocol on a tiny
junction and inspects what each hands the optimizer, field by field, against NOAP's.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from scenarios.model import Scenario
from scenarios.visibility import FovConfig
from sim.config import OpenLoopConfig, RunConfig, run_hidden
from sim.planning.methods import PLANNERS, Planner, PlannerInput, make_planner, path_occupancy_s
from sim.planning.optimizer import OptimizerConfig, SpeedProblem
from sim.protocols import PROTOCOLS, get_protocol
from sim.protocols.episode import setup_ego
from tests.sim.test_open_loop import _track
from tests.sim.test_wc_phantom import BUILDING, _junction

# What a method may add to NOAP's problem (DESIGN.md section 4). A method not listed may add only a
# risk term, and only if it names a risk model.
ALLOWED_CHANGES = {
    "noap": set(),
    "srq-p": {"speed_limit_mps"},  # the dynamic speed limit (hard bound)
    "wc-phantom": {"speed_limit_mps", "stop_s_m"},  # phantom speed limit and stop line
    "opbp": {"obstacle_s_m"},  # predicted occluded agents join the collision term, after the visible rows
    "oracle-opbp": {"obstacle_s_m"},  # OPBP's term on the hidden agents' logged futures
    "full-obs": set(),  # NOAP's problem from what it perceives: every agent (test_full_obs_differs_only_in_...)
}
RISK_FIELDS = {"risk_s_m", "risk_values"}
STEPS = 12


def _methods(protocol: str | None = None) -> list[str]:
    """The registered methods of the package (tests may register their own, which need not be fair), those
    that run under ``protocol`` where one is named."""
    return [name for name, cls in PLANNERS.items() if cls.__module__.startswith("sim.planning.methods.")
            and (protocol is None or cls.protocols is None or protocol in cls.protocols)]


def _scene(crosser: bool = False) -> Scenario:
    """The hidden-crossing junction with a visible car ahead of the ego, so the collision term is used; with
    ``crosser``, also a car driving north on the crossing lane behind the building (hidden at first)."""
    scene = _junction((BUILDING,))
    added = [_track(25.0, 0.0, 5.0, 0.0), *([_track(40.0, -40.0, 0.0, 6.0)] if crosser else [])]
    tracks = scene.tracks
    stack = {name: np.concatenate([getattr(tracks, name), np.stack([a[key] for a in added])])
             for name, key in (("xy_m", "xy"), ("yaw_rad", "yaw"), ("vel_mps", "vel"))}
    more = {name: np.concatenate([getattr(tracks, name), np.repeat(getattr(tracks, name)[:1], len(added), axis=0)])
            for name in ("z_m", "length_m", "width_m", "height_m", "valid", "object_type")}
    tracks = dataclasses.replace(tracks, ids=np.arange(tracks.num_agents + len(added)), **stack, **more)
    return dataclasses.replace(scene, tracks=tracks)


class Inspected:
    """A planner whose optimizer calls and inputs are recorded (its public solve, wrapped)."""

    def __init__(self, planner: Planner) -> None:
        self.planner = planner
        self.problems: list[SpeedProblem] = []
        self.inputs: list[PlannerInput] = []
        solve, plan = planner.optimizer.solve, planner.plan

        def recording_solve(problem: SpeedProblem):  # type: ignore[no-untyped-def]
            self.problems.append(problem)
            return solve(problem)

        def recording_plan(planner_input: PlannerInput):  # type: ignore[no-untyped-def]
            self.inputs.append(planner_input)
            return plan(planner_input)

        planner.optimizer.solve = recording_solve  # type: ignore[method-assign]
        planner.plan = recording_plan  # type: ignore[method-assign]


def _config(protocol: str) -> RunConfig:
    # Not the default sensor (so a method using its own would show), but one the shipped learned models
    # were trained for: their ray count and range are fixed by their checkpoints.
    fov = FovConfig(min_occluder_height_m=0.5)
    return RunConfig(protocols=(protocol,), methods=tuple(_methods(protocol)), fov=fov,
                     open_loop=OpenLoopConfig(plan_steps=STEPS))


@pytest.mark.parametrize("protocol", sorted(PROTOCOLS) or ["open_loop"])
def test_every_method_runs_in_every_protocol_with_the_shared_sensor_and_optimizer(protocol: str) -> None:
    config = _config(get_protocol(protocol).name)
    scene = _scene()
    for method in _methods(config.protocols[0]):
        inspected = Inspected(make_planner(method, config.optimizer, config.method_config(method)))
        log, *_ = get_protocol(protocol).run(scene, inspected.planner, 0, config)
        assert log.planner_ok[:-1].all(), method
        assert len(inspected.inputs) == log.t_s.shape[0] - 1 >= STEPS - 1, method  # one plan per 0.1 s step
        np.testing.assert_allclose(np.diff(log.t_s), 0.1, err_msg=method)
        assert inspected.planner.optimizer.config == config.optimizer == OptimizerConfig(), method
        assert inspected.planner.optimizer.config.dt_s == 0.1
        assert all(i.fov.config == config.fov for i in inspected.inputs), method  # the run's sensor, unchanged
        assert len(inspected.problems) >= len(inspected.inputs), method


def test_every_method_hands_the_optimizer_noaps_problem_plus_only_its_own_term() -> None:
    """The same planning instant to every method: its problem differs from NOAP's only where allowed."""
    config = _config("open_loop")
    scene = _scene()
    reference = Inspected(make_planner("noap", config.optimizer))
    get_protocol("open_loop").run(scene, reference.planner, 0, config)
    for step in (0, STEPS // 2):
        planner_input = reference.inputs[step]
        assert planner_input.visible.num_agents >= 1  # the lead car is seen: the collision term is in use
        noap_problem = reference.problems[[p.s0_m for p in reference.problems].index(planner_input.s_m)]
        # The distance definition: NOAP's obstacles are the shared path-occupancy of the visible agents.
        expected = path_occupancy_s(planner_input.path, planner_input.predicted, planner_input.s_m,
                                    planner_input.ego_length_m, planner_input.ego_width_m)
        np.testing.assert_array_equal(noap_problem.obstacle_s_m, expected)
        for method in _methods():
            inspected = Inspected(make_planner(method, config.optimizer, config.method_config(method)))
            if inspected.planner.privileged:  # an oracle: bound as the open loop does
                inspected.planner.bind_episode(scene, setup_ego(scene, config.open_loop).ego_index, 0,
                                                          config.fov)
            inspected.planner.plan(inspected.planner.estimate_risk(planner_input))
            problem = inspected.problems[0]
            allowed = ALLOWED_CHANGES.get(method, RISK_FIELDS if inspected.planner.risk_model_name != "none"
                                          else set())
            for f in dataclasses.fields(SpeedProblem):
                if f.name.startswith("_") or f.name in allowed:
                    continue
                a, b = getattr(problem, f.name), getattr(noap_problem, f.name)
                if a is None or b is None:
                    assert a is b, (method, f.name)
                else:
                    np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=f"{method}: {f.name}")
            if "obstacle_s_m" in allowed and problem.obstacle_s_m is not None:
                visible = noap_problem.obstacle_s_m.shape[0]
                np.testing.assert_array_equal(problem.obstacle_s_m[:visible], noap_problem.obstacle_s_m,
                                              err_msg=f"{method}: the visible agents' rows")
            if "speed_limit_mps" in allowed:  # a limit may only tighten NOAP's
                assert np.all(np.asarray(problem.speed_limit_mps) <= noap_problem.speed_limit_mps + 1e-12), method


@pytest.mark.parametrize("protocol", sorted(PROTOCOLS) or ["open_loop"])
def test_full_obs_differs_from_noap_only_in_what_it_perceives(protocol: str) -> None:
    """The bound perceives every agent (the hidden crosser too) through the same sensor; NOAP only the seen ones.

    Given the same ``PlannerInput`` it hands the optimizer NOAP's problem (the test above); here, under each
    protocol, its inputs hold every agent of the world, a superset of what the sensor saw. The scene has a car
    crossing behind the building; the closed loop may not place it on this tiny map, so a rule-generated
    hidden agent is inserted there as well: some agent exists while the sensor does not see it.
    """
    config = _config(get_protocol(protocol).name)
    if config.protocols[0] != "open_loop":
        config = dataclasses.replace(config, hidden=run_hidden(generator="rule"))
    scene = _scene(crosser=True)
    perceived = {}
    for method in ("noap", "full-obs"):
        inspected = Inspected(make_planner(method, config.optimizer))
        log, *_ = get_protocol(protocol).run(scene, inspected.planner, 0, config)
        perceived[method] = inspected.inputs
        sensed = [set(log.agent_ids[log.agent_visible[:, i]].tolist()) for i in range(len(inspected.inputs))]
        existing = [set(log.agent_ids[log.agent_valid[:, i]].tolist()) for i in range(len(inspected.inputs))]
        got = [set(i.visible.ids.tolist()) for i in inspected.inputs]
        assert got == (existing if method == "full-obs" else sensed), method
        assert all(i.fov.config == config.fov for i in inspected.inputs), method
        assert any(e - v for e, v in zip(existing, sensed, strict=True)), "some agent must exist while unseen"
    pairs = zip(perceived["noap"], perceived["full-obs"], strict=False)
    assert any(set(a.visible.ids.tolist()) < set(b.visible.ids.tolist()) for a, b in pairs)
