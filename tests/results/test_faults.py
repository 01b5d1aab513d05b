"""Faults with a path: I/O errors name their file, a killed writer's temporaries are removed on the next run,
a run that reads no scene leaves no directory, and a run directory is locked while a run writes it."""

from __future__ import annotations

import os
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from results.store import ResultStore, RunLockedError, RunManifest
from scenarios.womd import write_scenarios
from sim.config import OpenLoopConfig, RunConfig
from sim.engine.runner import run
from tests.sim.test_open_loop import _scene, _track

ROOT = Path(__file__).resolve().parents[2]
CONFIG = RunConfig(open_loop=OpenLoopConfig(plan_steps=5))


def _shard(tmp_path: Path) -> Path:
    path = tmp_path / "scenes.tfrecord"
    write_scenarios(path, [_scene([_track(0.0, 0.0, 8.0, 0.0), _track(70.0, 0.0, 1.0, 0.0)], scenario_id=f"s{i}")
                           for i in range(2)])
    return path


def test_a_killed_writer_s_temporaries_are_removed_on_the_next_run(tmp_path) -> None:
    shard, out = _shard(tmp_path), tmp_path / "run"
    run([str(shard)], out, CONFIG, progress=False)
    leftovers = [out / "episodes" / ".s0__noap__open_loop__s0.parquet.999.tmp",
                 out / "steps" / ".s1__noap__open_loop__s0.parquet.4242.tmp", out / ".manifest.json.77.tmp"]
    for path in leftovers:
        path.write_bytes(b"PAR1 cut short")
    run([str(shard)], out, CONFIG, progress=False)
    assert not any(path.exists() for path in leftovers)
    assert sorted(p.name for p in (out / "episodes").iterdir()) == [
        "s0__noap__open_loop__s0.parquet", "s1__noap__open_loop__s0.parquet"]


def test_a_run_that_reads_no_scene_leaves_no_directory(tmp_path) -> None:
    empty = tmp_path / "empty.tfrecord"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="no readable scene"):
        run([str(empty)], tmp_path / "run", CONFIG, progress=False)
    assert not (tmp_path / "run").exists()


HOLDER = """
import sys, time
from results.store import ResultStore, RunManifest
store = ResultStore(sys.argv[1])
store.open(RunManifest.create({}, {}, (0,)))
print("locked", flush=True)
time.sleep(60)
"""


def test_a_second_run_on_a_locked_directory_is_refused_naming_the_holder(tmp_path) -> None:
    out = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(out)], cwd=ROOT, stdout=subprocess.PIPE,
                              text=True, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(RunLockedError, match=rf"{out} is in use by riskmap run, pid {holder.pid} on \S+, started "):
            ResultStore(out).open(RunManifest.create({}, {}, (0,)))
    finally:
        holder.kill()
        holder.wait()
    store = ResultStore(out)  # the kernel released the dead holder's lock: no stale lock to clean
    store.open(RunManifest.create({}, {}, (0,)))
    store.close()


def test_the_lock_is_held_during_a_run_and_released_after(tmp_path) -> None:
    shard, out = _shard(tmp_path), tmp_path / "run"
    run([str(shard)], out, CONFIG, progress=False)
    with ResultStore(out) as store:  # released: a new writer may open it
        store.open(RunManifest.create(CONFIG.to_dict(), {}, (0,)))
        assert (out / ".lock").read_text().startswith(f"riskmap run, pid {os.getpid()} ")


@pytest.fixture()
def full_disk(tmp_path):
    """A 128 KiB tmpfs (needs root and mount(8)); skips where the machine does not allow it."""
    mount_point = tmp_path / f"tmpfs-{uuid.uuid4().hex[:6]}"
    mount_point.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=128k", "tmpfs", str(mount_point)],
                          capture_output=True, text=True, check=False)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip() or done.returncode}")
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", str(mount_point)], check=False)


def test_a_full_disk_names_the_file_and_leaves_no_temporary(full_disk) -> None:
    import numpy as np

    (full_disk / "filler").write_bytes(b"\0" * (120 << 10))
    store = ResultStore(full_disk / "run")
    try:
        store.open(RunManifest.create({"x": 1}, {}, (0,)))
    except OSError as error:  # the manifest itself did not fit: named
        assert "manifest.json" in str(error) and "No space left" in str(error)
        return
    try:
        row = {"scenario_id": "s", "method": "noap", "protocol": "open_loop", "seed": 0, "status": "ok"}
        with pytest.raises(OSError, match=r"cannot write .*steps/s__noap__open_loop__s0\.parquet: No space left"):
            store.write_episode(row, {"step": np.arange(100_000), "x": np.random.default_rng(0).random(100_000)})
        assert not list((full_disk / "run").rglob("*.tmp"))
    finally:
        store.close()


def test_report_paired_on_a_run_without_episodes_says_so(tmp_path, capsys) -> None:
    from sim.cli import EXIT_ERROR, main

    with ResultStore(tmp_path / "run") as store:  # a run killed before its first episode
        store.open(RunManifest.create({}, {}, (0,)))
    assert main(["report", "paired", str(tmp_path / "run")]) == EXIT_ERROR
    assert "the run has no episode yet" in capsys.readouterr().err
