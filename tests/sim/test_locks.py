"""One lock rule for runs and sweeps: each refuses a directory the other is writing, naming the holder (command,
pid, start time), and a directory that holds the other's results, naming what is there; exit status 2, and the
directory keeps one layout."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim.cli import main
from tests.sim.sweep_helpers import hand_shard

ROOT = Path(__file__).resolve().parents[2]

DRIVER = """
import sys
import tests.sim.sweep_helpers  # registers test-slow
from sim.cli.main import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
"""


def _files(tmp_path: Path, method: str = "test-slow", plan_steps: int = 60) -> tuple[Path, Path, Path]:
    """A shard of 2 scenes, a run config and a sweep spec of ``method``."""
    shard = hand_shard(tmp_path / "s.tfrecord", n=2)
    config = tmp_path / "run.toml"
    config.write_text(f"methods = ['{method}']\n[open_loop]\nplan_steps = {plan_steps}\n")
    spec = tmp_path / "spec.toml"
    spec.write_text(f'name = "locks"\nmethods = ["{method}"]\n[scenes]\npaths = ["{shard}"]\n'
                    f'[config.open_loop]\nplan_steps = {plan_steps}\n[grid]\n"optimizer.w_risk" = [0.5, 2.0]\n')
    return shard, config, spec


def _run_args(shard: Path, config: Path, out: Path) -> list[str]:
    return ["run", "--quiet", "--scenes", str(shard), "--config", str(config), "--out", str(out)]


def _sweep_args(spec: Path, out: Path) -> list[str]:
    return ["sweep", str(spec), "--workers", "1", "--quiet", "--no-report", "--out", str(out)]


def _holder(tmp_path: Path, args: list[str], held: Path) -> subprocess.Popen:
    """``riskmap ARGS`` in a process of its own, once it holds its directory (``held`` exists)."""
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    process = subprocess.Popen([sys.executable, str(driver), *args], cwd=ROOT, env=env, text=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + 120
    while not held.exists():
        if process.poll() is not None:
            pytest.fail(f"the holder ended early ({process.returncode}): {process.stderr.read()[-2000:]}")
        if time.monotonic() > deadline:
            process.kill()
            pytest.fail("the holder did not start writing in 120 s")
        time.sleep(0.05)
    return process


def _stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        os.killpg(process.pid, 9)
    process.wait()


def _names(holder: subprocess.Popen, command: str, err: str) -> None:
    """``err`` refuses naming ``riskmap COMMAND``, the holder's pid and its start time."""
    assert re.search(rf"is in use by riskmap {command}, pid {holder.pid} on \S+, started \d{{4}}-\d\d-\d\dT", err), err


def test_a_sweep_into_a_running_runs_directory_is_refused_naming_the_run(tmp_path, capsys) -> None:
    shard, config, spec = _files(tmp_path)
    out = tmp_path / "out"
    holder = _holder(tmp_path, _run_args(shard, config, out), out / "manifest.json")
    try:
        assert main(_sweep_args(spec, out)) == 2
        _names(holder, "run", capsys.readouterr().err)
        assert holder.poll() is None  # refused while the run was writing
    finally:
        _stop(holder)
    assert not (out / "sweep.json").exists() and not (out / "points").exists()  # one layout


def test_a_run_into_a_running_sweeps_directory_is_refused_naming_the_sweep(tmp_path, capsys) -> None:
    shard, config, spec = _files(tmp_path)
    out = tmp_path / "out"
    holder = _holder(tmp_path, _sweep_args(spec, out), out / "sweep.json")
    try:
        assert main(_run_args(shard, config, out)) == 2
        _names(holder, "sweep", capsys.readouterr().err)
        assert holder.poll() is None
    finally:
        _stop(holder)
    assert not (out / "manifest.json").exists() and not (out / "episodes").exists()


def test_a_finished_sweep_and_a_finished_run_refuse_each_other_naming_what_is_there(tmp_path, capsys) -> None:
    shard, config, spec = _files(tmp_path, method="noap", plan_steps=5)
    run_dir, sweep_dir = tmp_path / "run", tmp_path / "sweep"
    assert main(_run_args(shard, config, run_dir)) == 0
    assert main(_sweep_args(spec, sweep_dir)) == 0
    capsys.readouterr()
    assert main(_sweep_args(spec, run_dir)) == 2
    assert f"{run_dir} holds a run (manifest.json, 2 episode file(s))" in capsys.readouterr().err
    assert main(_run_args(shard, config, sweep_dir)) == 2
    assert f"{sweep_dir} holds a sweep (sweep.json, 2 point folder(s))" in capsys.readouterr().err
    assert not (run_dir / "sweep.json").exists() and not (sweep_dir / "manifest.json").exists()
    # each resumes in its own directory, as before
    assert main(_run_args(shard, config, run_dir)) == 0
    assert main(_sweep_args(spec, sweep_dir)) == 0
