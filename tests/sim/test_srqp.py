"""SRQ-P (reachable mass -> speed limit) on tiny hand-built junctions, in the runner, and on the WOMD record."""

from __future__ import annotations

import math

import numpy as np
import pytest

from risk.srq import SrqConfig
from scenarios.model import Occluder, Scenario
from sim.config import OpenLoopConfig, RunConfig
from sim.engine.runner import run_episode
from sim.planning.methods import PLANNERS, make_planner
from sim.planning.methods.srqp import SrqpPlanner, SrqpState
from sim.protocols.open_loop import run_open_loop
from tests.sim.test_open_loop import _track
from tests.sim.test_wc_phantom import _junction


class Recording(SrqpPlanner):
    """SRQ-P that keeps every decision's state."""

    def __init__(self, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        super().__init__(*args, **kwargs)
        self.states: list[SrqpState] = []

    def assess(self, planner_input):  # type: ignore[no-untyped-def]
        state = super().assess(planner_input)
        self.states.append(state)
        return state


def _building(top_y_m: float) -> Occluder:
    """A building on the ego's right before the crossing at x = 40, its north face at ``top_y_m``."""
    return Occluder(9, np.array([[20.0, -40.0], [36.0, -40.0], [36.0, top_y_m], [20.0, top_y_m]]))


def _drive(scene: Scenario, steps: int = 80) -> tuple[Recording, np.ndarray, np.ndarray]:
    planner = Recording()
    log, _ = run_open_loop(scene, planner, ego_index=0, config=OpenLoopConfig(plan_steps=steps))
    assert log.planner_ok[:-1].all()
    return planner, np.linalg.norm(log.ego_vel_mps, axis=1), log.ego_s_m


def test_registered_with_its_config() -> None:
    assert PLANNERS["srq-p"] is SrqpPlanner
    planner = make_planner("SRQ-P", config=SrqConfig(horizon_s=3.0))
    assert isinstance(planner, SrqpPlanner) and planner.config.horizon_s == 3.0
    with pytest.raises(ValueError, match="SrqConfig"):
        make_planner("srq-p", config=OpenLoopConfig())


def test_speed_limit_falls_as_the_occlusion_boundary_nears_the_conflict_point() -> None:
    risks, limits, boundaries = [], [], []
    for top in (-22.0, -16.0, -12.0, -8.0, -4.0):  # the building's face, ever nearer the ego's path
        planner, _, _ = _drive(_junction((_building(top),)), steps=1)
        state = planner.states[0]
        (interval,) = state.intervals[2]  # one unseen interval on the crossing lane, ending at the boundary
        risks.append(state.risk)
        limits.append(state.speed_limit_mps)
        boundaries.append(interval[1])
    assert np.all(np.diff(boundaries) > 0)  # the boundary moves towards the conflict point (u = 0) ...
    assert np.all(np.diff(risks) > 0)  # ... the reachable mass grows ...
    assert np.all(np.diff(limits) < 0)  # ... and the limit falls
    assert limits[0] < 6.0 and limits[-1] == 1.0


def test_phantoms_vanish_when_the_view_clears() -> None:
    # No occluder: the crossing lane's far upstream end is beyond the 50 m range at first (unseen, so
    # phantoms); driving on brings all of it into view and the phantoms, the risk and the limit go.
    planner, srqp, _ = _drive(_junction(()))
    risks = np.array([s.risk for s in planner.states])
    assert risks[0] > 0.2 and math.isfinite(planner.states[0].speed_limit_mps)
    cleared = int(np.argmax(risks == 0.0))
    assert cleared > 0 and np.all(risks[cleared:] == 0.0)
    assert all(not s.intervals and s.speed_limit_mps == math.inf for s in planner.states[cleared:])
    # Starting where all of it is in view, SRQ-P plans exactly as NOAP.
    scene = _junction(())
    near = _drive(_scene_from(scene, x0_m=25.0))[1]
    noap, _ = _noap(_scene_from(scene, x0_m=25.0))
    np.testing.assert_allclose(near, noap, atol=1e-9)
    assert srqp[0] == noap[0]


def _scene_from(scene: Scenario, x0_m: float) -> Scenario:
    import dataclasses

    track = _track(x0_m, 0.0, 8.0, 0.0)
    tracks = dataclasses.replace(scene.tracks, xy_m=track["xy"][None], yaw_rad=track["yaw"][None],
                                 vel_mps=track["vel"][None])
    return dataclasses.replace(scene, tracks=tracks)


def _noap(scene: Scenario) -> tuple[np.ndarray, np.ndarray]:
    log, _ = run_open_loop(scene, make_planner("noap"), ego_index=0)
    return np.linalg.norm(log.ego_vel_mps, axis=1), log.ego_s_m


def test_hidden_crossing_lane_holds_the_ego_to_the_limit_with_comfortable_braking() -> None:
    planner, srqp, _ = _drive(_junction((_building(-4.0),)))
    noap, _ = _noap(_junction((_building(-4.0),)))
    limits = np.array([s.speed_limit_mps for s in planner.states])
    assert np.all(limits == 1.0)  # risk above the high threshold throughout
    assert np.all(srqp <= noap + 1e-6) and srqp[-1] <= 1.0 + 1e-6
    # The bound ramps down from the current speed at a_comfort (3 m/s^2): never a harder stop than that.
    assert np.all(np.diff(srqp) >= -3.0 * 0.1 - 5e-3)  # within the solver tolerance


def test_run_config_records_the_config_and_the_runner_uses_it() -> None:
    config = RunConfig(methods=("noap", "srq-p"))
    recorded = config.to_dict()["method_configs"]
    assert set(recorded) == {"srq-p"}
    assert recorded["srq-p"]["phantom_max_speed_mps"] == 10.0 and recorded["srq-p"]["risk_high"] == 50.0
    assert "method_configs" not in RunConfig(methods=("noap",)).to_dict()  # old configs hash as before
    custom = RunConfig(methods=("srq-p",), method_configs={"srq-p": {"speed_min_mps": 2.0}},
                       open_loop=OpenLoopConfig(plan_steps=40))
    assert custom.method_config("srq-p") == SrqConfig(speed_min_mps=2.0) and custom.hash != RunConfig(
        methods=("srq-p",), open_loop=OpenLoopConfig(plan_steps=40)).hash
    with pytest.raises(ValueError, match="unknown key"):
        RunConfig(methods=("srq-p",), method_configs={"srq-p": {"no_such_field": 1.0}})
    with pytest.raises(ValueError, match="has no config"):
        RunConfig(methods=("noap",), method_configs={"noap": {}})
    row, _ = run_episode(_junction((_building(-4.0),)), "srq-p", 0, custom)
    assert row["status"] == "ok", row["traceback"]
    assert row["max_decel_mps2"] <= 3.0 + 0.05


def test_runs_on_the_womd_record(womd_scenario: Scenario) -> None:
    config = RunConfig(methods=("srq-p",), open_loop=OpenLoopConfig(plan_steps=40))
    row, steps = run_episode(womd_scenario, "srq-p", 0, config)
    assert row["status"] == "ok", row["traceback"]
    assert steps is not None and row["num_steps"] == 41
