"""The privileged oracle risk models: they give the learned models' training labels, and only in the open loop."""

from __future__ import annotations

import numpy as np
import pytest

from risk.dataset import DatasetConfig, scene_samples
from risk.features import FeatureConfig
from risk.models import RiskQuery, make_risk_model
from scenarios.visibility import FovConfig, agent_boxes, visibility_from_pose
from tests.scenarios.crossroads import crossroads_scenario

FEATURES = FeatureConfig(future_steps=(5, 20, 40))


def _logged_query(scene, step: int, path_xy, path_s, s_now: float) -> RiskQuery:
    tracks = scene.tracks
    xy, yaw = tracks.xy_m[0, step], float(tracks.yaw_rad[0, step])
    seen = visibility_from_pose(xy, yaw, agent_boxes(scene, step)[1:], tracks.valid[1:, step],
                                scene.road_map.occluders, FovConfig())
    return RiskQuery(scenario_id=scene.scenario_id, t_s=float(scene.timestamps_s[step]), path_xy_m=path_xy,
                     path_s_m=path_s, s_now_m=s_now, speed_mps=float(tracks.speed_mps[0, step]), ego_xy_m=xy,
                     ego_yaw_rad=yaw, horizon_t_s=0.1 * np.arange(1, 41), fov_angles_rad=seen.angles_rad,
                     fov_distance_m=seen.ray_distance_m, road_map=scene.road_map, fov_config=FovConfig())


def test_raw_oracle_gives_the_raw_datasets_labels_at_the_logged_pose():
    from risk.dataset import ego_path
    from risk.oracle import OracleRawRisk
    from scenarios.geometry import project_near_s

    scene = crossroads_scenario()
    config = DatasetConfig(kind="raw", features=FEATURES, step_stride=10, val_fraction=0.0)
    samples = scene_samples(scene, config, np.random.default_rng(0), ego_index=0)
    oracle = OracleRawRisk(features=FEATURES)
    oracle.bind_episode(scene, 0, seed=0)
    path_xy, path_s = ego_path(scene, 0, config.path_extension_m)
    s_now, checked = 0.0, 0
    for step in range(int(samples["step"].max()) + 1):
        s_now = project_near_s(path_xy, path_s, scene.tracks.xy_m[0, step], s_now)
        row = np.flatnonzero(samples["step"] == step)
        if row.size == 0:
            continue
        risk, _ = oracle.anchor_risk(_logged_query(scene, step, path_xy, path_s, s_now))  # (F, N)
        mask = samples["label_mask"][row[0]]  # (N, F)
        np.testing.assert_allclose(risk.T[mask], samples["labels"][row[0]][mask], atol=1e-5)
        checked += int(mask.sum())
    assert checked > 0 and samples["labels"].max() > 0.05  # the scene has risk to compare


def test_unbound_oracle_refuses_to_predict():
    oracle = make_risk_model("oracle-augmented")
    scene = crossroads_scenario()
    from risk.dataset import ego_path

    path_xy, path_s = ego_path(scene, 0, 30.0)
    with pytest.raises(ValueError, match="not bound to scenario"):
        oracle.predict(_logged_query(scene, 0, path_xy, path_s, 0.0))


def test_oracle_methods_run_in_the_open_loop_and_are_refused_in_the_closed_loop():
    from sim.planning.methods import make_planner
    from sim.protocols import PROTOCOLS
    from tests.risk.test_predictor import short_run_config

    config = short_run_config()
    scene = crossroads_scenario()
    planner = make_planner("oracle-raw", config.optimizer)
    log, *_ = PROTOCOLS["open_loop"].run(scene, planner, 0, config)
    assert log.planner_ok[:-1].all()
    with pytest.raises(ValueError, match="open loop only"):
        PROTOCOLS["closed_loop"].run(scene, make_planner("oracle-raw", config.optimizer), 0, config)


def test_run_config_refuses_an_oracle_under_the_closed_loop():
    from sim.config import RunConfig

    with pytest.raises(ValueError, match="oracle-augmented under closed_loop"):
        RunConfig(protocols=("open", "closed"), methods=("noap", "oracle-augmented"))
    assert RunConfig(protocols=("open",), methods=("oracle-augmented",)).methods == ("oracle-augmented",)
