"""The Scene-Informer-style predictor: anchors and labels on a tiny junction, overfitting, checkpoints, cache."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from risk.occlusion_data import (
    OcclusionDatasetConfig,
    OcclusionFeatureConfig,
    build_dataset,
    find_region,
    scene_samples,
)
from scenarios.model import Scenario
from scenarios.visibility import FovConfig, agent_boxes, in_shadow, visibility_from_pose
from tests.sim.test_open_loop import _track
from tests.sim.test_wc_phantom import BUILDING, _junction

FOV = FovConfig(num_rays=360, range_m=50.0)
CONFIG = OcclusionDatasetConfig(fov=FOV, current_steps=(10, 14, 18), egos_per_scene=1, val_fraction=0.0)


def hidden_crossing() -> Scenario:
    """The junction of the WC-phantom tests with a northbound car behind the building (hidden at step 10)."""
    scene = _junction((BUILDING,))
    car = _track(40.0, -32.0, 0.0, 5.0)
    tracks = scene.tracks
    stack = {name: np.concatenate([getattr(tracks, name), value[None]])
             for name, value in (("xy_m", car["xy"]), ("yaw_rad", car["yaw"]), ("vel_mps", car["vel"]))}
    more = {name: np.concatenate([getattr(tracks, name), getattr(tracks, name)[:1]])
            for name in ("z_m", "length_m", "width_m", "height_m", "valid", "object_type")}
    return dataclasses.replace(scene, tracks=dataclasses.replace(tracks, ids=np.arange(tracks.num_agents + 1),
                                                                  **stack, **more))


def test_anchors_lie_in_shadows_of_the_lane_that_meets_the_path_and_label_the_hidden_car() -> None:
    scene = hidden_crossing()
    step = 10
    boxes = agent_boxes(scene, step)
    seen = visibility_from_pose(boxes[0, :2], float(boxes[0, 2]), boxes, scene.tracks.valid[:, step],
                                scene.road_map.occluders, FOV, ego_index=0)
    assert not seen.visible[1]  # the car is hidden behind the building
    region = find_region(scene.tracks.xy_m[0, step:], scene.road_map, CONFIG.features)
    assert np.any(np.abs(region.xy_m[:, 0] - 40.0) < 1e-6)  # the crossing lane meets the path
    features, labels = scene_samples(scene, CONFIG)[0]
    k = features.num_anchors
    assert k > 0
    world = boxes[0, :2] + features.anchor_xy_m[:k]  # the ego heads along +x: ego frame = world offset
    shadow, _ = in_shadow(world, boxes[0, :2], 0.0, seen.angles_rad, seen.ray_distance_m, FOV, 0.0)
    assert shadow.all()
    np.testing.assert_allclose(world[:, 0], 40.0, atol=CONFIG.features.lane_reach_m)  # on the crossing lane
    occupied = np.flatnonzero(labels.occupied)
    assert occupied.size > 0
    car = scene.tracks.xy_m[1, step]
    assert np.all(np.hypot(*(world[occupied] - car).T) <= CONFIG.features.label_radius_m)
    # Targets: the car drives 5 m/s north along the lane heading; in the anchor's lane frame that is +x.
    i = occupied[0]
    np.testing.assert_allclose(np.diff(labels.future_xy_m[i, :, 0]), 5.0 * CONFIG.features.future_step_s, atol=1e-4)
    np.testing.assert_allclose(np.diff(labels.future_xy_m[i, :, 1]), 0.0, atol=1e-4)
    assert labels.future_valid[i].all()


def test_no_anchor_when_the_view_is_clear() -> None:
    scene = _junction(())
    features, labels = scene_samples(scene, CONFIG)[0]
    assert features.num_anchors == 0 and not labels.occupied.any()


def test_dataset_is_cached_by_content_hash(tmp_path) -> None:
    scene = hidden_crossing()
    first = build_dataset([scene], CONFIG, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("occlusion-*.npz"))) == 1
    again = build_dataset([scene], CONFIG, cache_dir=tmp_path)
    assert again.content_hash == first.content_hash
    for name, array in first.arrays.items():
        np.testing.assert_array_equal(again.arrays[name], array, err_msg=name)
    other = build_dataset([scene], dataclasses.replace(CONFIG, current_steps=(10, 14)), cache_dir=tmp_path)
    assert other.content_hash != first.content_hash and other.num_samples == 2


def test_feature_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="anchor_spacing_m"):
        OcclusionFeatureConfig(anchor_spacing_m=0.0)
    with pytest.raises(ValueError, match="val_fraction"):
        OcclusionDatasetConfig(val_fraction=1.0)


@pytest.mark.torch
def test_predictor_overfits_a_tiny_set_and_survives_a_checkpoint_round_trip(tmp_path) -> None:
    from risk.scene_informer import (
        ModelConfig,
        PredictorTrainConfig,
        evaluate,
        load_checkpoint,
        predict_arrays,
        save_checkpoint,
        train_predictor,
    )

    dataset = build_dataset([hidden_crossing()], CONFIG)
    assert dataset.arrays["occupied"].any() and (~dataset.arrays["occupied"] & dataset.arrays["anchor_mask"]).any()
    model_config = ModelConfig(features=CONFIG.features, d_model=32, num_layers=1)
    untrained = evaluate(train_predictor(dataset, model_config, PredictorTrainConfig(epochs=0), progress=False)[0],
                         dataset)
    model, history = train_predictor(dataset, model_config,
                                     PredictorTrainConfig(epochs=150, batch_size=4, lr=3e-3, history_dropout=0.0),
                                     progress=False)
    fitted = evaluate(model, dataset)
    assert history["loss"][-1] < 0.2 * history["loss"][0]
    assert fitted.auroc > 0.99
    assert fitted.min_ade_m < 0.5 < untrained.min_ade_m
    # Round trip: the file alone rebuilds the same predictor, with its config and provenance.
    path = save_checkpoint(tmp_path / "si.pt", model, {"data_hash": dataset.content_hash, "seed": 0, "epochs": 150})
    loaded = load_checkpoint(path)
    assert loaded.config == model_config and loaded.provenance["data_hash"] == dataset.content_hash
    for a, b in zip(predict_arrays(model, dataset.arrays), predict_arrays(loaded.model, dataset.arrays), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)


@pytest.mark.torch
def test_shipped_checkpoint_is_small_and_carries_its_provenance() -> None:
    from risk.scene_informer import DEFAULT_CHECKPOINT, load_checkpoint

    assert DEFAULT_CHECKPOINT.stat().st_size <= 20 * 2**20
    loaded = load_checkpoint()
    for key in ("data_hash", "seed", "epochs", "code_version", "train_scenes", "val_scenes", "val"):
        assert key in loaded.provenance, key
    assert not set(loaded.provenance["train_scenes"]) & set(loaded.provenance["val_scenes"])  # split by scene


def test_polylines_are_the_lane_pieces_in_reach_nearest_first_with_their_shadow_flags() -> None:
    from risk.occlusion_data import lane_chunks

    scene = hidden_crossing()
    step = 10
    boxes = agent_boxes(scene, step)
    origin = boxes[0, :2]
    seen = visibility_from_pose(origin, float(boxes[0, 2]), boxes, scene.tracks.valid[:, step],
                                scene.road_map.occluders, FOV, ego_index=0)
    features, _ = scene_samples(scene, CONFIG)[0]
    fcfg = CONFIG.features
    chunks = lane_chunks(scene.road_map, fcfg)
    assert lane_chunks(scene.road_map, fcfg) is chunks  # kept for the map
    pieces = [chunks.xy_m[i, :m] for i, m in enumerate(chunks.lengths)]
    rows = np.flatnonzero(features.polyline_mask)
    assert 0 < rows.size <= min(len(pieces), fcfg.max_polylines) and rows.tolist() == list(range(rows.size))
    nearest = []
    for row in rows:
        points = features.polylines[row]
        used = np.any(points != 0.0, axis=1)
        world = origin + points[used, :2].astype(np.float64) * fcfg.position_scale_m  # heading 0: a shift
        match = [p for p in pieces if p.shape[0] == world.shape[0] and np.allclose(p, world, atol=1e-3)]
        assert match, f"row {row} is no lane piece"
        nearest.append(float(np.min(np.hypot(*(match[0] - origin).T))))
        shadow, _ = in_shadow(match[0], origin, 0.0, seen.angles_rad, seen.ray_distance_m, FOV, fcfg.shadow_margin_m)
        np.testing.assert_array_equal(points[used, 4], shadow.astype(np.float32))
    assert nearest == sorted(nearest)
