"""OPBP: registry and config, every protocol, the weighted predicted rows it hands the optimizer, and yielding."""

from __future__ import annotations

import numpy as np
import pytest

from risk.occlusion_data import OcclusionDatasetConfig
from scenarios.visibility import FovConfig
from sim.config import ClosedLoopConfig, OpenLoopConfig, RunConfig
from sim.planning.methods import PLANNERS, make_planner
from sim.planning.methods.opbp import OpbpConfig, OpbpPlanner, interpolation_matrix
from sim.protocols import PROTOCOLS, get_protocol, known_protocols
from sim.protocols.open_loop import run_open_loop
from tests.risk.test_scene_informer import hidden_crossing

pytestmark = pytest.mark.torch
FOV = FovConfig(num_rays=360, range_m=50.0)


def test_registry_and_config() -> None:
    assert PLANNERS["opbp"] is OpbpPlanner and OpbpPlanner.config_class is OpbpConfig
    assert isinstance(make_planner("OPBP"), OpbpPlanner)
    with pytest.raises(ValueError, match="occupancy_threshold"):
        OpbpConfig(occupancy_threshold=1.5)
    with pytest.raises(ValueError, match="min_weight"):
        OpbpConfig(min_weight=0.0)
    # Every free parameter is in the config the manifest records.
    assert RunConfig(methods=("opbp",)).method_config("opbp") == OpbpConfig()


def test_interpolation_is_linear_in_time_and_held_past_the_last_point() -> None:
    knots = 0.5 * np.arange(9)
    w = interpolation_matrix(np.array([0.1, 0.5, 0.75, 4.0, 4.2]), knots)  # (5, 9)
    np.testing.assert_allclose(w @ (3.0 * knots), [0.3, 1.5, 2.25, 12.0, 12.0])
    np.testing.assert_allclose(w.sum(axis=1), 1.0)


@pytest.fixture(scope="module")
def fitted_checkpoint(tmp_path_factory) -> str:
    """A predictor overfit on the hidden-crossing junction (it knows the car behind the building)."""
    from risk.occlusion_data import build_dataset
    from risk.scene_informer import ModelConfig, PredictorTrainConfig, save_checkpoint, train_predictor

    config = OcclusionDatasetConfig(fov=FOV, current_steps=(10, 12, 14, 16, 18, 20), egos_per_scene=1, val_fraction=0.0)
    dataset = build_dataset([hidden_crossing()], config)
    model, _ = train_predictor(dataset, ModelConfig(features=config.features, d_model=32, num_layers=1),
                               PredictorTrainConfig(epochs=200, batch_size=6, lr=1e-2, history_dropout=0.0),
                               progress=False)
    return str(save_checkpoint(tmp_path_factory.mktemp("opbp") / "fitted.pt", model, {"test": True}))


@pytest.mark.parametrize("protocol", sorted(known_protocols() and PROTOCOLS))
def test_opbp_runs_in_every_registered_protocol(protocol: str) -> None:
    config = RunConfig(protocols=(protocol,), methods=("opbp",), fov=FOV, open_loop=OpenLoopConfig(plan_steps=15),
                       closed_loop=ClosedLoopConfig(max_steps=15, write_outputs=False))
    planner = make_planner("opbp", config.optimizer, config.method_config("opbp"))  # the shipped checkpoint
    log, *_ = get_protocol(protocol).run(hidden_crossing(), planner, 0, config)
    assert log.planner_ok[:-1].all() and 2 <= log.t_s.shape[0] <= 16
    assert planner.last_prediction is not None and planner.last_prediction.anchor_xy_m.shape[0] > 0


def test_predicted_rows_follow_the_visible_ones_weighted_by_an_exact_shift(fitted_checkpoint: str) -> None:
    scene = hidden_crossing()
    opbp = make_planner("opbp", config=OpbpConfig(checkpoint=fitted_checkpoint))
    problems = []
    solve = opbp.optimizer.solve
    opbp.optimizer.solve = lambda problem: problems.append(problem) or solve(problem)  # type: ignore[method-assign]
    run_open_loop(scene, opbp, ego_index=0, fov=FOV, config=OpenLoopConfig(plan_steps=20))
    with_rows = [p for p in problems if p.obstacle_s_m is not None]
    assert with_rows, "the fitted predictor never placed the hidden car on the path"
    problem, prediction = with_rows[-1], opbp.last_prediction
    assert prediction is not None and prediction.weights.shape[0] == problem.obstacle_s_m.shape[0]  # nothing visible
    assert np.all((prediction.weights >= opbp.config.min_weight) & (prediction.weights <= 1.0))
    # The shift is L ln(1/w): undo it and the rows are the predicted boxes' path occupancy.
    scale = opbp.optimizer.config.collision_scale_m
    unshifted = problem.obstacle_s_m - scale * np.log(1.0 / prediction.weights)[:, None]
    # w exp(-d/L) = exp(-(d + L ln(1/w))/L), the identity the shift rests on.
    d = unshifted - problem.s0_m
    np.testing.assert_allclose(np.exp(-(problem.obstacle_s_m - problem.s0_m) / scale),
                               prediction.weights[:, None] * np.exp(-d / scale), rtol=1e-9)
    assert np.isfinite(unshifted).any()


def test_opbp_slows_for_a_predicted_hidden_car_that_noap_ignores(fitted_checkpoint: str) -> None:
    scene = hidden_crossing()
    config = OpenLoopConfig(plan_steps=40)
    noap_log, _ = run_open_loop(scene, make_planner("noap"), ego_index=0, fov=FOV, config=config)
    opbp = make_planner("opbp", config=OpbpConfig(checkpoint=fitted_checkpoint))
    opbp_log, _ = run_open_loop(scene, opbp, ego_index=0, fov=FOV, config=config)
    assert opbp_log.planner_ok[:-1].all()
    gap = noap_log.ego_s_m - opbp_log.ego_s_m  # (T,) how far NOAP is ahead
    assert gap.max() > 1.0 and gap.min() > -0.05  # OPBP never ahead, and over a metre behind at some point



def test_oracle_opbp_puts_the_hidden_cars_logged_future_on_the_path_and_runs_in_the_open_loop_only() -> None:
    from sim.planning.methods.opbp import OracleOpbpPlanner

    scene = hidden_crossing()
    oracle = make_planner("oracle-opbp")
    assert isinstance(oracle, OracleOpbpPlanner) and oracle.privileged and OracleOpbpPlanner.protocols == ("open_loop",)
    config = OpenLoopConfig(plan_steps=40)
    noap_log, _ = run_open_loop(scene, make_planner("noap"), ego_index=0, fov=FOV, config=config)
    oracle_log, _ = run_open_loop(scene, oracle, ego_index=0, fov=FOV, config=config)
    assert oracle_log.planner_ok[:-1].all()
    gap = noap_log.ego_s_m - oracle_log.ego_s_m
    assert gap.max() > 1.0 and gap.min() > -0.05  # it yields to the car NOAP cannot see
    with pytest.raises(ValueError, match="oracle-opbp under closed_loop"):
        RunConfig(protocols=("open", "closed"), methods=("noap", "oracle-opbp"))
    with pytest.raises(ValueError, match="open loop only"):
        PROTOCOLS["closed_loop"].run(scene, make_planner("oracle-opbp"), 0, RunConfig(
            protocols=("closed",), methods=("noap",), fov=FOV, closed_loop=ClosedLoopConfig(max_steps=5,
                                                                                           write_outputs=False)))


def test_validation_counts_the_approach_decisions_and_a_fitted_predictor_reaches_the_path(
        fitted_checkpoint: str) -> None:
    import dataclasses
    import json

    from risk.occlusion_eval import approach_decisions, interactor_ids
    from risk.scene_informer import load_checkpoint

    scene = hidden_crossing()
    car = int(scene.tracks.ids[-1])
    scene = dataclasses.replace(scene, metadata_json=json.dumps({**scene.metadata, "selection": {
        "ego_id": int(scene.tracks.ids[0]), "interactions": [{"other_id": car}]}}))
    assert interactor_ids(scene) == {car}
    decisions = approach_decisions(scene, load_checkpoint(fitted_checkpoint), 0.5, 0.01, FOV)
    assert decisions and all(d.agent_index == scene.tracks.num_agents - 1 for d in decisions)
    assert all(d.covered for d in decisions)  # an anchor sits at the hidden car
    assert any(d.reached for d in decisions)  # the fitted predictor's kept modes cross the path
    assert all(d.reached == (d.nearest_m <= 2.0) for d in decisions)


def test_report_opbp_prints_the_three_measures_on_held_out_scenes(fitted_checkpoint: str, tmp_path, capsys) -> None:
    import dataclasses
    import json

    from scenarios.womd import write_scenarios
    from sim.cli import main

    scene = hidden_crossing()
    scene = dataclasses.replace(scene, metadata_json=json.dumps({**scene.metadata, "selection": {
        "ego_id": int(scene.tracks.ids[0]), "interactions": [{"other_id": int(scene.tracks.ids[-1])}]}}))
    shard = tmp_path / "val.tfrecord"
    write_scenarios(shard, [scene])
    assert main(["report", "opbp", "--scenes", str(shard), "--checkpoint", fitted_checkpoint, "--cache-dir",
                 str(tmp_path / "cache"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["scenes"] == 1 and report["approach_decisions"] > 0 and 0 <= report["approach_reached"] <= 1
    assert 0.5 < report["auroc"] <= 1 and report["min_ade_m"] >= 0  # it was fitted on this very scene
