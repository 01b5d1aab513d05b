"""No orphans: when a run's parent process dies by any signal, its workers, the forkserver and the resource
tracker exit within 2 s and none writes after the parent is gone; SIGTERM behaves like SIGINT. The same holds for
the local Ray a sweep on ``--engine ray`` starts: every process of it dies with the sweep's driver."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import results
from scenarios.womd import write_scenarios
from tests.sim.test_open_loop import _scene, _track

ROOT = Path(__file__).resolve().parents[2]


DRIVER = """
import sys
from sim.engine.executor import ProcessExecutor
from tests.sim.orphan_task import write_ticks

if __name__ == "__main__":
    for key, result in ProcessExecutor(2).imap(write_ticks, ((i, f"{sys.argv[1]}/{i}.txt") for i in range(4))):
        print(key, result, flush=True)
"""


def _children() -> dict[int, int]:
    """pid -> parent pid of every process (from /proc)."""
    parents = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            fields = stat[stat.rindex(")") + 2:].split()
            if fields[0] != "Z":  # a zombie has exited
                parents[int(entry.name)] = int(fields[1])
    return parents


def _descendants(pid: int) -> set[int]:
    parents = _children()
    found, frontier = set(), {pid}
    while frontier:
        frontier = {child for child, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


def _alive(pids: set[int]) -> set[int]:
    return pids & set(_children())


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}


def _wait_for(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.05)


pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")


@pytest.mark.parametrize("signum", [signal.SIGKILL, pytest.param(signal.SIGTERM, marks=pytest.mark.slow)])
def test_workers_die_within_2_s_of_their_parent_and_write_nothing_after(tmp_path, signum) -> None:
    parent = subprocess.Popen([sys.executable, "-c", DRIVER, str(tmp_path)], cwd=ROOT, env=_env(),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        files = [tmp_path / "0.txt", tmp_path / "1.txt"]
        _wait_for(lambda: all(f.is_file() and f.stat().st_size > 20 for f in files), 60, "both workers writing")
        family = _descendants(parent.pid)
        assert len(family) >= 3, family  # the forkserver, its 2 workers (and the resource tracker)
        parent.send_signal(signum)
        parent.wait(timeout=10)
        killed_at = time.monotonic()
        _wait_for(lambda: not _alive(family), 2.0, f"no survivor of {sorted(family)}")
        sizes = [f.stat().st_size for f in files]
        time.sleep(max(0.0, killed_at + 0.5 - time.monotonic()))
        assert [f.stat().st_size for f in files] == sizes  # nothing written after they were gone
    finally:
        if parent.poll() is None:
            parent.kill()


def _run_command(tmp_path) -> list[str]:
    scenes = [_scene([_track(0.0, 0.0, 6.0 + i, 0.0), _track(60.0, 0.0, 1.0, 0.0)], scenario_id=f"hand-{i}")
              for i in range(8)]
    shard = tmp_path / "scenes.tfrecord"
    write_scenarios(shard, scenes)
    config = tmp_path / "run.toml"
    config.write_text("methods = ['noap']\n[open_loop]\nplan_steps = 60\n")
    return [sys.executable, "-m", "sim.cli", "run", "--quiet", "--workers", "2", "--scenes", str(shard),
            "--config", str(config), "--out", str(tmp_path / "run")]


def test_a_sigkilled_two_worker_run_leaves_no_child_alive_5_s_later(tmp_path) -> None:
    parent = subprocess.Popen(_run_command(tmp_path), cwd=ROOT, env=_env(),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        family: set[int] = set()

        def workers_up() -> bool:
            family.update(_descendants(parent.pid))
            return len(family) >= 4  # resource tracker, forkserver, 2 workers
        _wait_for(workers_up, 120, "the run's 2 workers")
        parent.kill()
        parent.wait(timeout=10)
        time.sleep(5.0)
        assert not _alive(family)
    finally:
        if parent.poll() is None:
            parent.kill()


def test_sigterm_keeps_finished_episodes_with_one_line_and_exit_143(tmp_path) -> None:
    parent = subprocess.Popen(_run_command(tmp_path), cwd=ROOT, env=_env(), text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        episodes = tmp_path / "run" / "episodes"
        _wait_for(lambda: episodes.is_dir() and any(episodes.glob("*.parquet")), 180, "a finished episode")
        family = _descendants(parent.pid)
        parent.terminate()
        _, err = parent.communicate(timeout=10)
        assert parent.returncode == 143
        assert err.strip().splitlines()[-1].startswith("riskmap: terminated (SIGTERM)")
        _wait_for(lambda: not _alive(family), 2.0, "no survivor")
        kept = results.load(tmp_path / "run")
        assert 1 <= len(kept) < 8 and (kept["status"] == "ok").all()
    finally:
        if parent.poll() is None:
            parent.kill()


# --------------------------------------------------------------------------------------------
# Ray: the local Ray a sweep starts dies with the sweep's driver
# --------------------------------------------------------------------------------------------

RAY_DRIVER = """
import sys
import tests.sim.sweep_helpers  # registers test-slow
from sim.cli.main import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
"""


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _ray_sweep(tmp_path) -> tuple[subprocess.Popen, set[int], dict[int, str]]:
    """A ``riskmap sweep --engine ray`` of 6 slow episodes, once it has written one; its processes by pid."""
    try:
        import ray  # noqa: F401
    except ImportError:
        if os.environ.get("RISKMAP_CI"):
            pytest.fail("Ray is not installed, but CI installs the ray extra")
        pytest.skip('Ray is not installed (pip install -e ".[ray]")')
    from tests.sim.sweep_helpers import hand_shard

    shard = hand_shard(tmp_path / "s.tfrecord", n=3)
    spec = tmp_path / "spec.toml"
    spec.write_text(f'name = "orphans"\nmethods = ["test-slow"]\n[scenes]\npaths = ["{shard}"]\n'
                    '[config.open_loop]\nplan_steps = 40\n[grid]\n"optimizer.w_risk" = [0.5, 2.0]\n')
    driver = tmp_path / "driver.py"
    driver.write_text(RAY_DRIVER)
    out = tmp_path / "out"
    parent = subprocess.Popen([sys.executable, str(driver), "sweep", str(spec), "--engine", "ray", "--workers", "2",
                               "--quiet", "--no-report", "--out", str(out)], cwd=ROOT, env=_env(), text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    family: set[int] = set()
    names: dict[int, str] = {}

    def one_episode_done() -> bool:
        family.update(_descendants(parent.pid))
        names.update({pid: name for pid in family if (name := _cmdline(pid))})  # Ray renames its processes
        if parent.poll() is not None:
            raise AssertionError(f"the sweep ended early ({parent.returncode}): {parent.stderr.read()[-2000:]}")
        return any(out.glob("points/*/episodes/*.parquet"))
    try:
        _wait_for(one_episode_done, 240, "a finished episode")
        one_episode_done()
    except BaseException:
        parent.kill()
        raise
    assert any("raylet" in n for n in names.values()) and any("ray::" in n for n in names.values()), names
    return parent, family, names


def _guard_dirs(names: dict[int, str]) -> list[Path]:
    """The working directory of each guard (``sim.engine.guard``) among ``names``."""
    return [Path(n.split("sim.engine.guard", 1)[1].split()[1]) for n in names.values() if "sim.engine.guard" in n]


@pytest.mark.ray
def test_after_sigkill_of_a_ray_sweeps_driver_no_ray_process_it_started_is_alive_10_s_later(tmp_path) -> None:
    parent, family, names = _ray_sweep(tmp_path)
    parent.kill()
    parent.wait(timeout=10)
    try:
        _wait_for(lambda: not _alive(family), 10.0, "no survivor")
    except AssertionError:
        raise AssertionError(f"alive 10 s after the driver: {[names[p][:60] for p in _alive(family)]}") from None
    (workdir,) = _guard_dirs(names)  # the local Ray ran under one guard, whose directory went with it
    assert workdir.name.startswith("riskmap-ray-") and not workdir.exists()


@pytest.mark.ray
def test_sigterm_of_a_ray_sweep_exits_143_keeping_finished_episodes_and_no_ray_process(tmp_path) -> None:
    parent, family, names = _ray_sweep(tmp_path)
    try:
        parent.terminate()
        _, err = parent.communicate(timeout=60)
    finally:
        if parent.poll() is None:
            parent.kill()
    assert parent.returncode == 143, err[-3000:]
    assert err.strip().splitlines()[-1].startswith("riskmap: terminated (SIGTERM); finished work is kept"), err[-3000:]
    _wait_for(lambda: not _alive(family), 2.0, "no survivor")
    assert not any(d.exists() for d in _guard_dirs(names))
    kept = results.load_sweep(tmp_path / "out")
    assert 1 <= len(kept) < 6 and (kept["status"] == "ok").all()
