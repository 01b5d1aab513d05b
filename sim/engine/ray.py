"""The Ray backend of ``sim.engine.executor``: keyed tasks as Ray tasks, retried when their worker dies.

The only module that imports Ray, lazily (``pip install -e ".[ray]"``). ``RayExecutor.imap`` runs
``fn`` over keyed tasks like the local pool does and yields ``(key, result or TaskFailure)`` in
completion order: results travel back to the driver through Ray's object store, so the driver
alone writes them and the workers need no shared disk. A task lost with its worker process (SIGKILL,
a segfault in libsumo) or with its node (the node died or left the cluster, taking the task or its
result) is rerun by Ray up to ``max_retries`` times, on whichever node has a free CPU; after that it
is a ``TaskFailure`` with ``worker_died``, a failed row that ``--retry-failed`` runs again. An
exception inside ``fn`` is not retried (``retry_exceptions=False``): ``call_task`` has already turned
it into a ``TaskFailure`` value, as on the local pool.

With no address, a local Ray of ``workers`` CPUs is started for this process (``LocalRay``: ``ray start --head
--block`` in a temporary directory of its own, under a guard, ``sim.engine.guard``) and joined; its workers see
this checkout first on their path. Every process of that Ray dies with the driver, whatever kills it: the guard
watches the driver and kills the whole tree (SIGKILL of the driver: nothing is left a second later), and
``close`` stops it in order. With ``auto`` or ``ray://host:port`` it joins a cluster that it never stops,
whose nodes must have the project installed at the same version (the episode rows record the version).

``ray.init`` replaces the driver's SIGTERM handler with one that calls ``sys.exit``; the handler in force
before (the CLI's, which unwinds like Ctrl-C and keeps finished work) is put back.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Hashable, Iterable, Iterator
from pathlib import Path
from typing import Any

from sim.engine.executor import BACKENDS, Executor, TaskFailure, TaskFeed, _as_feed, call_task
from sim.engine.guard import LOG_NAME

_PROJECT_ROOT = str(Path(__file__).resolve().parents[2])


def _initialized() -> bool:
    return "ray" in sys.modules and bool(sys.modules["ray"].is_initialized())


def _ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ValueError('the ray engine needs Ray: pip install -e ".[ray]"') from None
    return ray


START_TIMEOUT_S = 120.0  # [s] for a local Ray to come up (2-3 s on an idle machine, far more on a loaded one)
_STARTED = "Ray runtime started"  # what `ray start` prints once the head node is up


def _unwrapped(call: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """``call(*args)``, where an exception that a signal handler raised inside Ray's C code (the CLI's
    ``Terminated`` on SIGTERM) comes out as itself: Ray turns all but KeyboardInterrupt into a SystemError."""
    try:
        return call(*args, **kwargs)
    except SystemError as error:
        cause = error.__cause__
        if isinstance(cause, BaseException) and not isinstance(cause, Exception):
            raise cause from None
        raise


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def _use_token() -> None:
    """Token authentication with a token of this process (or the user's ``RAY_AUTH_TOKEN``), set in its
    environment, where the local Ray started here and this driver both read it."""
    if os.environ.get("RAY_AUTH_MODE") == "token" and os.environ.get("RAY_AUTH_TOKEN"):
        return
    os.environ["RAY_AUTH_MODE"] = "token"
    os.environ.setdefault("RAY_AUTH_TOKEN", secrets.token_hex(32))
    os.environ.pop("RAY_AUTH_TOKEN_PATH", None)
    if "ray._raylet" in sys.modules:  # Ray read its config at import: make it read the environment again
        from ray._raylet import AuthenticationTokenLoader, Config

        Config.initialize("")
        AuthenticationTokenLoader.instance().reset_cache()


class LocalRay:
    """A Ray head node on this machine that dies with the process that started it.

    ``ray start --head --block`` runs under ``sim.engine.guard`` in a session and a temporary directory of its
    own (its sockets, logs and spill files), on free ports, without the dashboard. The guard kills every
    process of it as soon as this process is gone; ``stop`` ends it in order and removes the directory.
    """

    def __init__(self, cpus: int) -> None:
        self.temp_dir = tempfile.mkdtemp(prefix="riskmap-ray-")  # short: Ray's socket paths must fit 107 bytes
        self.log = os.path.join(self.temp_dir, LOG_NAME)
        port = _free_port()
        self.address = f"127.0.0.1:{port}"
        command = [sys.executable, "-c", "import sys; from ray.scripts.scripts import main; sys.exit(main())",
                   "start", "--head", "--block", f"--port={port}", "--node-ip-address=127.0.0.1",
                   f"--num-cpus={cpus}", "--include-dashboard=false", "--disable-usage-stats",
                   f"--temp-dir={self.temp_dir}",
                   f"--dashboard-agent-listen-port={_free_port()}", f"--metrics-export-port={_free_port()}"]
        env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
        env.pop("RAY_ADDRESS", None)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (_PROJECT_ROOT, os.environ.get("PYTHONPATH", "")) if p)
        self.guard = subprocess.Popen([sys.executable, "-m", "sim.engine.guard", str(os.getpid()), self.temp_dir, "--",
                                       *command], cwd=_PROJECT_ROOT, env=env, start_new_session=True,
                                      stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            self._wait_until_up()
        except BaseException:
            self.stop()
            raise

    def _log_text(self) -> str:
        try:
            return Path(self.log).read_text(errors="replace")
        except OSError:
            return ""

    def _wait_until_up(self) -> None:
        deadline = time.monotonic() + START_TIMEOUT_S
        while _STARTED not in self._log_text():
            if self.guard.poll() is not None or time.monotonic() > deadline:
                tail = " | ".join(self._log_text().strip().splitlines()[-5:])
                why = "did not start" if self.guard.returncode is not None else f"not up after {START_TIMEOUT_S:.0f} s"
                raise ConnectionError(f"the local Ray {why}: {tail or 'no output'}")
            time.sleep(0.1)

    def stop(self) -> None:
        """Stop every process of this Ray (SIGTERM, then SIGKILL after the guard's grace) and remove its directory."""
        if self.guard.poll() is None:
            self.guard.terminate()
            try:
                self.guard.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.guard.kill()
                self.guard.wait()
        shutil.rmtree(self.temp_dir, ignore_errors=True)


def _lost_errors() -> tuple[type[BaseException], ...]:
    """Ray's errors for a task lost with its process or node, not failed by its own code: a worker that died
    (SIGKILL, the OOM killer, a segfault in libsumo), its node that died or left (``NodeDiedError``), and a
    finished task's result lost with the node whose object store held it and not rebuilt (``ObjectLostError``:
    Ray reruns the task to rebuild it, within the same ``max_retries``). An actor's death is there for engines
    that keep state in actors."""
    from ray.exceptions import NodeDiedError, ObjectLostError, RayActorError, WorkerCrashedError

    return WorkerCrashedError, NodeDiedError, ObjectLostError, RayActorError


def _lost_why(error: BaseException, max_retries: int) -> str:
    """A failed row's error for a task that ``_lost_errors`` names, once its ``max_retries`` reruns are spent."""
    from ray.exceptions import NodeDiedError, ObjectLostError, WorkerCrashedError

    tries = f"{max_retries + 1} time(s)"
    if isinstance(error, NodeDiedError):
        return f"the Ray node running this task died or left, {tries} (NodeDiedError)"
    if isinstance(error, ObjectLostError):
        return f"the Ray node holding this task's result died and it could not be rebuilt ({type(error).__name__})"
    if isinstance(error, WorkerCrashedError):
        return f"the Ray worker died running this task {tries} (WorkerCrashedError)"
    return f"the Ray actor running this task died ({type(error).__name__})"


class RayShared:
    """A value in Ray's object store (``RayExecutor.share``): a task carries the reference, its worker reads the
    value once per process (from the node's object store, fetched there once per node)."""

    def __init__(self, ref: Any) -> None:
        self.ref = ref

    def get(self) -> Any:
        return _ray().get(self.ref)


class RayExecutor(Executor):
    """Tasks as Ray tasks, at most ``max_in_flight`` submitted at a time.

    Args:
        workers: CPUs of a local Ray started here, and (times 2) tasks in flight; on a cluster, the
            tasks in flight are twice the cluster's CPUs when ``workers`` is 0.
        address: None (a local Ray), ``host:port`` (a cluster's head), ``auto`` or ``ray://host:port``.
        max_retries: reruns of a task lost with its worker or its node, before it becomes a failure.
    """

    def __init__(self, workers: int = 1, address: str | None = None, max_retries: int = 3,
                 max_in_flight: int | None = None) -> None:
        if isinstance(workers, bool) or workers < 0:
            raise ValueError(f"RayExecutor: workers must be >= 0, got {workers}")
        if isinstance(max_retries, bool) or max_retries < 0:
            raise ValueError(f"RayExecutor: max_retries must be >= 0, got {max_retries}")
        self.workers = workers
        self.address = address
        self.max_retries = max_retries
        self.max_in_flight = max_in_flight
        self.started_here = False
        self.local: LocalRay | None = None
        self.workers_died = 0
        self._warming: list[Any] = []  # warm_up's tasks (their references, kept until close)

    def start(self) -> Any:
        """Ray, initialised (a local cluster started here when none is and no address is given)."""
        if self.address is None and not _initialized():
            _use_token()  # before Ray is imported, where it can be
        ray = _ray()
        if not ray.is_initialized():
            options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                       "configure_logging": False}
            main_thread = threading.current_thread() is threading.main_thread()
            sigterm = signal.getsignal(signal.SIGTERM) if main_thread else None
            try:
                if self.address is None:
                    self.local = LocalRay(max(self.workers, 1))
                    path = os.pathsep.join(p for p in (_PROJECT_ROOT, os.environ.get("PYTHONPATH", "")) if p)
                    from sim.engine.one_thread import THREAD_VARIABLES

                    threads = {name: os.environ.get(name, "1") for name in THREAD_VARIABLES}  # one per worker
                    options.update(address=self.local.address, _node_ip_address="127.0.0.1",
                                   runtime_env={"env_vars": {"PYTHONPATH": path, **threads}})
                else:
                    options["address"] = self.address
                ray.init(**options)
            except (ConnectionError, RuntimeError) as error:
                self._stop_local()
                raise ValueError(f"cannot start or reach Ray at {self.address or 'a local cluster'}: {error}") from None
            except BaseException:
                self._stop_local()
                raise
            finally:
                if sigterm is not None:
                    signal.signal(signal.SIGTERM, sigterm)  # ray.init put a sys.exit handler in its place
            self.started_here = True
        return ray

    def _stop_local(self) -> None:
        if self.local is not None:
            self.local.stop()
            self.local = None

    def share(self, value: Any) -> RayShared:
        """``value`` put in Ray's object store once; the tasks carry a reference (``RayShared``)."""
        return RayShared(self.start().put(value))

    def warm_up(self, fn: Callable[[Any], Any], task: Any, wait: bool = False) -> None:
        """Ray started (``start``) and ``fn(task)`` sent as one task per CPU (``workers``, or the cluster's CPUs), not
        waited for: Ray's workers, which it keeps for the tasks after, import the sweep's modules and load its models
        now instead of in their first chunk."""
        ray = self.start()
        remote = ray.remote(call_task).options(max_retries=0, retry_exceptions=False, num_cpus=1)
        cpus = self.workers or int(ray.cluster_resources().get("CPU", 1))
        self._warming = [_unwrapped(remote.remote, fn, None, task) for _ in range(max(cpus, 1))]
        if wait:
            _unwrapped(ray.wait, self._warming, num_returns=len(self._warming))

    def _in_flight_limit(self, ray: Any) -> int:
        if self.max_in_flight:
            return self.max_in_flight
        cpus = self.workers or int(ray.cluster_resources().get("CPU", 1))
        return 2 * max(cpus, 1)

    def imap(self, fn: Callable[[Any], Any],
             tasks: Iterable[tuple[Hashable, Any]] | TaskFeed) -> Iterator[tuple[Any, Any]]:
        ray = self.start()
        from ray.exceptions import RayError

        lost = _lost_errors()
        remote = ray.remote(call_task).options(max_retries=self.max_retries, retry_exceptions=False, num_cpus=1)
        feed = _as_feed(tasks)
        limit = self._in_flight_limit(ray)
        in_flight: dict[Any, Any] = {}  # ObjectRef -> key
        try:
            while True:
                while len(in_flight) < limit and (item := feed()) is not None:
                    key, task = item
                    in_flight[_unwrapped(remote.remote, fn, key, task)] = key
                if not in_flight:
                    return
                ready, _ = _unwrapped(ray.wait, list(in_flight), num_returns=1)
                for ref in ready:
                    key = in_flight.pop(ref)
                    try:
                        yield _unwrapped(ray.get, ref)
                    except lost as error:
                        self.workers_died += 1
                        yield key, TaskFailure(key, _lost_why(error, self.max_retries), str(error), worker_died=True)
                    except RayError as error:
                        yield key, TaskFailure(key, f"{type(error).__name__}: {str(error).splitlines()[0]}",
                                               str(error))
        finally:
            # Left early (SIGTERM, Ctrl-C, the caller): a local Ray started here goes with ``close``, whose guard kills
            # its workers; cancelling them first races with their replies (Ray 2.60's driver then fails a check in
            # task_manager.cc and exits 1). On a cluster, what is still running there is cancelled.
            if self.local is None:
                for ref in in_flight:
                    ray.cancel(ref, force=True)

    def close(self) -> None:
        """Disconnect from Ray and stop the local Ray started here (a cluster at an address is left running)."""
        self._warming = []
        if self.started_here:
            try:
                _ray().shutdown()
            finally:
                self.started_here = False
                self._stop_local()


def _ray_executor(workers: int, preload: tuple[str, ...], isolate: bool, address: str | None,
                  max_retries: int, keep_pool: bool) -> RayExecutor:
    return RayExecutor(workers, address=address, max_retries=max_retries)  # Ray isolates every task, keeps workers


BACKENDS.add("ray", _ray_executor)
