"""The Ray backend of ``sim.engine.executor``: keyed tasks as Ray tasks, retried when their worker dies.

The only module that imports Ray, lazily (``pip install -e ".[ray]"``). ``RayExecutor.imap`` runs
``fn`` over keyed tasks like the local pool does and yields ``(key, result or TaskFailure)`` in
completion order: results travel back to the driver through Ray's object store, so the driver
alone writes them and the workers need no shared disk. A task whose worker process dies (SIGKILL,
a segfault in libsumo) is rerun by Ray up to ``max_retries`` times; after that it is a
``TaskFailure`` with ``worker_died``. An exception inside ``fn`` is not retried: ``call_task`` has
already turned it into a ``TaskFailure`` value, as on the local pool.

With no address, ``ray.init`` starts a local cluster of ``workers`` CPUs (2-3 s) whose workers see
this checkout first on their path; with ``auto`` or ``ray://host:port`` it joins a cluster, whose
nodes must have the project installed at the same version (the episode rows record the version).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Hashable, Iterable, Iterator
from pathlib import Path
from typing import Any

from sim.engine.executor import BACKENDS, Executor, TaskFailure, TaskFeed, _as_feed, call_task

_PROJECT_ROOT = str(Path(__file__).resolve().parents[2])


def _ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ValueError('the ray engine needs Ray: pip install -e ".[ray]"') from None
    return ray


class RayExecutor(Executor):
    """Tasks as Ray tasks, at most ``max_in_flight`` submitted at a time.

    Args:
        workers: CPUs of a local Ray started here, and (times 2) tasks in flight; on a cluster, the
            tasks in flight are twice the cluster's CPUs when ``workers`` is 0.
        address: None (a local Ray), ``auto`` or ``ray://host:port``.
        max_retries: reruns of a task whose worker died, before it becomes a failure.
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
        self.workers_died = 0

    def start(self) -> Any:
        """Ray, initialised (a local cluster started here when none is and no address is given)."""
        ray = _ray()
        if not ray.is_initialized():
            options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                       "configure_logging": False}
            if self.address is None:
                options["num_cpus"] = max(self.workers, 1)
                path = os.pathsep.join(p for p in (_PROJECT_ROOT, os.environ.get("PYTHONPATH", "")) if p)
                options["runtime_env"] = {"env_vars": {"PYTHONPATH": path}}
            else:
                options["address"] = self.address
            try:
                ray.init(**options)
            except (ConnectionError, RuntimeError) as error:
                raise ValueError(f"cannot start or reach Ray at {self.address or 'a local cluster'}: {error}") from None
            self.started_here = True
        return ray

    def _in_flight_limit(self, ray: Any) -> int:
        if self.max_in_flight:
            return self.max_in_flight
        cpus = self.workers or int(ray.cluster_resources().get("CPU", 1))
        return 2 * max(cpus, 1)

    def imap(self, fn: Callable[[Any], Any],
             tasks: Iterable[tuple[Hashable, Any]] | TaskFeed) -> Iterator[tuple[Any, Any]]:
        ray = self.start()
        from ray.exceptions import NodeDiedError, RayError, WorkerCrashedError

        remote = ray.remote(call_task).options(max_retries=self.max_retries, retry_exceptions=False, num_cpus=1)
        feed = _as_feed(tasks)
        limit = self._in_flight_limit(ray)
        in_flight: dict[Any, Any] = {}  # ObjectRef -> key
        try:
            while True:
                while len(in_flight) < limit and (item := feed()) is not None:
                    key, task = item
                    in_flight[remote.remote(fn, key, task)] = key
                if not in_flight:
                    return
                ready, _ = ray.wait(list(in_flight), num_returns=1)
                for ref in ready:
                    key = in_flight.pop(ref)
                    try:
                        yield ray.get(ref)
                    except (WorkerCrashedError, NodeDiedError) as error:
                        self.workers_died += 1
                        yield key, TaskFailure(key, f"the Ray worker died running this task {self.max_retries + 1} "
                                               f"time(s) ({type(error).__name__})", str(error), worker_died=True)
                    except RayError as error:
                        yield key, TaskFailure(key, f"{type(error).__name__}: {str(error).splitlines()[0]}",
                                               str(error))
        finally:
            for ref in in_flight:
                ray.cancel(ref, force=True)

    def close(self) -> None:
        """Shut down the Ray this executor started (a Ray initialised elsewhere is left running)."""
        if self.started_here:
            _ray().shutdown()
            self.started_here = False


def _ray_executor(workers: int, preload: tuple[str, ...], isolate: bool, address: str | None,
                  max_retries: int) -> RayExecutor:
    return RayExecutor(workers, address=address, max_retries=max_retries)  # Ray isolates every task


BACKENDS.add("ray", _ray_executor)
