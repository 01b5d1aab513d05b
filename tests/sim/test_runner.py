"""Runs over scenes: every episode a row, resumable without losing or duplicating rows, traceable."""

from __future__ import annotations

import numpy as np

import results
from results.store import ResultStore
from scenarios.womd import write_scenarios
from sim.config import OpenLoopConfig, RunConfig, run_hidden
from sim.engine.runner import run, scenario_hash
from sim.planning.methods import register_planner
from sim.planning.methods.noap import NoapPlanner
from tests.sim.test_open_loop import _scene, _track


def _shard(tmp_path):
    scenes = [_scene([_track(0.0, 0.0, 8.0 + i, 0.0), _track(70.0, 0.0, 1.0, 0.0)], scenario_id=f"hand-{i}")
              for i in range(3)]
    scenes.append(_scene([_track(0.0, 0.0, 0.0, 0.0)], scenario_id="hand-parked"))  # no ego: a failed row
    path = tmp_path / "scenes.tfrecord"
    write_scenarios(path, scenes)
    return path, scenes


def test_every_episode_is_a_traceable_row_and_failures_do_not_stop_the_run(tmp_path) -> None:
    path, scenes = _shard(tmp_path)
    config = RunConfig(seeds=(0, 1), open_loop=OpenLoopConfig(plan_steps=20),
                       hidden=run_hidden(generator="rule", min_placed=0))  # hand scenes hide no lane
    frame = run([str(path)], tmp_path / "run", config, progress=False)
    assert len(frame) == 8
    failed = frame[frame["status"] == "failed"]
    assert set(failed["scenario_id"]) == {"hand-parked"} and failed["error"].str.contains("no vehicle").all()
    ok = frame[frame["status"] == "ok"]
    assert ok["ttc_min_s"].notna().all() and (ok["num_steps"] == 21).all()
    manifest = ResultStore(tmp_path / "run").manifest()
    assert (frame["config_hash"] == config.hash).all() and manifest.config_hash == config.hash
    assert (frame["code_version"] == manifest.code_version).all()
    hashes = {s.scenario_id: scenario_hash(s) for s in scenes}
    assert all(frame["scenario_hash"] == frame["scenario_id"].map(hashes))
    assert manifest.scenario_hashes == hashes and manifest.seeds == (0, 1)


def test_a_killed_run_resumes_without_losing_or_duplicating_rows(tmp_path) -> None:
    path, _ = _shard(tmp_path)
    config = RunConfig(open_loop=OpenLoopConfig(plan_steps=20))
    first = run([str(path)], tmp_path / "run", config, progress=False)
    episodes = tmp_path / "run" / "episodes"
    # A kill: one episode never finished (its file is missing) and a writer left a half temporary.
    victim = sorted(episodes.glob("*.parquet"))[1]
    victim.unlink()
    (episodes / f".{victim.name}.999.tmp").write_bytes(b"PAR1 cut")
    resumed = run([str(path)], tmp_path / "run", config, progress=False)
    assert len(resumed) == len(first) == 4
    columns = ["scenario_id", "method", "seed", "status", "ttc_min_s", "risk_score", "critical_moments"]
    a = first[columns].reset_index(drop=True)
    b = resumed[columns].reset_index(drop=True)
    assert a.equals(b)
    assert len(results.load_steps(tmp_path / "run").groupby(["scenario_id", "seed"])) == 3
    assert np.isfinite(resumed.loc[resumed["status"] == "ok", "risk_score"]).all()


def test_retry_failed_reruns_only_the_failed_rows(tmp_path) -> None:
    path, _ = _shard(tmp_path)
    config = RunConfig(open_loop=OpenLoopConfig(plan_steps=10))
    first = run([str(path)], tmp_path / "run", config, progress=False)
    again = run([str(path)], tmp_path / "run", config, progress=False, retry_failed=True)
    assert len(again) == len(first) == 4
    before = first.set_index("scenario_id")["wall_time_s"]
    after = again.set_index("scenario_id")["wall_time_s"]
    assert (after.drop("hand-parked") == before.drop("hand-parked")).all()  # ok rows untouched
    assert again.set_index("scenario_id").loc["hand-parked", "status"] == "failed"


def test_worker_processes_give_the_same_rows_as_one_process(tmp_path) -> None:
    path, _ = _shard(tmp_path)
    config = RunConfig(seeds=(0, 1), open_loop=OpenLoopConfig(plan_steps=15),
                       hidden=run_hidden(generator="rule", min_placed=0))  # the seed draws hidden agents
    alone = run([str(path)], tmp_path / "one", config, progress=False, workers=1)
    pooled = run([str(path)], tmp_path / "two", config, progress=False, workers=2)
    columns = [c for c in alone.columns if c not in ("wall_time_s", "solve_time_median_ms", "traceback")]
    assert alone[columns].equals(pooled[columns])
    steps_alone = results.load_steps(tmp_path / "one").drop(columns="solve_time_ms")
    steps_pooled = results.load_steps(tmp_path / "two").drop(columns="solve_time_ms")
    sort = ["scenario_id", "seed", "t_s"]
    assert steps_alone.sort_values(sort).reset_index(drop=True).equals(
        steps_pooled.sort_values(sort).reset_index(drop=True))


@register_planner("test-dies-on-hand-1")
class _DiesOnHand1(NoapPlanner):
    """NOAP, except that it kills its process on scene hand-1 (as SIGKILL or a segfault would)."""

    def _plan(self, planner_input):
        if planner_input.scenario_id == "hand-1":
            import os

            os._exit(3)
        return super()._plan(planner_input)


def test_a_dying_worker_costs_one_failed_row_and_the_rest_is_written(tmp_path) -> None:
    path, _ = _shard(tmp_path)
    config = RunConfig(methods=("test-dies-on-hand-1",), open_loop=OpenLoopConfig(plan_steps=10))
    frame = run([str(path)], tmp_path / "run", config, progress=False, workers=2).set_index("scenario_id")
    assert len(frame) == 4
    assert frame.loc["hand-1", "status"] == "failed" and "died" in frame.loc["hand-1", "error"]
    assert (frame.drop(["hand-1", "hand-parked"])["status"] == "ok").all()


@register_planner("test-sigterm-on-hand-1")
class _SigtermOnHand1(NoapPlanner):
    """NOAP, except that a SIGTERM reaches its own process while it plans scene hand-1."""

    def _plan(self, planner_input):
        if planner_input.scenario_id == "hand-1":
            import os
            import signal

            os.kill(os.getpid(), signal.SIGTERM)
        return super()._plan(planner_input)


def test_a_sigterm_inside_an_episode_stops_the_run_and_is_not_recorded_as_a_failure(tmp_path, capsys) -> None:
    from sim.cli import main

    path, _ = _shard(tmp_path)
    config = tmp_path / "run.toml"
    config.write_text("methods = ['test-sigterm-on-hand-1']\n[open_loop]\nplan_steps = 10\n")
    code = main(["run", "--quiet", "--workers", "1", "--scenes", str(path), "--config", str(config),
                 "--out", str(tmp_path / "run")])
    assert code == 143
    assert "terminated (SIGTERM)" in capsys.readouterr().err
    kept = results.load(tmp_path / "run")
    assert "hand-1" not in set(kept["scenario_id"])  # neither a failed row nor a finished one: it reruns
    assert (kept["status"] == "ok").all()
