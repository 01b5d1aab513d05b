"""The project's WOMD reader against a reference: protobuf (upb) with a .proto written from SCHEMA.md."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytest.importorskip("google.protobuf", reason="protobuf is a dev dependency (pip install riskmap[dev])")

from scenarios import tfrecord, womd
from tests.conftest import SHARED_DIR
from tests.scenarios.tiny import tiny_scenario
from tests.scenarios.womd_pb import decode_scenario_pb, load_messages

REAL_SHARDS = ("motion_data_one_scenario.tfrecord", "womd_two_more_scenarios.tfrecord")


def assert_same(a, b, path: str = "scenario") -> None:
    """Field-by-field identity of two decoded objects (dtypes and shapes too)."""
    if dataclasses.is_dataclass(a):
        assert type(a) is type(b), path
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape, path
        np.testing.assert_array_equal(a, b, err_msg=path)
    elif isinstance(a, tuple):
        assert isinstance(b, tuple) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{path}[{i}]")
    else:
        assert type(a) is type(b) and a == b, (path, a, b)


def test_the_proto_describes_every_message_of_the_schema():
    messages = load_messages()
    for name in ("Scenario", "Track", "ObjectState", "DynamicMapState", "TrafficSignalLaneState",
                 "RequiredPrediction", "MapFeature", "MapPoint", "LaneCenter", "LaneNeighbor", "BoundarySegment",
                 "RoadLine", "RoadEdge", "StopSign", "Crosswalk", "SpeedBump", "Driveway"):
        assert name in messages
    lane = messages["LaneCenter"].DESCRIPTOR
    assert lane.fields_by_name["entry_lanes"].number == 9
    assert lane.fields_by_name["exit_lanes"].GetOptions().packed
    assert messages["Scenario"].DESCRIPTOR.fields_by_name["current_time_index"].number == 10


@pytest.mark.shared
def test_every_real_record_decodes_identically():
    paths = [SHARED_DIR / "womd" / name for name in REAL_SHARDS]
    if not all(p.is_file() for p in paths):
        pytest.skip("real WOMD shards not found (../shared is absent)")
    count = 0
    for path in paths:
        for record in tfrecord.iter_records(path):
            assert_same(womd.decode_scenario(record.data), decode_scenario_pb(record.data))
            count += 1
    assert count == 3


def test_written_scenes_decode_identically_extension_included():
    scene = tiny_scenario()
    data = womd.encode_scenario(scene)
    reference = decode_scenario_pb(data)
    assert_same(womd.decode_scenario(data), reference)
    assert reference.metadata == {"family": "tiny"}
    assert len(reference.road_map.occluders) == len(scene.road_map.occluders)
    message = load_messages()["Scenario"]()
    message.ParseFromString(data)
    assert message.SerializeToString() and message.scenario_id == scene.scenario_id
