"""Property-based fuzzing (hypothesis), bounded in time: the reader, the writer's round trip, the converter
under map perturbations and the TOML config loader give a result or their typed error, nothing else.

Outcomes allowed: a ``Scenario`` (reader), the same scene back (writer), a network or a refusal
(converter: ``SceneLimitError``, ``ValueError``, ``ConversionError``), a ``RunConfig`` or ``ValueError``
(loader). Memory: decoding a record of n bytes allocates at most ``decode_memory_bound`` (tracemalloc
peak, numpy included). Each property runs a fixed number of examples with a deadline per example, so
the file stays well under 60 s on two cores; ``test_long_mutation_fuzz`` is the long run (``-m slow``).
"""

from __future__ import annotations

import dataclasses
import tracemalloc
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from scenarios.identity import scenario_hash
from scenarios.limits import SceneLimitError
from scenarios.model import Lane, RoadMap, Scenario, Tracks, TrafficSignals
from scenarios.womd import decode_scenario, encode_scenario
from tests.scenarios.tiny import tiny_scenario

FAST = settings(max_examples=60, deadline=2000, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def decode_memory_bound(n_bytes: int) -> int:
    """[bytes] the most decoding a record of ``n_bytes`` may allocate at its peak: 40 x its size + 4 MiB."""
    return 40 * n_bytes + (4 << 20)


TINY = encode_scenario(tiny_scenario())


def _decode_or_typed_error(data: bytes) -> Scenario | None:
    """The decoded scene, or None for a ValueError (DecodeError, SceneLimitError, the model's checks)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a warning (e.g. a NaN cast) is a failure too
        try:
            return decode_scenario(data)
        except ValueError:
            return None


def _mutate(data: bytes, edits: list[tuple[int, int, int]]) -> bytes:
    """Apply (kind, position, value) edits: 0 flip a bit, 1 set a byte, 2 delete a byte, 3 insert one, 4 cut."""
    out = bytearray(data)
    for kind, position, value in edits:
        if not out:
            break
        i = position % len(out)
        if kind == 0:
            out[i] ^= 1 << (value % 8)
        elif kind == 1:
            out[i] = value % 256
        elif kind == 2:
            del out[i]
        elif kind == 3:
            out.insert(i, value % 256)
        else:
            del out[i:]
    return bytes(out)


edits = st.lists(st.tuples(st.integers(0, 4), st.integers(0, 1 << 30), st.integers(0, 255)), min_size=1, max_size=6)


@FAST
@given(st.binary(max_size=2048))
def test_reader_on_arbitrary_bytes_gives_a_scene_or_its_typed_error(data: bytes) -> None:
    result = _decode_or_typed_error(data)
    assert result is None or isinstance(result, Scenario)


@FAST
@given(edits)
def test_reader_on_mutated_records_gives_a_scene_or_its_typed_error(changes) -> None:
    data = _mutate(TINY, changes)
    tracemalloc.start()
    try:
        result = _decode_or_typed_error(data)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert result is None or isinstance(result, Scenario)
    assert peak <= decode_memory_bound(len(data)), f"{peak} bytes to decode {len(data)}"


@pytest.mark.shared
@settings(FAST, max_examples=15)
@given(st.lists(st.tuples(st.integers(0, 1 << 40), st.integers(0, 7)), min_size=1, max_size=4))
def test_reader_on_bit_flipped_real_records(womd_record_path, flips) -> None:
    from scenarios import tfrecord

    data = bytearray(next(iter(tfrecord.iter_records(womd_record_path))).data)
    for position, bit in flips:
        data[position % len(data)] ^= 1 << bit
    result = _decode_or_typed_error(bytes(data))
    assert result is None or isinstance(result, Scenario)


# --------------------------------------------------------------------------------------------
# The writer's round trip
# --------------------------------------------------------------------------------------------

finite = st.floats(-5e3, 5e3, allow_nan=False, allow_infinity=False)


@st.composite
def scenes(draw) -> Scenario:
    """Small random but valid scenes: A tracks over T steps, L lanes of P points."""
    a, t = draw(st.integers(0, 4)), draw(st.integers(1, 12))
    shape = (a, t)
    arrays = st.builds(lambda seed: np.random.default_rng(seed), st.integers(0, 2**32 - 1))
    rng = draw(arrays)
    scale = draw(st.sampled_from([1.0, 1e-3, 10.0]))  # within SceneLimits: extents to ~5 km
    def f32(values: np.ndarray) -> np.ndarray:  # WOMD stores boxes, headings and velocities as float32
        return values.astype(np.float32).astype(np.float64)

    tracks = Tracks(ids=np.arange(a) + draw(st.integers(-100, 100)), object_type=rng.integers(0, 5, a),
                    xy_m=rng.normal(0, 100 * scale, (a, t, 2)), z_m=rng.normal(0, 1, shape),
                    yaw_rad=f32(rng.uniform(-np.pi, np.pi, shape)), vel_mps=f32(rng.normal(0, 5, (a, t, 2))),
                    length_m=f32(rng.uniform(0, 10, shape)), width_m=f32(rng.uniform(0, 3, shape)),
                    height_m=f32(rng.uniform(0, 3, shape)), valid=rng.random(shape) < 0.8)
    lanes = tuple(Lane(int(i), np.column_stack([np.cumsum(rng.normal(0, 1, p)) * scale,
                                                 np.cumsum(rng.normal(0, 1, p)) * scale, np.zeros(p)]),
                       speed_limit_mph=float(draw(st.floats(0, 80))))
                  for i, p in enumerate(draw(st.lists(st.integers(2, 30), max_size=4))))
    return Scenario(scenario_id=draw(st.text(min_size=1, max_size=12)), timestamps_s=np.arange(t) * 0.1,
                    current_index=draw(st.integers(0, t - 1)), tracks=tracks,
                    sdc_index=draw(st.integers(-1, a - 1)), road_map=RoadMap(lanes=lanes),
                    signals=TrafficSignals.empty(t))


@FAST
@given(scenes())
def test_writer_round_trip_is_exact(scene: Scenario) -> None:
    back = decode_scenario(encode_scenario(scene))
    assert back.equals(scene)
    assert scenario_hash(back) == scenario_hash(scene)


# --------------------------------------------------------------------------------------------
# The converter under map perturbations
# --------------------------------------------------------------------------------------------

perturbations = st.lists(st.tuples(st.sampled_from(["drop", "jitter", "duplicate", "degenerate", "huge"]),
                                   st.integers(0, 2), st.floats(1e-6, 3.0)), min_size=1, max_size=3)


def _perturbed_map(scene: Scenario, changes) -> Scenario:
    lanes = list(scene.road_map.lanes)
    rng = np.random.default_rng(len(changes))
    for kind, index, size in changes:
        if not lanes:
            break
        i = index % len(lanes)
        xyz = lanes[i].xyz_m.copy()
        if kind == "drop":
            del lanes[i]
            continue
        if kind == "jitter":
            xyz[:, :2] += rng.normal(0, size, (len(xyz), 2))
        elif kind == "duplicate":
            xyz = np.repeat(xyz, 2, axis=0)
        elif kind == "degenerate":
            xyz = np.repeat(xyz[:1], max(2, int(size)), axis=0)  # every point the same
        else:
            xyz[len(xyz) // 2, 0] *= 10.0 ** (3 + 3 * size)
        lanes[i] = dataclasses.replace(lanes[i], xyz_m=xyz)
    return scene.replace(road_map=dataclasses.replace(scene.road_map, lanes=tuple(lanes)))


@pytest.mark.sumo
@settings(FAST, max_examples=12, deadline=30_000)
@given(perturbations)
def test_converter_under_map_perturbations_gives_a_network_or_its_typed_error(tmp_path_factory, changes) -> None:
    from networks.convert import ConversionError, convert_scenario

    try:
        scene = _perturbed_map(tiny_scenario(), changes)
    except ValueError:  # the model refuses it (e.g. a lane id a neighbour refers to is gone): typed
        return
    out = tmp_path_factory.mktemp("net")
    try:
        net = convert_scenario(scene, out, use_cache=False)
    except (SceneLimitError, ValueError, ConversionError):
        return
    assert net.report is not None and (net.net_path is None or net.net_path.is_file())


# --------------------------------------------------------------------------------------------
# The TOML config loader
# --------------------------------------------------------------------------------------------

keys = st.sampled_from(["methods", "seeds", "ttc_cap_s", "protocols", "bogus", "fov", "open_loop", "optimizer",
                        "num_rays", "range_m", "plan_steps", "w_risk", "hidden", "generator", "closed_loop"])
scalars = st.one_of(st.integers(-10, 10**6), st.floats(allow_nan=True), st.booleans(), st.text(max_size=8),
                    st.lists(st.one_of(st.integers(-3, 3), st.text(max_size=4)), max_size=3))
tables = st.recursive(st.dictionaries(keys, scalars, max_size=4), lambda inner: st.dictionaries(keys, inner,
                                                                                                max_size=3),
                      max_leaves=8)


def _toml(table: dict, prefix: str = "") -> str:
    import json

    lines, subtables = [], []
    for key, value in table.items():
        if isinstance(value, dict):
            subtables.append((key, value))
        elif isinstance(value, float) and not np.isfinite(value):
            lines.append(f"{key} = {'nan' if np.isnan(value) else ('inf' if value > 0 else '-inf')}")
        else:
            lines.append(f"{key} = {json.dumps(value)}")
    text = "\n".join(lines) + "\n"
    for key, value in subtables:
        name = f"{prefix}.{key}" if prefix else key
        text += f"[{name}]\n" + _toml(value, name)
    return text


@settings(FAST, max_examples=80, suppress_health_check=list(HealthCheck))
@given(tables)
def test_config_loader_gives_a_config_or_a_value_error(tmp_path_factory, table) -> None:
    from sim.config import RunConfig, load_config

    path = tmp_path_factory.mktemp("toml") / "run.toml"
    path.write_text(_toml(table))
    try:
        config = load_config(RunConfig, path)
    except ValueError as error:
        assert str(path) in str(error)  # the message names the file
    else:
        assert isinstance(config, RunConfig)


# --------------------------------------------------------------------------------------------
# The long run
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.shared
def test_long_mutation_fuzz(womd_record_path) -> None:
    """5,000 mutations (1-6 edits each) of the real records; minutes."""
    from scenarios import tfrecord

    records = [r.data for r in tfrecord.iter_records(womd_record_path)] + [TINY]
    rng = np.random.default_rng(0)
    for i in range(5000):
        changes = [(int(rng.integers(5)), int(rng.integers(1 << 30)), int(rng.integers(256)))
                   for _ in range(int(rng.integers(1, 7)))]
        result = _decode_or_typed_error(_mutate(records[i % len(records)], changes))
        assert result is None or isinstance(result, Scenario)
