"""The learned risk predictor: dataset shapes and masks, overfitting, checkpoints, refusals, hidden-agent risk."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from risk.dataset import LABEL_HIDDEN, DatasetConfig, build_dataset, scene_samples
from risk.features import FeatureConfig, map_chunks, polyline_features
from tests.scenarios.crossroads import crossroads_scenario

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.torch

TINY_FEATURES = FeatureConfig(future_steps=(5, 20, 40), max_polylines=48, field_kind="time")
TINY_DATA = DatasetConfig(kind="raw", features=TINY_FEATURES, plan_steps=80, step_stride=8, val_fraction=0.0)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def scene():
    return crossroads_scenario()


@pytest.fixture(scope="module")
def raw_data(scene):
    return build_dataset([scene], TINY_DATA)


def _tiny_model(features: FeatureConfig = TINY_FEATURES, seed: int = 0):
    from risk.predictor import PredictorConfig, RiskPredictor

    torch.manual_seed(seed)
    return RiskPredictor(PredictorConfig(d_model=16, num_heads=2, fov_group=30), features)


def _inputs(data, rows=slice(None)):
    return [torch.from_numpy(np.ascontiguousarray(getattr(data, name)[rows]))
            for name in ("fov", "polylines", "polyline_kind", "polyline_mask", "anchors")]


def test_dataset_shapes_and_label_mask(raw_data, scene):
    b = raw_data.num_samples
    assert b == 10  # steps 0, 8, ..., 72
    assert raw_data.fov.shape == (b, 360)
    assert raw_data.polylines.shape == (b, 48, 8, 4)
    assert raw_data.anchors.shape == (b, 20, 6)
    assert raw_data.labels.shape == raw_data.label_mask.shape == (b, 20, 3)
    # A label exists where step + h lies inside the scene's 91 steps.
    expected = (raw_data.step[:, None] + np.array([5, 20, 40])[None]) < scene.num_steps  # (B, F)
    np.testing.assert_array_equal(raw_data.label_mask, np.broadcast_to(expected[:, None], raw_data.labels.shape))
    assert np.all(raw_data.labels[~raw_data.label_mask] == 0)
    assert raw_data.labels.min() >= 0 and raw_data.labels.max() <= 1
    # The crossroads has few chunks: some slots are padding, and padding is zero.
    chunks = map_chunks(scene.road_map, TINY_FEATURES)
    _, _, mask = polyline_features(chunks, scene.tracks.xy_m[0, 0], 0.0, TINY_FEATURES)
    assert 0 < mask.sum() < mask.size
    assert np.all(raw_data.polylines[~raw_data.polyline_mask] == 0)
    # Ray distances are scaled by the range: the building cuts some rays short.
    assert raw_data.fov.max() == pytest.approx(1.0) and raw_data.fov.min() < 0.5


def test_static_labels_are_one_risk_per_anchor_from_the_samples_own_window(scene):
    from risk.dataset import label_window, scene_label_field

    features = dataclasses.replace(TINY_FEATURES, field_kind="static")
    config = dataclasses.replace(TINY_DATA, features=features)
    data = build_dataset([scene], config)
    assert data.labels.shape == data.label_mask.shape == (data.num_samples, 20, 1) and data.label_mask.all()
    assert features.num_future == 1 and features.future_t_s.tolist() == [0.0]
    # The label of the sample at step 16 is its own window's static field at its anchors.
    row = int(np.flatnonzero(data.step == 16)[0])
    window = label_window(scene, 16, config)
    assert (window.start, window.stop) == (16, 16 + features.label_horizon_steps + 1)
    field = scene_label_field(scene, 0, config, np.random.default_rng(0), 16)
    assert not field.per_time
    local = data.anchors[row, :, :2].astype(np.float64) * features.position_scale_m  # (N, 2) ego frame
    xy, yaw = scene.tracks.xy_m[0, 16], float(scene.tracks.yaw_rad[0, 16])
    c, s = np.cos(yaw), np.sin(yaw)
    np.testing.assert_allclose(data.labels[row, :, 0], field.sample(xy + local @ np.array([[c, s], [-s, c]])),
                               atol=1e-4)


def test_augmented_hidden_agents_come_from_each_samples_own_view(scene):
    """Hidden agents of a sample are placed in the blind zones of that sample's view, at its step."""
    from risk.dataset import hidden_sampler
    from scenarios.visibility import FovConfig, agent_boxes, visibility_from_pose

    empty = crossroads_scenario(with_hidden_car=False)
    sampler = hidden_sampler("occluded_lane")
    fov = FovConfig()
    tracks = empty.tracks
    for step in (0, 40):
        config = DatasetConfig(kind="augmented", hidden=dataclasses.replace(LABEL_HIDDEN, generator="occluded_lane"),
                               fov=fov)
        hidden = sampler(empty, 0, step, config, np.random.default_rng(step), 41)
        assert hidden is not None and hidden.futures.num_steps == 41
        seen = visibility_from_pose(tracks.xy_m[0, step], float(tracks.yaw_rad[0, step]),
                                    agent_boxes(empty, step)[1:], tracks.valid[1:, step], empty.road_map.occluders,
                                    fov)
        # Each initial position is out of sight at that step: beyond the ray towards it.
        rel = hidden.initial_xy_m - tracks.xy_m[0, step]
        angle = np.arctan2(rel[:, 1], rel[:, 0]) - float(tracks.yaw_rad[0, step])
        ray = np.floor(np.mod(angle + np.pi, 2 * np.pi) / (2 * np.pi) * fov.num_rays).astype(int) % fov.num_rays
        assert np.all(np.hypot(rel[:, 0], rel[:, 1]) > seen.ray_distance_m[ray] - 1.0)


def test_every_label_generator_starts_from_the_same_blind_zone_states():
    """One blind-zone sampler: ``occluded_lane`` and ``rule`` differ in the futures, never in where and how fast
    the hidden agents start (same seed, same states; each reaches the ego's path, ``sample_initial_states``)."""
    from risk.dataset import hidden_sampler
    from scenarios.hidden import HiddenAgentConfig, sample_initial_states
    from scenarios.visibility import FovConfig

    empty = crossroads_scenario(with_hidden_car=False)
    fov = FovConfig()
    checked = 0
    for step in (0, 20, 40):
        drawn = {name: hidden_sampler(name)(empty, 0, step, DatasetConfig(
                     kind="augmented", hidden=dataclasses.replace(LABEL_HIDDEN, generator=name), hidden_per_sample=3,
                     fov=fov), np.random.default_rng(step), 41) for name in ("occluded_lane", "rule")}
        states = sample_initial_states(empty, 0, step, HiddenAgentConfig(), np.random.default_rng(step), fov=fov)[:3]
        if not states:
            assert drawn["occluded_lane"] is None and drawn["rule"] is None
            continue
        for hidden in drawn.values():
            np.testing.assert_array_equal(hidden.initial_xy_m, np.array([s.xy_m for s in states]))
            np.testing.assert_array_equal(hidden.initial_speed_mps, [s.speed_mps for s in states])
        assert drawn["occluded_lane"].source == "occluded_lane" and drawn["occluded_lane"].futures.num_steps == 41
        checked += 1
    assert checked >= 1

def test_masked_polylines_do_not_change_the_prediction(raw_data):
    model = _tiny_model().eval()
    inputs = _inputs(raw_data, slice(0, 2))
    with torch.inference_mode():
        before = model(*inputs)
        polylines = inputs[1].clone()
        polylines[~inputs[3]] = 123.0  # garbage in the padding slots
        after = model(inputs[0], polylines, inputs[2], inputs[3], inputs[4])
        empty = model(inputs[0], polylines, inputs[2], torch.zeros_like(inputs[3]), inputs[4])
    torch.testing.assert_close(before, after)
    assert before.shape == (2, 20, 3) and torch.isfinite(empty).all()  # an empty map still predicts


def test_dataset_cache_key_follows_labels_and_generator(scene, tmp_path):
    first = build_dataset([scene], TINY_DATA, cache_dir=tmp_path)
    again = build_dataset([scene], TINY_DATA, cache_dir=tmp_path)
    assert again.hash == first.hash
    np.testing.assert_array_equal(again.labels, first.labels)
    augmented = dataclasses.replace(TINY_DATA, kind="augmented")
    other_generator = dataclasses.replace(augmented, hidden=dataclasses.replace(LABEL_HIDDEN, generator="rule"))
    hashes = {build_dataset([scene], c, cache_dir=tmp_path).hash for c in (augmented, other_generator)}
    assert first.hash not in hashes and len(hashes) == 2


def test_augmented_labels_add_risk_where_hidden_agents_can_come_from(scene):
    # Without the logged hidden car, raw labels see nothing on the crossing lane; augmented ones do.
    empty = crossroads_scenario(with_hidden_car=False)
    raw = scene_samples(empty, TINY_DATA, np.random.default_rng(0), ego_index=0)
    augmented = scene_samples(empty, dataclasses.replace(TINY_DATA, kind="augmented"), np.random.default_rng(0),
                              ego_index=0)
    assert raw["labels"].max() == 0
    assert augmented["labels"].max() > 0.1


def test_tiny_model_overfits_a_tiny_set(raw_data):
    from risk.predictor import masked_mse

    model = _tiny_model()
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    inputs = _inputs(raw_data)
    labels, mask = torch.from_numpy(raw_data.labels), torch.from_numpy(raw_data.label_mask)
    losses = []
    for _ in range(120):
        loss = masked_mse(model(*inputs), labels, mask)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.1 * losses[0]
    assert losses[-1] < 2e-3


def _train_tiny(data, seed: int):
    from risk.predictor import PredictorConfig
    from risk.training import RiskTrainConfig, train_risk_model

    config = RiskTrainConfig(epochs=3, batch_size=4, seed=seed, model=PredictorConfig(d_model=16, fov_group=30))
    return train_risk_model(data, config), config


def test_checkpoint_round_trip_and_seeded_determinism(raw_data, tmp_path):
    from risk.training import load_checkpoint, save_checkpoint

    first, config = _train_tiny(raw_data, seed=3)
    second, _ = _train_tiny(raw_data, seed=3)
    for name, value in first.model.state_dict().items():
        torch.testing.assert_close(value, second.model.state_dict()[name], rtol=0, atol=0)
    path = save_checkpoint(tmp_path / "learned-raw.pt", first, raw_data, config)
    model, meta = load_checkpoint(path, expect_kind="raw", features=TINY_FEATURES)
    assert meta["data_hash"] == raw_data.hash and meta["seed"] == 3 and meta["epochs_run"] == 3
    assert meta["code_version"] and meta["feature_config"]["future_steps"] == [5, 20, 40]
    with torch.inference_mode():
        torch.testing.assert_close(model(*_inputs(raw_data)), first.model(*_inputs(raw_data)))


def test_registry_refuses_a_checkpoint_trained_for_another_config(raw_data, tmp_path, monkeypatch):
    from risk.learned import CHECKPOINT_ENV, LearnedRiskModel
    from risk.models import make_risk_model
    from risk.training import load_checkpoint, save_checkpoint

    result, config = _train_tiny(raw_data, seed=0)
    save_checkpoint(tmp_path / "learned-augmented.pt", result, raw_data, config)  # raw data, wrong name
    save_checkpoint(tmp_path / "learned-raw.pt", result, raw_data, config)
    monkeypatch.setenv(CHECKPOINT_ENV, str(tmp_path))
    with pytest.raises(ValueError, match="trained on 'raw' data, expected 'augmented'"):
        make_risk_model("learned-augmented")
    model = make_risk_model("learned-raw")
    assert isinstance(model, LearnedRiskModel) and model.checkpoint == tmp_path / "learned-raw.pt"
    with pytest.raises(ValueError, match="another feature config"):
        load_checkpoint(tmp_path / "learned-raw.pt", features=FeatureConfig())
    # A sensor with another ray count than the checkpoint's is refused at the first query.
    other_rays = dataclasses.replace(TINY_FEATURES, num_rays=90)
    from risk.features import step_features

    with pytest.raises(ValueError, match="trained on 360 rays"):
        step_features(model._map_chunks(crossroads_scenario().road_map), np.full(90, 50.0), np.array(
            [[0.0, 0.0], [10.0, 0.0]]), np.array([0.0, 10.0]), 0.0, 5.0, np.zeros(2), 0.0, model.features)
    assert other_rays != model.features


@pytest.mark.parametrize("change", [{"num_rays": 180}, {"range_m": 80.0}, {"fov_rad": 3.0}])
def test_learned_model_refuses_a_sensor_it_was_not_trained_for(change):
    from risk.models import make_risk_model
    from scenarios.visibility import FovConfig, agent_boxes
    from sim.config import OpenLoopConfig
    from sim.planning.perception import EgoState, EgoTask, WorldState, perceive
    from sim.protocols.episode import setup_ego

    scene = crossroads_scenario()
    model = make_risk_model("learned-raw")
    ego = setup_ego(scene, OpenLoopConfig(), ego_index=0)
    task = EgoTask(scene.scenario_id, ego.path, ego.desired_speed_mps, ego.path.length_m, scene.road_map)
    xy, yaw = ego.path.pose_at(0.0)
    world = WorldState(0, 0.0, scene.tracks.ids[1:], agent_boxes(scene, 0)[1:], scene.tracks.vel_mps[1:, 0],
                       scene.tracks.valid[1:, 0])
    state = EgoState(xy, float(yaw), 0.0, 8.0, 4.5, 2.0)
    trained, _ = perceive(world, state, task, FovConfig(), 40, 0.1)
    assert model.predict(trained.risk_query(0.1 * np.arange(1, 41))).values.shape[0] == 40
    other, _ = perceive(world, state, task, dataclasses.replace(FovConfig(), **change), 40, 0.1)
    field_name = next(iter(change))
    with pytest.raises(ValueError, match=f"FovConfig.{field_name}"):
        model.predict(other.risk_query(0.1 * np.arange(1, 41)))


def test_traced_network_matches_eager(raw_data):
    from risk.learned import LearnedConfig, LearnedRawRisk

    predictor = _tiny_model().eval()
    traced = LearnedRawRisk.from_predictor(predictor)
    eager = LearnedRawRisk.from_predictor(predictor, config=LearnedConfig(trace=False))
    for row in range(3):  # masks differ between samples: the trace must not bake one in
        inputs = tuple(t[None] for t in (torch.from_numpy(getattr(raw_data, name)[row]) for name in
                                          ("fov", "polylines", "polyline_kind", "polyline_mask", "anchors")))
        with torch.inference_mode():
            torch.testing.assert_close(traced._forward(inputs), eager._forward(inputs), atol=1e-5, rtol=1e-5)
    assert isinstance(traced._network, torch.jit.ScriptModule) and eager._network is predictor


# --------------------------------------------------------------------------------------------
# The shipped checkpoints in planning
# --------------------------------------------------------------------------------------------


def _risk_in_hidden_path(model_name: str, scene) -> float:
    """Mean predicted risk at the anchors within 6 m of where the hidden car crosses (x = 20 m), first 2 s."""
    from risk.models import make_risk_model
    from scenarios.visibility import FovConfig, agent_boxes
    from sim.config import OpenLoopConfig
    from sim.planning.perception import EgoState, EgoTask, WorldState, perceive
    from sim.protocols.episode import setup_ego

    model = make_risk_model(model_name)
    ego = setup_ego(scene, OpenLoopConfig(), ego_index=0)
    task = EgoTask(scene.scenario_id, ego.path, ego.desired_speed_mps, ego.path.length_m, scene.road_map)
    values = []
    for step in range(0, 20, 4):
        s_m = 8.0 * 0.1 * step
        xy, yaw = ego.path.pose_at(s_m)
        world = WorldState(step, 0.1 * step, scene.tracks.ids[1:], agent_boxes(scene, step)[1:],
                           scene.tracks.vel_mps[1:, step], scene.tracks.valid[1:, step])
        planner_input, seen = perceive(world, EgoState(xy, float(yaw), s_m, 8.0, 4.5, 2.0), task, FovConfig(), 40,
                                       0.1)
        assert not seen.visible[0]  # the car is hidden behind the building
        risk, sample = model.anchor_risk(planner_input.risk_query(0.1 * np.arange(1, 41)))  # (F, N)
        near = np.abs(sample.anchor_xy_m[:, 0] - 20.0) <= 6.0
        values.append(risk[:, near].mean())
    return float(np.mean(values))


def test_ours_predicts_more_risk_than_o_risk_in_the_hidden_agents_path():
    scene = crossroads_scenario()
    ours, o_risk = _risk_in_hidden_path("learned-augmented", scene), _risk_in_hidden_path("learned-raw", scene)
    assert ours > o_risk


def short_run_config(steps: int = 6):
    """The default run config cut to ``steps`` planning steps in both protocols (no SUMO outputs written)."""
    from sim.config import RunConfig
    from sim.protocols import known_protocols

    known_protocols()
    base = RunConfig()
    return dataclasses.replace(base, open_loop=dataclasses.replace(base.open_loop, plan_steps=steps),
                               closed_loop=dataclasses.replace(base.closed_loop, max_steps=steps, write_outputs=False))


def test_learned_methods_plan_with_risk_in_every_protocol():
    from sim.planning.methods import make_planner
    from sim.protocols import PROTOCOLS

    config = short_run_config()
    scene = crossroads_scenario()
    for name in PROTOCOLS:
        for method in ("o-risk", "ours"):
            planner = make_planner(method, config.optimizer)
            log, *_ = PROTOCOLS[name].run(scene, planner, 0, config)
            assert log.planner_ok[:-1].all() and 2 <= log.t_s.shape[0] <= 7, (name, method)
    planner = make_planner("ours")
    assert planner.risk_model.name == "learned-augmented" and make_planner("o-risk").risk_model.name == "learned-raw"


def test_the_shipped_paper_sized_reference_is_paper_sized_and_augmented():
    from risk.learned import CHECKPOINT_DIR
    from risk.predictor import PREDICTOR_PRESETS
    from risk.training import load_checkpoint

    model, meta = load_checkpoint(CHECKPOINT_DIR / "paper-sized-augmented.pt", expect_kind="augmented")
    assert model.config == PREDICTOR_PRESETS["paper"] and meta["train_config"]["lr"] == 1e-3  # the default recipe
    assert 0 < meta["val_mse"] < 1 and meta["data_hash"]


@pytest.mark.parametrize("name", ["learned-raw", "learned-augmented", "paper-sized-augmented"])
def test_the_shipped_checkpoints_predict_the_static_field_and_name_their_training_scenes(name):
    from risk.learned import CHECKPOINT_DIR
    from risk.training import load_checkpoint

    path = CHECKPOINT_DIR / f"{name}.pt"
    model, meta = load_checkpoint(path)
    assert path.stat().st_size <= 5 * 1024 * 1024  # <= 5 MiB each
    assert model.features.field_kind == "static" and model.features.num_future == 1
    from scenarios.provenance import SCENE_HASH_NAME, checkpoint_scenes_record

    record = checkpoint_scenes_record(meta)
    assert record is not None and record["hash"] == SCENE_HASH_NAME
    hashes = list(record["train"].values())
    assert len(hashes) == meta["num_scenes"] - len(record["val"]) > 0
    assert len(set(hashes)) == len(hashes) and all(len(h) == 16 for h in hashes)
    assert meta["recipe"]["field"] == "static" and "view_uncertainty" in meta["recipe"]["note"]
    assert meta["dataset_config"]["kind"] == meta["data_kind"] == ("raw" if name == "learned-raw" else "augmented")
