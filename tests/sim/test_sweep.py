"""Sweeps: the spec refuses what it cannot run, points have stable ids, a killed sweep resumes, engines agree."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

import results
from sim.cli import main
from sim.engine import sweep
from tests.sim.sweep_helpers import hand_shard

ROOT = Path(__file__).resolve().parents[2]
IN_CI = bool(os.environ.get("RISKMAP_CI"))  # set by .ci/run: what is skipped here is a failure there


def _spec(shard: Path, **extra) -> dict:
    data = {"name": "tiny", "methods": ["noap"], "scenes": {"paths": [str(shard)]},
            "config": {"open_loop": {"plan_steps": 10}}, "grid": {"optimizer": {"w_risk": [0.5, 2.0]}}}
    data.update(extra)
    return data


# --------------------------------------------------------------------------------------------
# the spec and its points
# --------------------------------------------------------------------------------------------


def test_unknown_keys_and_wrong_types_are_refused_by_name(tmp_path) -> None:
    shard = hand_shard(tmp_path / "s.tfrecord")
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['grdi'\]"):
        sweep.spec_from_dict(_spec(shard, grdi={}))
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['shards'\]"):
        sweep.spec_from_dict(_spec(shard, scenes={"shards": ["x"]}))
    with pytest.raises(ValueError, match=r"no key 'fov.rang_m'.*range_m"):
        sweep.spec_from_dict(_spec(shard, grid={"fov": {"rang_m": [30.0]}}))
    with pytest.raises(ValueError, match=r"fov.range_m.*expected a number, got str"):
        sweep.spec_from_dict(_spec(shard, grid={"fov.range_m": ["far"]}))
    with pytest.raises(ValueError, match=r"FovConfig.range_m = -?[0-9.]+ is outside its range"):
        sweep.spec_from_dict(_spec(shard, grid={"fov.range_m": [-1.0]}))
    with pytest.raises(ValueError, match=r"methods is a list of the spec"):
        sweep.spec_from_dict(_spec(shard, grid={"methods": [["noap"]]}))
    with pytest.raises(ValueError, match=r"scene-build knob needs scenes to build"):
        sweep.spec_from_dict(_spec(shard, grid={"corpus.demand.flow_vph_per_lane": [[100.0, 200.0]]}))
    with pytest.raises(ValueError, match=r"is a table of RunConfig"):
        sweep.spec_from_dict(_spec(shard, grid={"fov": [1]}))


def test_every_field_is_a_knob_also_one_the_hash_leaves_out_at_its_default(tmp_path) -> None:
    """A config's hashed form leaves out fields at the values that reproduce older configs (``RunConfig.to_dict``);
    a knob may still set them, and each point's config holds the value."""
    shard = hand_shard(tmp_path / "s.tfrecord")
    spec = sweep.spec_from_dict(_spec(shard, config={"hidden": {"generator": "rule"}},
                                      grid={"hidden.futures": [1, 2], "hidden.horizon_s": [4.0],
                                            "optimizer.risk_cost": ["speed"]}))
    made = sweep.points(spec)
    assert sorted(p.config.hidden.futures for p in made) == [1, 2]
    assert {p.config.hidden.horizon_s for p in made} == {4.0}
    assert {p.config.optimizer.risk_cost for p in made} == {"speed"}
    assert len({p.config.hash for p in made}) == 2


def test_point_ids_are_stable_and_follow_the_values_only(tmp_path) -> None:
    assert sweep.point_id([("a.x", 1.0), ("b", [1, 2])]) == sweep.point_id([("b", [1, 2]), ("a.x", 1.0)])
    assert sweep.point_id([("a.x", 1.0)]) != sweep.point_id([("a.x", 2.0)])
    shard = hand_shard(tmp_path / "s.tfrecord")
    spec = sweep.spec_from_dict(_spec(shard, grid={"optimizer.w_risk": [0.5, 2.0], "fov.range_m": [40, 50]}))
    ids = [p.point_id for p in sweep.points(spec)]
    assert len(set(ids)) == 4 and ids == [p.point_id for p in sweep.points(spec)]
    point = sweep.points(spec)[0]
    assert point.config.optimizer.w_risk == 0.5 and point.config.fov.range_m == 40.0  # TOML ints -> floats
    assert point.point_id == sweep.point_id([("optimizer.w_risk", 0.5), ("fov.range_m", 40.0)])


def test_a_latin_hypercube_puts_one_point_in_every_stratum_of_every_knob(tmp_path) -> None:
    shard = hand_shard(tmp_path / "s.tfrecord")
    spec = sweep.spec_from_dict(_spec(shard, grid={"optimizer.w_risk": {"low": 0.0, "high": 8.0},
                                                   "fov.range_m": {"low": 40.0, "high": 60.0}},
                                      design={"kind": "lhs", "samples": 8, "seed": 3}))
    values = np.array([[dict(p.knobs)["optimizer.w_risk"], dict(p.knobs)["fov.range_m"]] for p in sweep.points(spec)])
    assert values.shape == (8, 2)
    for column, (low, high) in enumerate([(0.0, 8.0), (40.0, 60.0)]):
        strata = np.floor((values[:, column] - low) / (high - low) * 8).astype(int)
        assert sorted(strata) == list(range(8))
    again = sweep.spec_from_dict(_spec(shard, grid={"optimizer.w_risk": {"low": 0.0, "high": 8.0},
                                                    "fov.range_m": {"low": 40.0, "high": 60.0}},
                                       design={"kind": "lhs", "samples": 8, "seed": 3}))
    assert [p.point_id for p in sweep.points(again)] == [p.point_id for p in sweep.points(spec)]
    with pytest.raises(ValueError, match="needs a random or lhs design"):
        sweep.spec_from_dict(_spec(shard, grid={"optimizer.w_risk": {"low": 0.0, "high": 8.0}}))


@pytest.mark.torch
def test_a_knob_a_method_cannot_take_is_refused_before_anything_runs(tmp_path) -> None:
    shard = hand_shard(tmp_path / "s.tfrecord")
    spec = sweep.spec_from_dict(_spec(shard, methods=["noap", "ours"], grid={"fov.range_m": [30.0, 50.0]}))
    problems = sweep.check_methods(sweep.points(spec))
    assert len(problems) == 1
    assert "method 'ours' cannot take fov.range_m = 30" in problems[0] and "trained for a sensor" in problems[0]
    with pytest.raises(ValueError, match="refused before running"):
        sweep.run_sweep(spec, tmp_path / "out", progress=False)
    assert not (tmp_path / "out" / "points").exists()


def test_dry_run_prints_every_point_and_the_episode_count(tmp_path, capsys) -> None:
    shard = hand_shard(tmp_path / "s.tfrecord", n=3)
    spec_path = tmp_path / "spec.toml"
    spec_path.write_text(f'name = "dry"\nmethods = ["noap"]\n[scenes]\npaths = ["{shard}"]\n'
                         '[grid]\noptimizer.w_risk = [0.5, 2, 8]\n')
    assert main(["sweep", str(spec_path), "--dry-run", "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "3 point(s), 9 episode(s)" in out and out.count("optimizer.w_risk=") == 3
    assert not (tmp_path / "out").exists()


def test_the_builtin_spec_and_the_example_spec_parse() -> None:
    spec = sweep.load_spec(None)
    assert spec.scenes.build is not None and spec.scenes.build.n == 12  # it builds only the scenes it uses
    assert set(spec.base.protocols) == {"open_loop", "closed_loop"}
    assert len(spec.knobs) == 1 and len(spec.base.methods) == 6 and "full-obs" in spec.base.methods
    example = sweep.load_spec(ROOT / "examples" / "sweep.toml")
    assert example.knobs


# --------------------------------------------------------------------------------------------
# running, resuming, failing
# --------------------------------------------------------------------------------------------


def test_failures_are_rows_listed_by_point_and_the_exit_status_says_so(tmp_path, capsys) -> None:
    shard = hand_shard(tmp_path / "s.tfrecord", n=1, parked=True)
    spec_path = tmp_path / "spec.toml"
    spec_path.write_text(f'methods = ["noap"]\n[scenes]\npaths = ["{shard}"]\n[config.open_loop]\nplan_steps = 5\n'
                         '[grid]\n"optimizer.w_risk" = [0.5, 2.0]\n')
    out = tmp_path / "out"
    assert main(["sweep", str(spec_path), "--out", str(out), "--workers", "1", "--quiet", "--no-report"]) == 1
    text = capsys.readouterr().out
    assert "2 ok and 2 failed" in text and text.count("hand-parked__noap__open_loop__s0") == 2
    rows = results.load_sweep(out)
    assert len(rows) == 4 and set(rows["knob.optimizer.w_risk"]) == {0.5, 2.0}
    assert rows.groupby("point_id").size().tolist() == [2, 2]
    # every point counts what each learned model has seen of its scenes, as riskmap run does
    from sim.engine.overlap import shipped_checkpoints

    manifests = sorted((out / sweep.POINTS_DIR).glob("*/manifest.json"))
    assert len(manifests) == 2
    for manifest in manifests:
        overlap = json.loads(manifest.read_text())["model_overlap"]
        assert len(overlap) == len(shipped_checkpoints())
        assert all(entry["scenes_known"] and entry["evaluation_scenes_seen"] == 0 for entry in overlap.values())
    # a rerun runs nothing and still reports the failures
    assert main(["sweep", str(spec_path), "--out", str(out), "--workers", "1", "--quiet", "--no-report"]) == 1
    assert "0 ok and 0 failed in this run, 4 finished earlier" in capsys.readouterr().out


_KILL_SCRIPT = """
import sys
import tests.sim.sweep_helpers  # registers test-slow
from sim.engine import sweep
spec = sweep.spec_from_dict({spec!r}, "kill test")
if __name__ == "__main__":
    sweep.run_sweep(spec, sys.argv[1], workers=1, progress=False)
"""


def test_a_sweep_killed_with_sigkill_resumes_without_losing_or_duplicating_rows(tmp_path) -> None:
    shard = hand_shard(tmp_path / "s.tfrecord", n=2)
    data = _spec(shard, methods=["test-slow"], config={"open_loop": {"plan_steps": 12}})
    script = tmp_path / "run_sweep.py"
    script.write_text(_KILL_SCRIPT.format(spec=data))
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    process = subprocess.Popen([sys.executable, str(script), str(out)], cwd=ROOT, env=env, start_new_session=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list(out.glob("points/*/episodes/*.parquet"))) < 1:
        if process.poll() is not None:
            pytest.fail(f"the sweep ended before it was killed: {process.stderr.read().decode()[-2000:]}")
        time.sleep(0.05)
    os.killpg(process.pid, signal.SIGKILL)  # the driver and its worker, mid-episode
    process.wait()
    before = len(list(out.glob("points/*/episodes/*.parquet")))
    assert 1 <= before < 4, "the kill must come mid-sweep"
    import tests.sim.sweep_helpers  # noqa: F401 (registers test-slow here too)

    spec = sweep.spec_from_dict(data, "kill test")
    resumed = sweep.run_sweep(spec, out, workers=1, progress=False)
    assert resumed.skipped == before and resumed.done == 4 - before and resumed.failed == 0
    rows = results.load_sweep(out)
    assert len(rows) == 4 and rows["sweep_key"].is_unique and (rows["status"] == "ok").all()
    clean = sweep.run_sweep(spec, tmp_path / "clean", workers=1, progress=False)
    assert clean.done == 4
    columns = [c for c in rows.columns if c not in sweep.TIMING_COLUMNS]
    assert rows[columns].equals(results.load_sweep(tmp_path / "clean")[columns])
    steps = [len(results.load_steps(d)) for d in sorted((out / "points").iterdir())]
    assert steps == [2 * 13, 2 * 13]  # every episode's steps once (12 plans + the start)


def test_an_episode_that_kills_its_worker_costs_its_own_row_not_its_chunks(tmp_path) -> None:
    """Episodes travel in chunks of one scene; when one kills its worker every time, the chunk runs again episode by
    episode, and only that episode becomes a failed row."""
    import tests.sim.sweep_helpers  # noqa: F401 (registers test-kills-scene)

    shard = hand_shard(tmp_path / "s.tfrecord", n=2)
    spec = sweep.spec_from_dict(_spec(shard, methods=["noap", "test-kills-scene"], grid={}, config={
        "open_loop": {"plan_steps": 5}, "method_configs": {"test-kills-scene": {"scene": "hand-1"}}}), "kills")
    tasks = [t for _, point in sweep.plan_episodes(spec, tmp_path / "out") for t in point]
    chunks = sweep.chunk_episodes(tasks, 1)
    assert [[(t.episode.scene.scenario_id, t.episode.method) for t in c.tasks] for c in chunks] == [
        [("hand-0", "noap"), ("hand-0", "test-kills-scene")], [("hand-1", "noap"), ("hand-1", "test-kills-scene")]]
    result = sweep.run_sweep(spec, tmp_path / "out", workers=1, progress=False)
    rows = results.load_sweep(tmp_path / "out")
    assert result.done == 3 and result.failed == 1 and len(rows) == 4 and rows["sweep_key"].is_unique
    (failed,) = rows[rows["status"] != "ok"].itertuples()
    assert (failed.scenario_id, failed.method) == ("hand-1", "test-kills-scene") and "died" in failed.error


def test_with_two_workers_the_last_chunks_go_out_episode_by_episode_closed_loop_first(tmp_path) -> None:
    """The tail of a sweep: a worker that finishes early takes a single episode instead of idling while the other
    runs a whole chunk; every episode goes out once, the earlier chunks unchanged."""
    shard = hand_shard(tmp_path / "s.tfrecord", n=4)
    spec = sweep.spec_from_dict(_spec(shard, methods=["noap", "full-obs"], grid={},
                                      protocols=["open_loop", "closed_loop"]), "tail")
    tasks = [t for _, point in sweep.plan_episodes(spec, tmp_path / "out") for t in point]
    one, two = sweep.chunk_episodes(tasks, 1), sweep.chunk_episodes(tasks, 2)
    assert [len(c.tasks) for c in one] == [4, 4, 4, 4]  # one worker: a chunk per scene, nothing to balance
    assert [len(c.tasks) for c in two] == [2] * 6 + [1] * 4  # 3 chunks per worker, then the last two split
    assert [t for c in two[:6] for t in c.tasks] == [t for c in one[:3] for t in c.tasks]
    tail = [c.tasks[0] for c in two[6:]]
    assert sorted(t.key for t in tail) == sorted(t.key for t in one[3].tasks)  # every episode once
    assert [(t.episode.protocol, t.episode.method) for t in tail] == [
        ("closed_loop", "noap"), ("closed_loop", "full-obs"), ("open_loop", "noap"), ("open_loop", "full-obs")]


def test_a_warmed_up_worker_holds_the_sweeps_planners_and_one_thread_before_its_first_task(tmp_path) -> None:
    """``warm_up`` builds the sweep's planners in the worker while the driver plans; the pool's workers run their
    numerical libraries on one thread each."""
    from sim.engine.executor import ProcessExecutor
    from tests.sim.sweep_helpers import worker_state

    spec = sweep.spec_from_dict(_spec(hand_shard(tmp_path / "s.tfrecord", n=1), methods=["noap", "full-obs"],
                                      grid={"optimizer.w_risk": [1.0, 2.0]}), "warm")
    warm = sweep.warm_up_for(spec)
    assert warm.modules == ()  # no learned model: no torch
    assert [(method, config.optimizer.w_risk) for method, config in warm.planners] == [
        ("noap", 1.0), ("full-obs", 1.0), ("noap", 2.0), ("full-obs", 2.0)]  # one per planner a worker keeps
    executor = ProcessExecutor(1)
    try:
        executor.warm_up(sweep.warm_worker, warm, wait=True)
        ((_, state),) = list(executor.imap(worker_state, [(0, None)]))
    finally:
        executor.close()
    assert state["planners"] == sorted(["noap", "full-obs"] * 2)
    assert state["first_row_modules"]  # the first row's Parquet encoding imports nothing inside the first chunk
    if "OMP_NUM_THREADS" not in os.environ and "OPENBLAS_NUM_THREADS" not in os.environ:
        assert state["threads"] == {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="counts threads in Linux's /proc")
def test_a_forked_worker_has_the_first_rows_modules_and_its_forkserver_one_thread() -> None:
    """The sweep pool's forkserver imports what an episode and its row need, pandas and pyarrow included (their first
    import cost a worker 0.4-0.6 s inside its first chunk), and stays one thread, since it forks every worker
    (pyarrow's jemalloc starts none: ``sim.engine.one_thread``)."""
    # a process of its own: this one's forkserver may have started with another preload (one per process)
    code = ("import json\nfrom sim.engine import sweep\nfrom tests.sim.sweep_helpers import worker_state\n"
            "if __name__ == '__main__':\n"
            "    executor = sweep.make_engine('local', 1)\n"
            "    ((_, state),) = list(executor.imap(worker_state, [(0, None)]))  # no warm-up: the worker as forked\n"
            "    executor.close()\n"
            "    print(json.dumps(state))\n")
    env = {k: v for k, v in os.environ.items() if k != "JE_ARROW_MALLOC_CONF"}  # as one_thread finds it unset
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    state = json.loads(done.stdout.splitlines()[-1])
    assert state["first_row_modules"] and state["parent_threads"] == 1


# --------------------------------------------------------------------------------------------
# Ray
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ray_session():
    """One local Ray for this module's tests (started by the test, two CPUs)."""
    try:
        import ray  # noqa: F401
    except ImportError:
        if IN_CI:
            pytest.fail("Ray is not installed, but CI installs the ray extra")
        pytest.skip('Ray is not installed (pip install -e ".[ray]")')
    from sim.engine.ray import RayExecutor

    executor = RayExecutor(2)
    executor.start()
    yield executor
    executor.close()


@pytest.mark.ray
def test_ray_and_the_local_pool_give_the_same_rows(tmp_path, ray_session) -> None:
    shard = hand_shard(tmp_path / "s.tfrecord", n=2)
    spec = sweep.spec_from_dict(_spec(shard, config={"open_loop": {"plan_steps": 15},
                                                     "hidden": {"generator": "rule", "min_placed": 0}}, seeds=[0]),
                                "equality")
    local = sweep.run_sweep(spec, tmp_path / "local", engine="local", workers=2, progress=False)
    on_ray = sweep.run_sweep(spec, tmp_path / "ray", engine="ray", workers=2, progress=False, executor=ray_session)
    assert local.done == on_ray.done == 4 and local.failed == on_ray.failed == 0
    a, b = results.load_sweep(tmp_path / "local"), results.load_sweep(tmp_path / "ray")
    columns = [c for c in a.columns if c not in sweep.TIMING_COLUMNS]
    assert list(a.columns) == list(b.columns) and a[columns].equals(b[columns])
    for pid in a["point_id"].unique():
        sa = results.load_steps(tmp_path / "local" / "points" / pid).drop(columns="solve_time_ms")
        sb = results.load_steps(tmp_path / "ray" / "points" / pid).drop(columns="solve_time_ms")
        order = ["scenario_id", "seed", "t_s"]
        assert sa.sort_values(order).reset_index(drop=True).equals(sb.sort_values(order).reset_index(drop=True))
    runs = json.loads((tmp_path / "ray" / "sweep.json").read_text())["runs"]
    assert runs[-1]["engine"] == "ray" and runs[-1]["done"] == 4


@pytest.mark.ray
@pytest.mark.sumo
def test_on_ray_the_closed_loops_files_come_back_to_the_drivers_run_directory(tmp_path, ray_session) -> None:
    """Ray workers need not share the driver's disk: each writes the closed loop's files (FCD, replay config,
    network, arrays) in a directory of its own and ships them back, and the driver writes them where a local
    run puts them. The files are the same but for the paths and the time SUMO writes into the FCD's header
    comment."""
    shard = hand_shard(tmp_path / "s.tfrecord", n=1)
    spec = sweep.spec_from_dict(_spec(shard, protocols=["closed"], config={"closed_loop": {"max_steps": 30}},
                                      grid={"optimizer": {"w_risk": [2.0]}}), "files")
    local = sweep.run_sweep(spec, tmp_path / "local", engine="local", workers=1, progress=False)
    on_ray = sweep.run_sweep(spec, tmp_path / "ray", engine="ray", workers=2, progress=False, executor=ray_session)
    assert local.done == on_ray.done == 1 and local.failed == on_ray.failed == 0

    def files(root: Path) -> dict[str, bytes]:
        found = {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}
        header = (b"/tmp", b"generated on", str(root).encode())  # SUMO's comment: where and when it ran
        return {name: b"".join(line for line in data.splitlines(keepends=True) if not any(h in line for h in header))
                for name, data in found.items()}

    (point,) = [p.name for p in (tmp_path / "ray" / sweep.POINTS_DIR).iterdir()]
    ours, theirs = (files(tmp_path / run / sweep.POINTS_DIR / point / "sumo") for run in ("local", "ray"))
    assert {"fcd.xml", "replay.sumocfg", "episode.npz", "net/net.net.xml"} <= {n.split("/", 1)[1] for n in ours}
    assert set(ours) == set(theirs)
    assert [name for name in ours if not name.endswith(".npz") and ours[name] != theirs[name]] == []
    # the Ray worker wrote them in its own directory (SUMO's header says where), not in the run directory
    fcd = next((tmp_path / "ray" / sweep.POINTS_DIR / point / "sumo").rglob("fcd.xml")).read_bytes()
    assert b"riskmap-outputs-" in fcd and str(tmp_path).encode() not in fcd


@pytest.mark.ray
def test_a_killed_ray_worker_is_retried_or_becomes_a_failed_row(tmp_path, ray_session) -> None:
    from sim.engine.ray import RayExecutor

    shard = hand_shard(tmp_path / "s.tfrecord", n=1)
    marker = tmp_path / "killed-once"
    data = _spec(shard, methods=["test-dies-once"], grid={},
                 config={"open_loop": {"plan_steps": 5}, "method_configs": {"test-dies-once": {"marker": str(marker)}}})
    import tests.sim.sweep_helpers  # noqa: F401 (registers test-dies-once)

    spec = sweep.spec_from_dict(data, "ray kill")
    retried = sweep.run_sweep(spec, tmp_path / "retried", engine="ray", progress=False, executor=ray_session)
    assert marker.is_file(), "the first attempt must have killed its worker"
    assert retried.done == 1 and retried.failed == 0
    assert (results.load_sweep(tmp_path / "retried")["status"] == "ok").all()
    marker.unlink()
    no_retry = RayExecutor(2, max_retries=0)  # joins the running Ray
    failed = sweep.run_sweep(spec, tmp_path / "failed", engine="ray", progress=False, executor=no_retry)
    row = results.load_sweep(tmp_path / "failed").iloc[0]
    assert failed.failed == 1 and row["status"] == "failed" and "Ray worker died" in row["error"]
    assert failed.failures[0][1] == "hand-0__test-dies-once__open_loop__s0"


# --------------------------------------------------------------------------------------------
# documentation: config show
# --------------------------------------------------------------------------------------------


def test_config_show_prints_valid_toml_of_every_field_that_loads_back(capsys) -> None:
    from sim.config import RunConfig, from_dict
    from sim.planning.methods import PAPER_METHODS

    for argv, config in ((["config", "show", "--defaults"], RunConfig()),
                         (["config", "show"], RunConfig(methods=PAPER_METHODS))):
        assert main(argv) == 0
        text = capsys.readouterr().out
        data = tomllib.loads(text)
        assert from_dict(RunConfig, data, "shown").hash == config.hash
        assert "# range_m [m]: [m], sensing range" in text and "[optimizer]" in text
    assert "[method_configs.srq-p]" in text


def test_version_list_run_and_report_speak_json(tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0 and capsys.readouterr().out.startswith("riskmap 0.1.0")
    assert main(["list", "methods", "--json"]) == 0
    assert "noap" in json.loads(capsys.readouterr().out)
    shard = hand_shard(tmp_path / "s.tfrecord", n=1)
    config = tmp_path / "run.toml"
    config.write_text('methods = ["noap"]\n[open_loop]\nplan_steps = 5\n')
    run_dir = tmp_path / "run"
    assert main(["run", "--scenes", str(shard), "--config", str(config), "--out", str(run_dir), "--workers", "1",
                 "--quiet", "--json"]) == 0
    ran = json.loads(capsys.readouterr().out)
    assert ran["episodes"] == 1 and ran["table_one"][0]["method"] == "noap"
    assert main(["report", str(run_dir), "--json"]) == 0  # `report DIR` is `report html DIR`
    reported = json.loads(capsys.readouterr().out)
    assert reported["table_one"][0]["ttc_min_s"] == pytest.approx(ran["table_one"][0]["ttc_min_s"])
    assert reported["per_scene"][0]["episode_file"] == "episodes/hand-0__noap__open_loop__s0.parquet"


@pytest.mark.slow
@pytest.mark.sumo
def test_scene_build_knobs_build_one_corpus_per_point(tmp_path) -> None:
    spec = sweep.spec_from_dict({"methods": ["noap"], "scenes": {"build": {"family": "t_junction", "n": 1,
                                                                           "scenes_per_map": 1, "workers": 0}},
                                 "config": {"open_loop": {"plan_steps": 5}},
                                 "grid": {"corpus.demand.flow_vph_per_lane": [[300.0, 500.0], [800.0, 1200.0]]}},
                                "build test")
    assert {p.corpus.demand.flow_vph_per_lane for p in sweep.points(spec)} == {(300.0, 500.0), (800.0, 1200.0)}
    result = sweep.run_sweep(spec, tmp_path / "out", workers=1, progress=False)
    assert result.done == 2 and len(list((tmp_path / "out" / "corpora").iterdir())) == 2
    rows = results.load_sweep(tmp_path / "out")
    assert rows["scenario_hash"].nunique() == 2  # the traffic differs, so the scenes do


@pytest.mark.torch
def test_riskmap_run_refuses_a_sensor_ours_was_not_trained_for_before_running(tmp_path) -> None:
    from scenarios.visibility import FovConfig
    from sim.config import RunConfig
    from sim.engine.runner import run

    shard = hand_shard(tmp_path / "s.tfrecord", n=1)
    with pytest.raises(ValueError, match=r"trained for a sensor with FovConfig.range_m = 50.0"):
        run([str(shard)], tmp_path / "run", RunConfig(methods=("noap", "ours"), fov=FovConfig(range_m=30.0)),
            progress=False)
    assert not (tmp_path / "run").exists()
