"""The learned risk model's compiled kernels (scenarios.kernels) give the numpy reference's numbers bit for bit.

Each case runs the public function twice, with the kernels off (the numpy code of ``risk.features`` and
``risk.learned``) and on, and compares every output array's bytes: the map chunks near the ego (cropped to
the nearest ``max_polylines``, none in range, an empty map), the anchors along paths (clipped at either end,
repeated points, two-point paths), and the anchor risks decoded into ``R(s, t)`` (static and time-indexed
fields, each filter on or off), plus the two filters against scipy's ``gaussian_filter1d`` directly, and the
shipped checkpoints' whole prediction (features, traced network, decoding) along a scene's ego path.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter1d

from risk.features import FeatureConfig, MapChunks, anchor_features, map_chunks, polyline_features
from risk.learned import LearnedConfig, _gaussian_taps, anchors_to_path_risk
from scenarios import geometry
from scenarios.synthetic import build_map
from tests.scenarios.test_kernels import assert_bitwise

pytest.importorskip("numba")


@pytest.fixture
def both_paths():
    """Call ``fn(*args)`` with the kernels off, then on: the two results (the setting restored)."""
    was = geometry.compiled_kernels() is not None

    def run(fn, *args):
        geometry.use_kernels(False)
        reference = fn(*args)
        assert geometry.use_kernels(True) is not None
        return reference, fn(*args)

    yield run
    geometry.use_kernels(was)


@pytest.mark.parametrize("family", ["t_junction", "consecutive"])
def test_polyline_features(both_paths, family: str) -> None:
    scene = build_map(family, 0, 1)
    crowded = FeatureConfig(max_polylines=12)  # fewer slots than chunks in range: the crop decides
    rng = np.random.default_rng(0)
    for config in (FeatureConfig(), crowded, FeatureConfig(map_radius_m=5.0, polyline_points=2)):
        chunks = map_chunks(scene.road_map, config)
        centre = chunks.xy_m.reshape(-1, 2).mean(axis=0)
        kept = 0
        for origin in [centre + rng.uniform(-40.0, 40.0, 2) for _ in range(8)] + [centre + 1e3, chunks.xy_m[3, 1]]:
            heading = float(rng.uniform(-math.pi, math.pi))
            reference, compiled = both_paths(polyline_features, chunks, origin, heading, config)
            assert_bitwise(reference, compiled)
            kept += int(reference[2].sum())
        assert kept > 0
    chunks = map_chunks(scene.road_map, crowded)
    centre = chunks.xy_m.reshape(-1, 2).mean(axis=0)
    assert polyline_features(chunks, centre, 0.0, crowded)[2].all()  # every slot filled at the centre
    # Ties in distance keep the chunks' order (a stable sort): two copies of every chunk.
    doubled = MapChunks(np.concatenate([chunks.xy_m, chunks.xy_m]), np.concatenate([chunks.kind, chunks.kind + 1]))
    assert_bitwise(*both_paths(polyline_features, doubled, centre, 0.3, crowded))
    # A chunk exactly at the radius is kept; one just beyond it is not.
    edge = MapChunks(np.array([np.zeros((8, 2)), np.full((8, 2), [-1e-9, 0.0])]), np.array([1, 2]))
    reference, compiled = both_paths(polyline_features, edge, np.array([60.0, 0.0]), 0.0, FeatureConfig())
    assert_bitwise(reference, compiled)
    assert reference[2].tolist()[:2] == [True, False]
    empty = MapChunks(np.zeros((0, 8, 2)), np.zeros(0, np.int64))
    assert_bitwise(*both_paths(polyline_features, empty, centre, 0.3, FeatureConfig()))


def _paths(rng: np.random.Generator) -> list[np.ndarray]:
    t = np.linspace(0.0, 1.2 * math.pi, 90)
    bend = np.column_stack([30.0 * np.cos(t), 30.0 * np.sin(t)])
    repeated = np.repeat(bend[::6], 2, axis=0)  # every point twice: zero-length segments
    return [bend, repeated, bend[:2], bend[:4], bend[:5], np.cumsum(rng.uniform(0.0, 3.0, (40, 2)), axis=0)]


def test_anchor_features(both_paths) -> None:
    rng = np.random.default_rng(1)
    for config in (FeatureConfig(), FeatureConfig(num_anchors=7, anchor_span_m=13.0)):
        for path in _paths(rng):
            s = geometry.arc_length_m(path)
            for s_now in (-3.0, 0.0, 0.37 * s[-1], s[1], s[-1] - 1.0, s[-1] + 2.0):  # before, on and past the ends
                i = int(np.clip(np.searchsorted(s, s_now), 0, len(s) - 1))
                ego = path[i] + rng.normal(0.0, 0.5, 2)
                reference, compiled = both_paths(anchor_features, path, s, s_now, float(rng.uniform(0.0, 15.0)),
                                                 ego, float(rng.uniform(-math.pi, math.pi)), config)
                assert_bitwise(reference, compiled)


@pytest.mark.parametrize("config", [LearnedConfig(), LearnedConfig(sigma_s_m=0.0), LearnedConfig(sigma_t_s=0.0),
                                    LearnedConfig(sigma_s_m=0.0, sigma_t_s=0.0),
                                    LearnedConfig(grid_step_m=0.5, sigma_s_m=3.1, sigma_t_s=0.05)])
def test_anchors_to_path_risk(both_paths, config: LearnedConfig) -> None:
    rng = np.random.default_rng(2)
    horizon = 0.1 * np.arange(1, 41)
    for features in (FeatureConfig(), FeatureConfig(future_steps=(5, 20, 40), field_kind="time")):
        for path in _paths(rng)[:3]:
            s = geometry.arc_length_m(path)
            for s_now in (0.0, 0.5 * s[-1], s[-1] - 3.0):  # the last: anchors clipped (repeats dropped)
                _, _, anchor_s = anchor_features(path, s, s_now, 8.0, path[0], 0.0, features)
                risk = rng.random((features.num_future, features.num_anchors))
                risk[:, rng.random(features.num_anchors) < 0.3] = 0.0
                reference, compiled = both_paths(anchors_to_path_risk, risk, anchor_s, features.future_t_s, s_now,
                                                 horizon, config)
                assert_bitwise(reference, compiled)


@pytest.mark.parametrize("sigma", [0.1, 1.0, 2.0, 3.7])
def test_filters_match_scipy(sigma: float) -> None:
    kernels = geometry.use_kernels(True)
    rng = np.random.default_rng(3)
    taps = _gaussian_taps(sigma)
    assert taps.shape == (int(4.0 * sigma + 0.5) + 1,)
    for shape in ((40, 61), (1, 9), (3, 1), (25, 2)):
        values = rng.random(shape) * rng.choice([0.0, 1.0, 1e-3], shape)
        for along_s, along_t in ((True, False), (False, True), (True, True)):
            expected = values
            if along_s:
                expected = gaussian_filter1d(expected, sigma, axis=1, mode="nearest")
            if along_t:
                expected = gaussian_filter1d(expected, sigma, axis=0, mode="nearest")
            got = kernels.gaussian_nearest(values, taps, taps, along_s, along_t)
            assert got.tobytes() == expected.tobytes(), (shape, along_s, along_t)


@pytest.mark.torch
@pytest.mark.parametrize("model_name", ["learned-raw", "learned-augmented"])
def test_shipped_models_predict_the_same_risk_compiled(both_paths, model_name: str) -> None:
    """The whole planning-time path (features, the traced network, decoding) on the shipped checkpoints, along the
    crossroads ego's path: the same anchor risks and R(s, t) bytes with the kernels off and on."""
    pytest.importorskip("torch")
    from risk.models import make_risk_model
    from scenarios.visibility import FovConfig, agent_boxes
    from sim.config import OpenLoopConfig
    from sim.planning.perception import EgoState, EgoTask, WorldState, perceive
    from sim.protocols.episode import setup_ego
    from tests.scenarios.crossroads import crossroads_scenario

    scene = crossroads_scenario()
    model = make_risk_model(model_name)
    ego = setup_ego(scene, OpenLoopConfig(), ego_index=0)
    task = EgoTask(scene.scenario_id, ego.path, ego.desired_speed_mps, ego.path.length_m, scene.road_map)
    horizon = 0.1 * np.arange(1, 41)
    for step in range(0, 60, 6):
        s_m = min(8.0 * 0.1 * step, ego.path.length_m - 1.0)  # the last steps' anchors run past the path's end
        xy, yaw = ego.path.pose_at(s_m)
        world = WorldState(step, 0.1 * step, scene.tracks.ids[1:], agent_boxes(scene, step)[1:],
                           scene.tracks.vel_mps[1:, step], scene.tracks.valid[1:, step])
        planner_input, _ = perceive(world, EgoState(xy, float(yaw), s_m, 8.0, 4.5, 2.0), task, FovConfig(), 40, 0.1)
        query = planner_input.risk_query(horizon)
        (risk, sample), (risk_compiled, sample_compiled) = both_paths(model.anchor_risk, query)
        assert risk.tobytes() == risk_compiled.tobytes()
        assert_bitwise(sample, sample_compiled)
        assert_bitwise(*both_paths(model.predict, query))
