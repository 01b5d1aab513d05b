"""WOMD reader/writer: the real record, round trips, wire encodings, and every bad-input case."""

from __future__ import annotations

import gzip
import struct

import numpy as np
import pytest

from scenarios import tfrecord, womd
from scenarios.model import Occluder, Scenario
from tests.scenarios.tiny import tiny_scenario


# A minimal protobuf encoder, independent of the project's writer, for hand-made records.
def varint(value: int) -> bytes:
    value &= (1 << 64) - 1
    out = bytearray()
    while value >= 0x80:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def tag(number: int, wire: int) -> bytes:
    return varint((number << 3) | wire)


def ld(number: int, payload: bytes) -> bytes:
    return tag(number, 2) + varint(len(payload)) + payload


def vi(number: int, value: int) -> bytes:
    return tag(number, 0) + varint(value)


def f64(number: int, value: float) -> bytes:
    return tag(number, 1) + struct.pack("<d", value)


def f32(number: int, value: float) -> bytes:
    return tag(number, 5) + struct.pack("<f", value)


# --------------------------------------------------------------------------------------------
# The real record
# --------------------------------------------------------------------------------------------


@pytest.mark.shared
def test_real_record_matches_its_readme(womd_scenario: Scenario) -> None:
    s = womd_scenario
    assert s.scenario_id == "637f20cafde22ff8"
    assert s.num_steps == 91 and s.current_index == 10
    np.testing.assert_allclose(np.diff(s.timestamps_s), 0.1, atol=1e-3)  # real logs jitter by ~50 us
    assert s.tracks.num_agents == 83 and s.sdc_index == 82
    types = s.tracks.object_type.tolist()
    assert (types.count(1), types.count(2), types.count(3)) == (70, 10, 3)
    counts = {kind: len(features) for kind, features in s.road_map.by_kind().items()}
    assert counts == {"lane": 199, "road_line": 59, "road_edge": 28, "stop_sign": 8, "crosswalk": 4,
                      "speed_bump": 3, "driveway": 0, "occluder": 0}
    assert sum(lane.xyz_m.shape[0] == 1 for lane in s.road_map.lanes) == 1
    assert sum(len(lane.entry_lanes) > 1 for lane in s.road_map.lanes) == 40
    assert sum(len(lane.exit_lanes) > 1 for lane in s.road_map.lanes) == 20
    assert s.signals.lane_ids.shape == (12,)
    assert s.signals.reported.all()
    assert set(np.unique(s.signals.state).tolist()) <= {0, 1, 4}  # UNKNOWN, ARROW_STOP, STOP


@pytest.mark.shared
def test_real_record_geometry_facts(womd_scenario: Scenario) -> None:
    road_map = womd_scenario.road_map
    lanes = road_map.lane_by_id
    # Successor links are point-exact and symmetric.
    for lane in road_map.lanes:
        for exit_id in lane.exit_lanes.tolist():
            if exit_id in lanes:
                np.testing.assert_allclose(lanes[exit_id].xyz_m[0, :2], lane.xyz_m[-1, :2], atol=1e-6)
                assert lane.id in lanes[exit_id].entry_lanes
    # Points about 0.5 m apart.
    spacing = np.concatenate([np.linalg.norm(np.diff(lane.xy_m, axis=0), axis=1)
                              for lane in road_map.lanes if lane.xyz_m.shape[0] > 2])
    assert 0.4 < np.median(spacing) < 0.6
    # Signal lanes are inside the intersection and stop where they begin.
    for lane_id, stop in zip(womd_scenario.signals.lane_ids, womd_scenario.signals.stop_point_m, strict=True):
        np.testing.assert_allclose(stop[:2], lanes[int(lane_id)].xyz_m[0, :2], atol=1e-3)
    # Valid boxes have sizes; invalid states mostly hold only z (SCHEMA.md: "often").
    tracks = womd_scenario.tracks
    assert np.all(tracks.length_m[tracks.valid] > 0)
    assert np.mean(np.all(tracks.xy_m[~tracks.valid] == 0, axis=-1)) > 0.9


@pytest.mark.shared
def test_real_record_round_trip_is_exact(womd_scenario: Scenario, tmp_path) -> None:
    out = tmp_path / "copy.tfrecord"
    womd.write_scenarios(out, [womd_scenario])
    again = womd.read_scenarios(out)
    assert len(again) == 1 and again[0].equals(womd_scenario)
    # and write -> read -> write gives the same bytes
    out2 = tmp_path / "copy2.tfrecord"
    womd.write_scenarios(out2, again)
    assert out.read_bytes() == out2.read_bytes()


@pytest.mark.shared
def test_select_by_scenario_id(womd_record_path) -> None:
    assert len(womd.read_scenarios(womd_record_path, scenario_ids=["637f20cafde22ff8"])) == 1
    assert womd.read_scenarios(womd_record_path, scenario_ids=["nope"]) == []


# --------------------------------------------------------------------------------------------
# Round trips, shards, compression
# --------------------------------------------------------------------------------------------


def test_tiny_round_trip_keeps_every_feature_and_the_extension() -> None:
    scenario = tiny_scenario()
    decoded = womd.decode_scenario(womd.encode_scenario(scenario))
    assert decoded.equals(scenario)
    assert decoded.road_map.occluders[0].kind == "building"
    assert decoded.metadata == {"family": "tiny"}
    assert decoded.signals.reported[0, 0] == np.False_


def test_multi_record_gzip_shards_and_directories(tmp_path) -> None:
    scenes = [tiny_scenario(f"tiny-{i}") for i in range(5)]
    womd.write_scenarios(tmp_path / "a.tfrecord", scenes[:3])
    womd.write_scenarios(tmp_path / "b.tfrecord.gz", scenes[3:])
    assert (tmp_path / "b.tfrecord.gz").read_bytes()[:2] == b"\x1f\x8b"
    ids = [s.scenario_id for s in womd.iter_scenarios(tmp_path)]
    assert ids == [f"tiny-{i}" for i in range(5)]
    assert len(womd.read_scenarios(str(tmp_path / "*.tfrecord*"))) == 5
    picked = womd.read_scenarios([tmp_path / "a.tfrecord", tmp_path / "b.tfrecord.gz"],
                                 scenario_ids={"tiny-4"})
    assert [s.scenario_id for s in picked] == ["tiny-4"]


def test_same_scenes_give_the_same_bytes_gzip_included(tmp_path) -> None:
    for name in ("x.tfrecord", "x.tfrecord.gz"):
        womd.write_scenarios(tmp_path / ("1" + name), [tiny_scenario()])
        womd.write_scenarios(tmp_path / ("2" + name), [tiny_scenario()])
        assert (tmp_path / ("1" + name)).read_bytes() == (tmp_path / ("2" + name)).read_bytes()


def test_lazy_iteration_holds_one_record_at_a_time(tmp_path) -> None:
    """Peak memory while reading a shard does not grow with the number of records in it."""
    import tracemalloc

    from scenarios.model import Lane

    big = tiny_scenario("big")
    long_lane = Lane(99, np.column_stack([np.arange(4000) * 0.5, np.full(4000, 50.0), np.zeros(4000)]))
    big = big.replace(road_map=type(big.road_map)(**{**{k + "s": v for k, v in big.road_map.by_kind().items()},
                                                    "lanes": (*big.road_map.lanes, long_lane)}))

    def peak_bytes(num_records: int) -> tuple[int, int]:
        path = tmp_path / f"{num_records}.tfrecord"
        womd.write_scenarios(path, (big.replace(scenario_id=f"s{i}") for i in range(num_records)))
        tracemalloc.start()
        try:
            count = sum(1 for _ in womd.iter_scenarios(path))
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        assert count == num_records
        return peak, path.stat().st_size

    small_peak, _ = peak_bytes(10)
    large_peak, large_size = peak_bytes(150)
    assert large_peak < 1.5 * small_peak
    assert large_peak < large_size / 5


def test_crc32c_check_value() -> None:
    import crc32c

    assert crc32c.crc32c(b"123456789") == 0xE3069283


# --------------------------------------------------------------------------------------------
# Wire encodings a writer may choose
# --------------------------------------------------------------------------------------------


def _point(x: float, y: float, z: float = 0.0) -> bytes:
    return f64(1, x) + f64(2, y) + f64(3, z)


def _hand_made_scenario(packed: bool, extra_unknown: bool) -> bytes:
    state_valid = (f64(2, 1.0) + f64(3, 2.0) + f64(4, 0.5) + f32(5, 4.0) + f32(6, 2.0) + f32(7, 1.5)
                   + f32(8, 0.25) + f32(9, 3.0) + f32(10, -1.0) + vi(11, 1))
    state_reordered = vi(11, 1) + f32(9, 3.0) + f64(3, 2.5) + f64(2, 1.25) + f32(5, 4.0)  # any field order
    state_invalid = f64(4, 0.5) + vi(11, 0)
    track = vi(1, 42) + vi(2, 1) + ld(3, state_valid) + ld(3, state_reordered) + ld(3, state_invalid)
    if extra_unknown:
        track += vi(99, 7)
    lane_points = b"".join(ld(8, _point(float(i) * 0.5, 0.0)) for i in range(4))
    lane_points += ld(8, f64(2, 9.0) + f64(1, 2.0))  # a point with fields swapped and no z
    if packed:
        links = ld(9, varint(5) + varint(6)) + ld(10, varint(7))
    else:
        links = vi(9, 5) + vi(9, 6) + vi(10, 7)
    lane = f64(1, 30.0) + vi(2, 2) + lane_points + links
    timestamps = (ld(1, struct.pack("<3d", 0.0, 0.1, 0.2)) if packed
                  else f64(1, 0.0) + f64(1, 0.1) + f64(1, 0.2))
    interest = ld(4, varint(42)) if packed else vi(4, 42)
    stop_sign = (ld(1, varint(1)) if packed else vi(1, 1)) + ld(2, _point(3.0, 4.0))
    record = (timestamps + ld(2, track) + interest + ld(5, b"hand-made") + vi(6, 0)
              + ld(8, vi(1, 1) + ld(3, lane)) + ld(8, vi(1, 2) + ld(7, stop_sign))
              + vi(10, 1) + ld(11, vi(1, 0) + vi(2, 1)))
    if extra_unknown:
        record += ld(12, b"\x01\x02\x03") + vi(77, 5) + tag(78, 5) + b"\x00\x00\x80\x3f"
        record += ld(8, vi(1, 3) + ld(50, b"future feature type"))
    return record


@pytest.mark.parametrize("packed", [False, True])
def test_packed_and_unpacked_repeated_scalars_decode_the_same(packed: bool) -> None:
    s = womd.decode_scenario(_hand_made_scenario(packed=packed, extra_unknown=False))
    np.testing.assert_allclose(s.timestamps_s, [0.0, 0.1, 0.2])
    assert s.objects_of_interest.tolist() == [42]
    lane = s.road_map.lanes[0]
    assert lane.entry_lanes.tolist() == [5, 6] and lane.exit_lanes.tolist() == [7]
    assert s.road_map.stop_signs[0].lanes.tolist() == [1]
    np.testing.assert_allclose(lane.xyz_m[:4, 0], [0.0, 0.5, 1.0, 1.5])
    np.testing.assert_allclose(lane.xyz_m[4], [2.0, 9.0, 0.0])
    tracks = s.tracks
    np.testing.assert_allclose(tracks.xy_m[0], [[1.0, 2.0], [1.25, 2.5], [0.0, 0.0]])
    np.testing.assert_allclose(tracks.z_m[0], [0.5, 0.0, 0.5])
    assert tracks.valid[0].tolist() == [True, True, False]
    np.testing.assert_allclose(tracks.vel_mps[0, 0], [3.0, -1.0])
    assert s.tracks_to_predict.tolist() == [0] and s.prediction_difficulty.tolist() == [1]


def test_unknown_fields_are_skipped() -> None:
    plain = womd.decode_scenario(_hand_made_scenario(packed=True, extra_unknown=False))
    extra = womd.decode_scenario(_hand_made_scenario(packed=True, extra_unknown=True))
    assert extra.equals(plain)


def test_standard_reader_view_of_the_extension_is_an_unknown_field() -> None:
    """A reader that knows only the WOMD schema sees field 1000 as a length-delimited unknown field."""
    data = womd.encode_scenario(tiny_scenario())
    decoded = womd.decode_scenario(data)
    features = {k + "s": v for k, v in decoded.road_map.by_kind().items() if k != "occluder"}
    stripped = decoded.replace(road_map=type(decoded.road_map)(**features), metadata_json="")
    without = womd.encode_scenario(stripped)
    assert womd.EXTENSION_FIELD not in {number for number, *_ in womd._fields(without, 0, len(without))}
    fields = {number: wire for number, wire, *_ in womd._fields(data, 0, len(data))}
    assert fields[womd.EXTENSION_FIELD] == 2


# --------------------------------------------------------------------------------------------
# Bad input: one clear error naming the file, the record and what is wrong
# --------------------------------------------------------------------------------------------


def _shard(tmp_path, n: int = 3) -> tuple:
    path = tmp_path / "good.tfrecord"
    womd.write_scenarios(path, [tiny_scenario(f"t{i}") for i in range(n)])
    return path, path.read_bytes()


def _record_offsets(data: bytes) -> list[int]:
    offsets, pos = [], 0
    while pos < len(data):
        offsets.append(pos)
        (length,) = struct.unpack_from("<Q", data, pos)
        pos += 16 + length
    return offsets


def test_missing_and_empty_files(tmp_path) -> None:
    with pytest.raises(tfrecord.RecordError, match="no such file"):
        womd.read_scenarios(tmp_path / "missing.tfrecord")
    (tmp_path / "empty.tfrecord").write_bytes(b"")
    with pytest.raises(tfrecord.RecordError, match=r"empty\.tfrecord: file is empty"):
        womd.read_scenarios(tmp_path / "empty.tfrecord")


def test_truncated_record_names_file_and_index(tmp_path) -> None:
    path, data = _shard(tmp_path)
    offsets = _record_offsets(data)
    path.write_bytes(data[: offsets[2] + 100])
    with pytest.raises(tfrecord.RecordError, match=r"good\.tfrecord: record 2: truncated"):
        womd.read_scenarios(path)
    path.write_bytes(data[: offsets[1] + 5])
    with pytest.raises(tfrecord.RecordError, match=r"record 1: truncated: header"):
        womd.read_scenarios(path)


def test_crc_mismatch_in_data_and_in_length(tmp_path) -> None:
    path, data = _shard(tmp_path)
    offsets = _record_offsets(data)
    corrupt = bytearray(data)
    corrupt[offsets[1] + 40] ^= 0xFF
    path.write_bytes(bytes(corrupt))
    with pytest.raises(tfrecord.RecordError, match=r"record 1: CRC mismatch in the record data"):
        womd.read_scenarios(path)
    corrupt = bytearray(data)
    corrupt[offsets[2] + 9] ^= 0x01
    path.write_bytes(bytes(corrupt))
    with pytest.raises(tfrecord.RecordError, match=r"record 2: CRC mismatch in the length header"):
        womd.read_scenarios(path)


def _tf_example() -> bytes:
    """A tf.train.Example {features {feature {key: "x" value {float_list {value: 1.5}}}}}."""
    float_list = ld(1, struct.pack("<f", 1.5))  # FloatList.value, packed
    feature = ld(2, float_list)  # Feature.float_list
    entry = ld(1, b"x") + ld(2, feature)  # map entry
    return ld(1, ld(1, entry))  # Example.features -> Features.feature


def test_tf_example_record_is_not_a_scenario(tmp_path) -> None:
    path = tmp_path / "example.tfrecord"
    tfrecord.write_records(path, [_tf_example()])
    with pytest.raises(tfrecord.RecordError, match=r"example\.tfrecord: record 0: not a valid Scenario"):
        womd.read_scenarios(path)


def test_skip_goes_on_and_loses_nothing_that_was_read(tmp_path) -> None:
    path, data = _shard(tmp_path, n=4)
    offsets = _record_offsets(data)
    corrupt = bytearray(data)
    corrupt[offsets[1] + 40] ^= 0xFF  # record 1: bad data CRC, framing intact
    path.write_bytes(bytes(corrupt))
    tfrecord.write_records(tmp_path / "example.tfrecord", [_tf_example()])
    truncated = tmp_path / "truncated.tfrecord"
    truncated.write_bytes(data[: offsets[3] + 30])
    report = womd.ReadReport()
    scenes = list(womd.iter_scenarios([path, tmp_path / "example.tfrecord", truncated,
                                       tmp_path / "missing.tfrecord"], on_error="skip", report=report))
    assert [s.scenario_id for s in scenes] == ["t0", "t2", "t3", "t0", "t1", "t2"]
    reasons = sorted(e.reason.split(":")[0] for e in report.skipped)
    assert reasons == ["CRC mismatch in the record data", "no such file or directory",
                       "not a valid Scenario", "truncated"]
    assert "skipped 4" in report.summary()


def test_gzip_that_is_corrupt(tmp_path) -> None:
    path = tmp_path / "bad.tfrecord.gz"
    path.write_bytes(gzip.compress(b"x" * 100)[:30])
    with pytest.raises(tfrecord.RecordError, match=r"bad\.tfrecord\.gz"):
        womd.read_scenarios(path)


def test_invalid_content_names_the_element() -> None:
    with pytest.raises(ValueError, match=r"occluder 5: polygon has zero area"):
        Occluder(5, np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]))
    scenario = tiny_scenario()
    with pytest.raises(ValueError, match="sdc_index 9"):
        scenario.replace(sdc_index=9)
    with pytest.raises(ValueError, match=r"lane 9.*expected shape \(\*, 3\)"):
        type(scenario.road_map.lanes[0])(9, np.zeros((3, 2)))


def test_out_of_range_enum_is_a_named_error_and_skip_goes_on(tmp_path) -> None:
    track = vi(1, 5) + vi(2, 300) + ld(3, f64(2, 1.0) + vi(11, 1))
    bad = f64(1, 0.0) + ld(2, track) + ld(5, b"bad-enum")
    path = tmp_path / "enum.tfrecord"
    tfrecord.write_records(path, [bad, womd.encode_scenario(tiny_scenario("fine"))])
    with pytest.raises(tfrecord.RecordError, match=r"record 0: not a valid Scenario.*300 does not fit int8"):
        womd.read_scenarios(path)
    report = womd.ReadReport()
    assert [s.scenario_id for s in womd.iter_scenarios(path, on_error="skip", report=report)] == ["fine"]
    assert len(report.skipped) == 1


def test_directories_ignore_a_writer_s_hidden_temporaries(tmp_path) -> None:
    womd.write_scenarios(tmp_path / "a.tfrecord", [tiny_scenario("a")])
    (tmp_path / ".b.tfrecord.tmp").write_bytes((tmp_path / "a.tfrecord").read_bytes()[:50])
    assert [s.scenario_id for s in womd.iter_scenarios(tmp_path)] == ["a"]
