"""A Ray cluster of three nodes on this machine (``ray.cluster_utils.Cluster``, one CPU each) runs a sweep as a
real cluster at ``--address`` would: the rows are the local pool's, and a node killed mid-sweep costs no row.

Its episodes rerun on the nodes left (Ray's ``max_retries``) or, with no retry left, come back as failed rows
that ``--retry-failed`` completes; either way every episode has exactly one row and one set of steps.
"""

from __future__ import annotations

import os
import shutil
import socket
import tempfile
import threading
import time
from pathlib import Path

import pytest

import results
from sim.cli import main
from sim.engine import sweep
from tests.sim.sweep_helpers import hand_shard

ROOT = Path(__file__).resolve().parents[2]
IN_CI = bool(os.environ.get("RISKMAP_CI"))  # set by .ci/run: what is skipped here is a failure there
PLAN_STEPS = 12  # test-slow sleeps 50 ms a step: an episode takes >= 0.6 s, long enough to be killed in


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


@pytest.fixture(scope="module")
def cluster():
    """A head and two worker nodes of one CPU each, in a temporary directory of their own, on free ports.

    The nodes are started from this process and inherit its environment, as a real cluster's nodes have the
    project installed: their workers import this checkout (and ``tests.sim.sweep_helpers``, for test-slow)."""
    try:
        import ray  # noqa: F401
    except ImportError:
        if IN_CI:
            pytest.fail("Ray is not installed, but CI installs the ray extra")
        pytest.skip('Ray is not installed (pip install -e ".[ray]")')
    from ray.cluster_utils import Cluster

    temp = Path(tempfile.mkdtemp(prefix="rm-cluster-"))  # short: Ray's socket paths must fit 107 bytes
    (temp / "ray").mkdir()
    node = {"num_cpus": 1, "temp_dir": str(temp / "ray"), "object_store_memory": 80 * 2**20,
            "include_dashboard": False}
    with pytest.MonkeyPatch.context() as env:
        env.setenv("RAY_TMPDIR", str(temp))  # where Cluster writes its address, not the machine's /tmp/ray
        env.setenv("RAY_USAGE_STATS_ENABLED", "0")
        env.setenv("PYTHONPATH", os.pathsep.join(filter(None, (str(ROOT), os.environ.get("PYTHONPATH")))))
        env.delenv("RAY_ADDRESS", raising=False)
        head = node | {"gcs_server_port": _free_port(), "dashboard_agent_listen_port": _free_port(),
                       "metrics_export_port": _free_port(), "no_monitor": True}
        nodes = Cluster(initialize_head=True, head_node_args=head)
        try:
            for _ in range(2):
                nodes.add_node(wait=False, **node)
            nodes.wait_for_nodes(timeout=120)
            yield nodes
        finally:
            nodes.shutdown()
            shutil.rmtree(temp, ignore_errors=True)


@pytest.fixture(scope="module")
def spec_file(tmp_path_factory) -> Path:
    """3 scenes x 2 points of test-slow in the open loop, with rule-generated hidden agents (their seeded
    draws must come out the same on every node)."""
    folder = tmp_path_factory.mktemp("cluster-spec")
    shard = hand_shard(folder / "s.tfrecord", n=3)
    path = folder / "spec.toml"
    path.write_text(f'name = "cluster"\nmethods = ["test-slow"]\nseeds = [0]\n[scenes]\npaths = ["{shard}"]\n'
                    f'[config.open_loop]\nplan_steps = {PLAN_STEPS}\n'
                    '[config.hidden]\ngenerator = "rule"\nmin_placed = 0\n'
                    '[grid]\n"optimizer.w_risk" = [0.5, 2.0]\n')
    return path


@pytest.fixture(scope="module")
def local_rows(spec_file, tmp_path_factory):
    """The local pool's rows of the spec (one worker process: the cheapest reference on a busy machine)."""
    import tests.sim.sweep_helpers  # noqa: F401 (registers test-slow)

    out = tmp_path_factory.mktemp("cluster-local") / "local"
    done = sweep.run_sweep(sweep.load_spec(spec_file), out, engine="local", workers=1, progress=False)
    assert done.done == 6 and done.failed == 0
    return _sorted(results.load_sweep(out))


def _sorted(rows):
    keys = ["point_id", "scenario_id", "method", "protocol", "seed"]  # rows land in completion order
    return rows.sort_values(keys).reset_index(drop=True)


def _same_rows(rows, local) -> None:
    columns = [c for c in local.columns if c not in sweep.TIMING_COLUMNS]
    assert list(rows.columns) == list(local.columns)
    assert _sorted(rows)[columns].equals(local[columns])


def _one_row_and_one_step_set_per_episode(out: Path) -> None:
    rows = results.load_sweep(out)
    assert len(rows) == 6 and rows["sweep_key"].is_unique, rows["sweep_key"].tolist()
    for point in rows["point_id"].unique():
        steps = results.load_steps(out / sweep.POINTS_DIR / point)
        per_episode = steps.groupby(["scenario_id", "seed"]).size()
        assert len(per_episode) == 3 and (per_episode == PLAN_STEPS + 1).all(), per_episode


def _children(pid: int) -> list[str]:
    """The command lines of ``pid``'s child processes (Ray names a worker after the task it runs)."""
    names = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                names.append((entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"))
        except (OSError, ValueError, IndexError):
            continue
    return names


def _kill_when_busy(cluster, timeout_s: float = 120.0) -> dict[str, object]:
    """Start a thread that removes one worker node (SIGKILL of all its processes) as soon as it runs an
    episode; the returned dict gets ``killed`` (True) or ``error``."""
    victim = next(iter(cluster.worker_nodes))
    raylet = victim.all_processes["raylet"][0].process.pid
    state: dict[str, object] = {"killed": False}

    def watch() -> None:
        deadline = time.monotonic() + timeout_s
        try:
            while time.monotonic() < deadline:
                if any(name.startswith("ray::call_task") for name in _children(raylet)):
                    cluster.remove_node(victim, allow_graceful=False)
                    state["killed"] = True
                    return
                time.sleep(0.1)
            state["error"] = f"the node never ran an episode in {timeout_s:.0f} s"
        except Exception as error:  # reported by the test
            state["error"] = repr(error)

    thread = threading.Thread(target=watch, name="node-killer", daemon=True)
    thread.start()
    state["thread"] = thread
    return state


@pytest.mark.ray
def test_a_sweep_at_the_address_of_a_three_node_cluster_gives_the_local_pools_rows(
        tmp_path, cluster, spec_file, local_rows) -> None:
    import ray

    out = tmp_path / "cluster"
    code = main(["sweep", str(spec_file), "--engine", "ray", "--address", cluster.address, "--workers", "0",
                 "--out", str(out), "--quiet", "--no-report"])
    assert code == 0
    assert not ray.is_initialized()  # the sweep disconnected, and left the cluster running
    assert len([n for n in cluster.list_all_nodes() if n.remaining_processes_alive()]) == 3
    _same_rows(results.load_sweep(out), local_rows)
    _one_row_and_one_step_set_per_episode(out)


@pytest.mark.ray
def test_a_node_killed_mid_sweep_costs_no_row_with_retries_and_a_failed_row_without(
        tmp_path, cluster, spec_file, local_rows) -> None:
    from sim.engine.ray import RayExecutor

    spec = sweep.load_spec(spec_file)

    def run(out: Path, executor: RayExecutor, kill: bool = True, **options) -> sweep.SweepResult:
        """The sweep on the cluster, killing a worker node as soon as it runs an episode (``kill``)."""
        killer = _kill_when_busy(cluster) if kill else None
        result = sweep.run_sweep(spec, out, engine="ray", progress=False, executor=executor, **options)
        if killer is not None:
            killer["thread"].join(timeout=30)
            assert killer["killed"], killer.get("error")
        return result

    retrying = RayExecutor(0, address=cluster.address)  # 3 retries, the default
    retrying.start()  # one connection (one Ray job, whose workers stay up) for the three sweeps
    try:
        # the killed node's episode reruns on another node: every row is ok
        retried = run(tmp_path / "retried", retrying)
        assert retried.done == 6 and retried.failed == 0
        _same_rows(results.load_sweep(tmp_path / "retried"), local_rows)
        _one_row_and_one_step_set_per_episode(tmp_path / "retried")

        # no retries: the killed node's episode is a failed row naming the lost node; the others are ok. (An
        # episode whose result had reached the driver just before the kill is not lost: kept state makes episodes
        # short, so the kill can land between them, and then no row fails; nothing may be lost or doubled.)
        failed = run(tmp_path / "failed", RayExecutor(0, address=cluster.address, max_retries=0))  # joins
        rows = results.load_sweep(tmp_path / "failed")
        lost = rows[rows["status"] == "failed"]
        assert len(rows) == 6 and failed.failed == len(lost) and failed.done == 6 - len(lost)
        # NodeDiedError, or WorkerCrashedError where the node's death was not yet known when its worker's was
        assert lost["error"].str.contains("the Ray (?:node|worker)").all(), lost["error"].tolist()

        # ... and --retry-failed, on the head node left, completes the sweep with the local pool's rows
        again = run(tmp_path / "failed", retrying, kill=False, retry_failed=True)
        assert again.done == len(lost) and again.failed == 0 and again.skipped == 6 - len(lost)
        _same_rows(results.load_sweep(tmp_path / "failed"), local_rows)
        _one_row_and_one_step_set_per_episode(tmp_path / "failed")
    finally:
        retrying.close()
