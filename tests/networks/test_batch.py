"""Whole shards through ``riskmap convert``: every record a row, a corrupt one a failed row, the shard goes on."""

from __future__ import annotations

import json

import numpy as np
import pytest

from networks import batch
from scenarios import tfrecord, womd
from sim.cli import main
from tests.networks.synthetic_maps import line, scene, u_turn_lanes, vehicle_tracks

pytestmark = pytest.mark.sumo


def _scenes():
    from scenarios.model import Lane

    straight = (Lane(1, line((0, 0), (60, 0)), exit_lanes=np.array([2])),
                Lane(2, line((60, 0), (120, 0)), entry_lanes=np.array([1])))
    return [scene(u_turn_lanes(), scenario_id="uturn"),
            scene(straight, vehicle_tracks([line((2, 0), (118, 0))]), scenario_id="straight")]


@pytest.fixture()
def shards(tmp_path):
    """A plain shard: good, CRC-broken, good-framed garbage, good; and a gzip shard with one scene."""
    good = [womd.encode_scenario(s) for s in _scenes()]
    plain = tmp_path / "in" / "a.tfrecord"
    tfrecord.write_records(plain, [good[0], good[1], b"\x0a\x05garbage-not-a-scenario", good[1]])
    data = bytearray(plain.read_bytes())
    second = 8 + 4 + len(good[0]) + 4  # the header of record 1
    data[second + 12 + 5] ^= 0xFF  # a byte inside record 1's data: its CRC no longer matches
    plain.write_bytes(bytes(data))
    gz = tmp_path / "in" / "b.tfrecord.gz"
    womd.write_scenarios(gz, [_scenes()[0].replace(scenario_id="uturn-gz")])
    return plain, gz


def test_a_shard_with_a_corrupt_record_converts_the_rest(shards, tmp_path, capsys):
    plain, _ = shards
    out = tmp_path / "out"
    rc = main(["convert", str(plain.parent), "--out", str(out), "--json", "--cache-dir", str(tmp_path / "c")])
    rows = json.loads(capsys.readouterr().out)
    assert rc == 1  # some scene failed
    assert isinstance(rows, list) and len(rows) == 5
    ok = {r["scenario_id"]: r for r in rows if not r["error"]}
    assert set(ok) == {"uturn", "straight", "uturn-gz"}
    for row in ok.values():
        for key in batch.REPORT_KEYS:
            assert key in row
        assert row["accepted"], row["reasons"]
        assert (out / row["scenario_id"] / "net.net.xml").is_file()
    failed = sorted((r for r in rows if r["error"]), key=lambda r: r["source"])
    assert len(failed) == 2
    assert "CRC mismatch" in failed[0]["error"] and failed[0]["source"].endswith("a.tfrecord#1")
    assert "no scenario_id" in failed[1]["error"] and failed[1]["source"].endswith("a.tfrecord#2")

    import pandas as pd

    table = pd.read_parquet(out / "summary.parquet")
    assert sorted(table["status"]) == ["accepted"] * 3 + ["failed"] * 2
    assert not any(p.name.startswith(".") for p in out.iterdir())  # no temporaries left


@pytest.fixture()
def clean_shard(tmp_path):
    path = tmp_path / "clean.tfrecord"
    womd.write_scenarios(path, _scenes())
    return path


def test_scenario_ids_plot_and_table(clean_shard, tmp_path, capsys):
    plain = clean_shard
    out = tmp_path / "out"
    fig = tmp_path / "fig.png"
    rc = main(["convert", str(plain), "--scenario", "straight", "--out", str(out), "--plot", str(fig),
               "--cache-dir", str(tmp_path / "c"), "--quiet"])
    text = capsys.readouterr().out
    assert rc == 0
    assert "straight" in text and "accepted" in text and "1 scene(s): 1 accepted" in text
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (out / "uturn").exists()
    rc = main(["convert", str(plain), "--scenario", "nope", "--out", str(out), "--json",
               "--cache-dir", str(tmp_path / "c")])
    rows = json.loads(capsys.readouterr().out)
    assert rc == 1 and len(rows) == 1 and "no record with scenario id nope" in rows[0]["error"]


def test_replay_rows_in_the_summary(clean_shard, tmp_path, capsys):
    plain = clean_shard
    out = tmp_path / "out"
    rc = main(["convert", str(plain), "--scenario", "straight", "--out", str(out), "--replay", "--json",
               "--cache-dir", str(tmp_path / "c")])
    rows = json.loads(capsys.readouterr().out)
    assert rc == 0
    replay = rows[0]["replay"]
    assert replay["num_vehicles"] == 1 and replay["num_insertion_failures"] == 0
    assert replay["pos_err_max_m"] <= 0.3


def test_a_repeated_scenario_id_is_converted_once(tmp_path):
    path = tmp_path / "twice.tfrecord"
    womd.write_scenarios(path, [_scenes()[1], _scenes()[1]])
    tasks, failures = batch.list_tasks([path], tmp_path / "out")
    assert list(tasks) == ["straight"]
    assert len(failures) == 1 and "repeats" in failures[0]["error"]


def test_read_record_at_reads_plain_and_gzip_records(shards):
    plain, gz = shards
    for path in (plain, gz):
        for record in tfrecord.iter_records_resuming(path, []):
            assert tfrecord.read_record_at(str(path), record.index, record.offset).data == record.data
    with pytest.raises(tfrecord.RecordError, match="record 1"):
        tfrecord.read_record_at(str(plain), 1, 8 + 4 + len(womd.encode_scenario(_scenes()[0])) + 4)
