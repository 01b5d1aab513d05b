"""Reader throughput: a synthetic multi-record shard decoded into Scenario objects, on one core.

Builds a shard of >= 200 WOMD-format records (synthetic maps of every family plus WOMD-like traffic:
64 agents x 91 steps moving along lanes), then measures in one process:

- baseline: TFRecord framing with CRC-32C checks only (bytes -> records), the floor of any reader;
- reader: framing + decoding into ``Scenario`` objects (``scenarios.womd.iter_scenarios``);
- protobuf: framing + decoding into the same ``Scenario`` objects through the ``protobuf`` package
  (upb) and ``tests/scenarios/womd_scenario.proto`` (``tests.scenarios.womd_pb``), when protobuf is installed
  and the bench runs from a checkout.

Prints JSON with medians over repeats: MB/s, scenarios/s, the reader/baseline time ratio and the
protobuf/reader time ratio (above 1: the project's reader is faster).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _protobuf_oracle():  # type: ignore[no-untyped-def]
    """The test suite's protobuf decoder (``tests/scenarios/womd_pb.py``): it lives with the tests, so a
    checkout's root goes on the path; ImportError outside a checkout or without protobuf."""
    root = Path(__file__).resolve().parents[2]
    if (root / "tests" / "scenarios" / "womd_pb.py").is_file() and str(root) not in sys.path:
        sys.path.append(str(root))
    from tests.scenarios.womd_pb import decode_scenario_pb, load_messages

    return decode_scenario_pb, load_messages

def _with_traffic(scenario, rng: np.random.Generator, num_agents: int = 64):  # type: ignore[no-untyped-def]
    from scenarios.model import Tracks

    lanes = [lane for lane in scenario.road_map.lanes if lane.xyz_m.shape[0] > 20]
    steps = scenario.num_steps
    xy = np.zeros((num_agents, steps, 2))
    yaw = np.zeros((num_agents, steps))
    vel = np.zeros((num_agents, steps, 2))
    valid = np.zeros((num_agents, steps), bool)
    for a in range(num_agents):
        lane = lanes[rng.integers(len(lanes))]
        points = lane.xy_m
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
        speed = rng.uniform(0.0, 12.0)
        s = np.clip(rng.uniform(0, arc[-1] / 2) + speed * 0.1 * np.arange(steps), 0, arc[-1])
        xy[a, :, 0] = np.interp(s, arc, points[:, 0])
        xy[a, :, 1] = np.interp(s, arc, points[:, 1])
        heading = np.gradient(xy[a], axis=0)
        yaw[a] = np.arctan2(heading[:, 1], heading[:, 0])
        vel[a] = heading / 0.1
        start, stop = sorted(rng.integers(0, steps, 2))
        valid[a, start:stop + 1] = True
    xy = np.where(valid[..., None], xy, 0.0)
    tracks = Tracks(ids=np.arange(num_agents), object_type=np.ones(num_agents, np.int8), xy_m=xy,
                    z_m=np.zeros((num_agents, steps)),
                    yaw_rad=np.where(valid, yaw, 0.0).astype(np.float32).astype(np.float64),
                    vel_mps=np.where(valid[..., None], vel, 0.0).astype(np.float32).astype(np.float64),
                    length_m=np.where(valid, 4.5, 0.0), width_m=np.where(valid, 2.0, 0.0),
                    height_m=np.where(valid, 1.6, 0.0), valid=valid)
    return scenario.replace(tracks=tracks, sdc_index=0)


def build_shard(path: Path, num_records: int, seed: int = 0) -> None:
    from scenarios import synthetic
    from scenarios.womd import write_scenarios

    rng = np.random.default_rng(seed)

    def scenes():  # type: ignore[no-untyped-def]
        for i in range(num_records):
            family = synthetic.FAMILIES[i % len(synthetic.FAMILIES)]
            yield _with_traffic(synthetic.build_map(family, seed, i), rng)

    write_scenarios(path, scenes())


def _time(fn, repeats: int) -> list[float]:  # type: ignore[no-untyped-def]
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="riskmap bench reader", description=__doc__.splitlines()[0])
    parser.add_argument("--records", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--shard", nargs="+", help="measure these shards instead of building a synthetic one")
    parser.add_argument("--json", action="store_true", help="print only the JSON result")
    args = parser.parse_args(argv)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core

    from scenarios import tfrecord
    from scenarios.womd import iter_scenarios

    with tempfile.TemporaryDirectory() as folder:
        paths = [Path(p) for p in args.shard] if args.shard else [Path(folder) / "bench.tfrecord"]
        if not args.shard:
            build_shard(paths[0], args.records)
        size_mb = sum(p.stat().st_size for p in paths) / 1e6
        count = sum(1 for p in paths for _ in tfrecord.iter_records(p))
        baseline = _time(lambda: sum(len(r.data) for p in paths for r in tfrecord.iter_records(p)), args.repeats)
        reader = _time(lambda: sum(1 for _ in iter_scenarios(paths)), args.repeats)
        protobuf = None
        try:
            decode_scenario_pb, load_messages = _protobuf_oracle()

            load_messages()  # build the classes once, outside the timing
            protobuf = _time(lambda: sum(1 for p in paths for r in tfrecord.iter_records(p)
                                         if decode_scenario_pb(r.data) is not None), args.repeats)
        except ImportError:
            pass
    base_s, read_s = statistics.median(baseline), statistics.median(reader)
    result = {
        "records": count, "shard_mb": round(size_mb, 2), "repeats": args.repeats,
        "median_s": round(read_s, 4), "mb_per_s": round(size_mb / read_s, 1),
        "scenarios_per_s": round(count / read_s, 1),
        "baseline": "TFRecord framing + CRC only",
        "baseline_median_s": round(base_s, 4), "baseline_mb_per_s": round(size_mb / base_s, 1),
        "ratio_to_baseline": round(read_s / base_s, 2),
    }
    if protobuf is not None:
        pb_s = statistics.median(protobuf)
        result.update({"protobuf_median_s": round(pb_s, 4), "protobuf_mb_per_s": round(size_mb / pb_s, 1),
                       "protobuf_to_reader_ratio": round(pb_s / read_s, 2)})
    else:
        result["protobuf"] = "not installed (pip install protobuf)"
    sys.stdout.write(json.dumps(result, indent=None if args.json else 2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
