"""A scene's identity survives float noise below WOMD's precision and changes with any real edit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from scenarios.identity import QUANTA_BY_UNIT, scenario_hash
from scenarios.synthetic import build_map
from scenarios.womd import decode_scenario, encode_scenario


def _perturbed(value, rng: np.random.Generator, scale: float, unit: str = "m"):
    """``value`` with every float array whose name ends in ``_<unit>`` moved by up to ``scale`` (uniform)."""
    if dataclasses.is_dataclass(value):
        changes = {}
        for f in dataclasses.fields(value):
            item = getattr(value, f.name)
            if isinstance(item, np.ndarray) and item.dtype.kind == "f" and f.name.endswith("_" + unit):
                changes[f.name] = item + rng.uniform(-scale, scale, item.shape)
            elif dataclasses.is_dataclass(item) or isinstance(item, tuple):
                changes[f.name] = _perturbed(item, rng, scale, unit)
        return dataclasses.replace(value, **changes) if changes else value
    if isinstance(value, tuple):
        return tuple(_perturbed(item, rng, scale, unit) for item in value)
    return value


@pytest.fixture(scope="module")
def scene():
    return build_map("left_turn", seed=0)


def test_identity_holds_under_nanometre_noise(scene) -> None:
    noisy = _perturbed(scene, np.random.default_rng(0), 1e-9)
    assert not noisy.equals(scene)  # the exact bytes differ ...
    assert encode_scenario(noisy) != encode_scenario(scene)
    assert scenario_hash(noisy) == scenario_hash(scene)  # ... the identity does not


def test_identity_holds_under_ulp_noise_in_every_unit(scene) -> None:
    noisy = scene
    rng = np.random.default_rng(1)
    for unit in QUANTA_BY_UNIT:
        noisy = _perturbed(noisy, rng, 1e-12, unit)
    assert scenario_hash(noisy) == scenario_hash(scene)


def test_identity_changes_with_a_moved_lane_point(scene) -> None:
    lanes = list(scene.road_map.lanes)
    xyz = lanes[0].xyz_m.copy()
    xyz[0, 0] += 3 * QUANTA_BY_UNIT["m"]  # three quanta (3 mm): beyond any rounding boundary
    lanes[0] = dataclasses.replace(lanes[0], xyz_m=xyz)
    edited = scene.replace(road_map=dataclasses.replace(scene.road_map, lanes=tuple(lanes)))
    assert scenario_hash(edited) != scenario_hash(scene)


@pytest.mark.parametrize("unit", ["m", "rad", "mps"])
def test_identity_changes_with_a_real_track_edit(womd_scenario, unit) -> None:
    scene = womd_scenario
    step = QUANTA_BY_UNIT[unit]
    tracks = scene.tracks
    field = {"m": "xy_m", "rad": "yaw_rad", "mps": "vel_mps"}[unit]
    moved = getattr(tracks, field).copy()
    moved[0, 0] += 3 * step  # three quanta: beyond any rounding boundary
    edited = scene.replace(tracks=dataclasses.replace(tracks, **{field: moved}))
    assert scenario_hash(edited) != scenario_hash(scene)


def test_identity_changes_with_ids_and_metadata(scene) -> None:
    assert scenario_hash(scene.replace(scenario_id=scene.scenario_id + "x")) != scenario_hash(scene)
    meta = scene.metadata | {"seed": 12345}
    import json

    assert scenario_hash(scene.replace(metadata_json=json.dumps(meta))) != scenario_hash(scene)
    # key order and float spelling below 9 significant digits are not identity
    reordered = json.dumps(dict(reversed(list(scene.metadata.items()))))
    assert scenario_hash(scene.replace(metadata_json=reordered)) == scenario_hash(scene)


def test_identity_survives_the_womd_round_trip(scene) -> None:
    assert scenario_hash(decode_scenario(encode_scenario(scene))) == scenario_hash(scene)


def test_real_womd_scene_keeps_its_identity_under_noise(womd_scenario) -> None:
    noisy = _perturbed(womd_scenario, np.random.default_rng(2), 1e-9)
    assert scenario_hash(noisy) == scenario_hash(womd_scenario)
