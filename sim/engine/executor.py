"""Run keyed tasks in-process or on worker processes, surviving dead workers; one scheduler for every job.

A task is a small picklable reference (a shard path and record index, a map index, a scenario id),
never a big payload built in the parent; ``fn`` is a module-level function that turns one task into
a result. Results come back as ``(key, result)`` in completion order; an exception raised by ``fn``
comes back as a ``TaskFailure`` value with its traceback, so one bad task never stops the others.

Workers are ``forkserver`` processes (never threads, never ``fork``: libsumo runs one simulation
per process, and a forked copy of a parent's simulation can be stepped by mistake; DESIGN.md
section 7). A worker killed mid-task (SIGKILL, a crash in native code) breaks the whole
``ProcessPoolExecutor``: the pool is rebuilt, every task that was in flight becomes a suspect and
runs alone, and a task that kills its worker when alone is a ``TaskFailure`` with ``worker_died``.

No orphans: every worker watches the process that made its pool (``_watch_parent``: a pidfd, else a
0.1 s poll) and kills itself the moment that process is gone, whatever killed it (SIGKILL included), so
no episode goes on writing into a run directory after its run died; the forkserver and the
``multiprocessing`` resource tracker exit with the last worker. When ``imap`` is left early (an
exception such as SIGINT/SIGTERM in the parent, or the caller closing it), the running workers are
terminated instead of waited for: their results could no longer be delivered.

``Executor`` is the interface the Ray backend (``sim.engine.ray``) implements too (``imap`` over keyed tasks);
callers use ``make_executor`` / ``run_tasks`` and never see which backend runs them.
"""

from __future__ import annotations

import contextlib
import os
import traceback
from abc import ABC, abstractmethod
from collections.abc import Callable, Hashable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from scenarios.registry import Registry


@dataclass(frozen=True)
class TaskFailure:
    """A task that gave no result: the error (``Type: message``), its traceback, whether the worker died."""

    key: Any
    error: str
    traceback: str | None = None
    worker_died: bool = False


def call_task(fn: Callable[[Any], Any], key: Any, task: Any) -> tuple[Any, Any]:
    """Run one task, turning an exception into a ``TaskFailure`` (runs in the worker)."""
    try:
        return key, fn(task)
    except Exception as error:  # one task never stops the others
        return key, TaskFailure(key, f"{type(error).__name__}: {error}", traceback.format_exc())


PARENT_POLL_S = 0.1  # [s] how often a worker looks for its parent where pidfd_open is unavailable


def _die_with(parent_pid: int) -> None:
    """Block until process ``parent_pid`` has exited, then SIGKILL this process (runs on a daemon thread)."""
    import select
    import signal
    import time

    try:
        fd = os.pidfd_open(parent_pid)  # Linux >= 5.3: readable once the process has exited
    except (AttributeError, OSError):
        fd = None
    if fd is not None:
        select.select([fd], [], [])
    else:
        while True:
            try:
                os.kill(parent_pid, 0)
            except ProcessLookupError:
                break
            except PermissionError:  # the pid exists (reused by another user's process: gone for us)
                break
            time.sleep(PARENT_POLL_S)
    os.kill(os.getpid(), signal.SIGKILL)


def _watch_parent(parent_pid: int) -> None:
    """Pool worker initializer: die as soon as the process that made the pool is gone."""
    import threading

    if _alive(parent_pid):
        threading.Thread(target=_die_with, args=(parent_pid,), name="riskmap-parent-watch", daemon=True).start()
    else:  # the parent died before this worker started
        os._exit(1)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _terminate_workers(pool: Any) -> None:
    """SIGTERM every live worker of ``pool`` (a ``ProcessPoolExecutor``), for a shutdown that does not wait."""
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        if process.is_alive():
            process.terminate()


TaskFeed = Callable[[], "tuple[Hashable, Any] | None"]
"""A source polled for the next task whenever a worker is free; None means "nothing now" (the feed is
asked again after the next result, and the run ends when it says None with nothing in flight)."""


def _as_feed(tasks: Iterable[tuple[Hashable, Any]] | TaskFeed) -> TaskFeed:
    if callable(tasks):
        return tasks
    iterator = iter(tasks)
    return lambda: next(iterator, None)


@dataclass(frozen=True)
class Shared:
    """A value that many tasks read, made by ``Executor.share``; a task calls ``get()`` for it."""

    value: Any

    def get(self) -> Any:
        return self.value


class Executor(ABC):
    """Runs ``fn`` over keyed tasks; results in completion order."""

    def share(self, value: Any) -> Any:
        """A handle to ``value`` for tasks to carry and ``get()`` in their worker: here the value itself travels
        with each task; Ray puts it in its object store once (``sim.engine.ray``)."""
        return Shared(value)

    def warm_up(self, fn: Callable[[Any], Any], task: Any, wait: bool = False) -> None:
        """Start the workers now and run ``fn(task)`` once on each, so that their start-up (imports, models) overlaps
        what the caller does before its first ``imap`` (``wait``: return once every worker has run it, for a
        benchmark that times what comes after); its result and any error are dropped. Here: nothing (no worker)."""
        return None

    def close(self) -> None:
        """Release the workers (nothing here)."""
        return None

    @abstractmethod
    def imap(self, fn: Callable[[Any], Any],
             tasks: Iterable[tuple[Hashable, Any]] | TaskFeed) -> Iterator[tuple[Any, Any]]:
        """``(key, result or TaskFailure)`` per task. ``tasks`` (pairs, or a ``TaskFeed``) is pulled
        lazily, so a caller may decide what to submit next from the results it has seen; closing the
        iterator cancels what has not started."""


class InlineExecutor(Executor):
    """Every task in this process, in order (the reference the pools must agree with)."""

    def imap(self, fn: Callable[[Any], Any],
             tasks: Iterable[tuple[Hashable, Any]] | TaskFeed) -> Iterator[tuple[Any, Any]]:
        feed = _as_feed(tasks)
        while (item := feed()) is not None:
            yield call_task(fn, *item)


class ProcessExecutor(Executor):
    """Tasks on ``workers`` forkserver processes, at most ``max_in_flight`` submitted at a time.

    Args:
        workers: number of worker processes (>= 1).
        preload: modules the forkserver imports once, so each worker starts with them loaded.
        max_in_flight: tasks submitted ahead of results (default ``2 * workers``).
        keep_pool: keep the workers between ``imap`` calls (a search's batches), with what they keep loaded
            (``sim.engine.runner.kept_planner``), until ``close``; the owner must call ``close``.
    """

    def __init__(self, workers: int, preload: Sequence[str] = (), max_in_flight: int | None = None,
                 keep_pool: bool = False) -> None:
        if workers < 1:
            raise ValueError(f"ProcessExecutor: workers must be >= 1, got {workers}")
        self.workers = workers
        self.preload = tuple(preload)
        self.max_in_flight = max_in_flight or 2 * workers
        self.pool_restarts = 0
        self.keep_pool = keep_pool
        self._kept_pool: Any = None
        self._warming: list[Any] = []  # warm_up's futures
        self._spawning: Any = None  # warm_up's thread, spawning the workers

    def close(self) -> None:
        """Shut down the kept pool (``keep_pool``, or started by ``warm_up``), if any; a warm-up still running is
        not waited for."""
        if self._spawning is not None:
            self._spawning.join()
        pool, self._kept_pool, self._spawning = self._kept_pool, None, None
        warming, self._warming = self._warming, []
        if pool is not None:
            if not all(future.done() for future in warming):
                _terminate_workers(pool)
            pool.shutdown(wait=True, cancel_futures=True)

    def warm_up(self, fn: Callable[[Any], Any], task: Any, wait: bool = False) -> None:
        """The pool started now (the forkserver, its preload, ``workers`` processes), each worker given ``fn(task)``;
        the next ``imap`` runs on this pool. The processes are spawned on a thread: the first spawn of a process
        waits for its forkserver's preload (seconds), which this process need not wait for."""
        import threading
        from concurrent.futures import wait as wait_for

        if self._kept_pool is None:
            self._kept_pool = self._pool(self.workers)
        pool = self._kept_pool

        def spawn() -> None:
            # one call per worker: a pool spawns a process per submitted task while it has fewer than ``workers``
            with contextlib.suppress(Exception):  # a pool that cannot start fails the tasks that follow, visibly
                self._warming = [pool.submit(call_task, fn, None, task) for _ in range(self.workers)]

        self._spawning = threading.Thread(target=spawn, name="riskmap-warm-up", daemon=True)
        self._spawning.start()
        if wait:
            self._spawning.join()
            wait_for(self._warming)

    def _pool(self, workers: int) -> Any:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        context = multiprocessing.get_context("forkserver")
        # one thread per worker, set before the forkserver imports numpy or torch (takes effect when it starts: it is
        # one per process, shared by every pool)
        context.set_forkserver_preload(["sim.engine.one_thread", *self.preload])
        return ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_watch_parent,
                                   initargs=(os.getpid(),))

    def _alone(self, fn: Callable[[Any], Any], key: Any, task: Any) -> tuple[Any, Any]:
        """A suspect on a pool of its own: its result, or a failure if it kills that worker too."""
        from concurrent.futures.process import BrokenProcessPool

        pool = self._pool(1)
        done = False
        try:
            try:
                result = pool.submit(call_task, fn, key, task).result()
            except BrokenProcessPool as error:
                self.pool_restarts += 1
                result = key, TaskFailure(key, f"the worker process died running this task alone ({error!r})",
                                          None, worker_died=True)
            done = True
            return result
        finally:
            if not done:  # interrupted while waiting: do not wait for the task
                _terminate_workers(pool)
            pool.shutdown(wait=True)

    def imap(self, fn: Callable[[Any], Any],
             tasks: Iterable[tuple[Hashable, Any]] | TaskFeed) -> Iterator[tuple[Any, Any]]:
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        feed = _as_feed(tasks)
        pool, self._kept_pool = self._kept_pool or self._pool(self.workers), None
        in_flight: dict[Any, tuple[Any, Any]] = {}  # future -> (key, task)
        finished_all = False
        try:
            while True:
                while len(in_flight) < self.max_in_flight and (item := feed()) is not None:
                    key, task = item
                    in_flight[pool.submit(call_task, fn, key, task)] = (key, task)
                if not in_flight:
                    finished_all = True
                    return
                finished, _ = wait(in_flight, return_when=FIRST_COMPLETED)
                suspects: list[tuple[Any, Any]] = []
                for future in finished:
                    key, task = in_flight.pop(future)
                    try:
                        yield future.result()
                    except BrokenProcessPool:
                        suspects.append((key, task))
                if suspects:
                    # Which task killed the worker is unknown: everything in flight is a suspect.
                    suspects += list(in_flight.values())
                    in_flight.clear()
                    pool.shutdown(wait=True, cancel_futures=True)
                    self.pool_restarts += 1
                    for key, task in suspects:
                        yield self._alone(fn, key, task)
                    pool = self._pool(self.workers)
        finally:
            if not finished_all:  # left early: nobody will take the running tasks' results
                _terminate_workers(pool)
            if finished_all and self.keep_pool:
                self._kept_pool = pool  # idle now: the next imap call starts on it
            else:
                pool.shutdown(wait=True, cancel_futures=True)


ExecutorFactory = Callable[..., "Executor"]  # (workers, preload, isolate, address, max_retries, keep_pool)
BACKENDS: Registry[ExecutorFactory] = Registry("executor backend", lazy={"ray": "sim.engine.ray"})
"""Where workers run: ``local`` (this machine's processes) and ``ray`` (``sim.engine.ray`` registers it, and
imports Ray, when first asked for)."""


def _local_executor(workers: int, preload: Sequence[str], isolate: bool, address: str | None,
                    max_retries: int, keep_pool: bool) -> Executor:
    if workers <= 1 and not isolate:
        return InlineExecutor()
    return ProcessExecutor(max(workers, 1), preload, keep_pool=keep_pool)


BACKENDS.add("local", _local_executor)


def make_executor(workers: int = 1, backend: str = "local", preload: Sequence[str] = (),
                  isolate: bool = False, address: str | None = None, max_retries: int = 3,
                  keep_pool: bool = False) -> Executor:
    """The executor for ``workers``: in-process for 1, forkserver processes for more.

    ``isolate`` runs even one worker in its own process, so that a task whose native code crashes the
    process (libsumo can segfault where SUMO over TraCI would only fail) costs that task alone.
    ``backend`` names where the workers run: ``local`` (this machine), or ``ray`` (a Ray cluster at
    ``address``, a local one when None; ``max_retries`` reruns of a task whose worker died). ``keep_pool``: the
    workers serve every ``imap`` call until ``close`` (``ProcessExecutor``; Ray keeps its workers anyway).
    """
    return BACKENDS.lookup(backend)(workers, preload, isolate, address, max_retries, keep_pool)


def run_tasks(fn: Callable[[Any], Any], tasks: Mapping[Hashable, Any] | Iterable[tuple[Hashable, Any]], *,
              workers: int = 1, progress: bool = True, desc: str = "tasks", unit: str = "task",
              total: int | None = None, on_result: Callable[[Any, Any], None] | None = None,
              preload: Sequence[str] = (), postfix: Callable[[Any, Any], str] | None = None,
              keep: bool = True, isolate: bool = False) -> dict[Any, Any]:
    """Run every task with a progress bar; returns ``{key: result or TaskFailure}``.

    Args:
        fn: module-level function of one task (picklable for ``workers > 1`` or ``isolate``).
        tasks: ``{key: task}`` or ``(key, task)`` pairs.
        workers: 1 runs in this process (in one worker process with ``isolate``); more runs on
            forkserver workers.
        on_result: called in this process with ``(key, result)`` as each task finishes (e.g. to write it).
        postfix: text for the bar after each result.
        keep: return the results (False: ``on_result`` consumes them; the dict stays empty).
    """
    from tqdm import tqdm

    items = list(tasks.items()) if isinstance(tasks, Mapping) else list(tasks)
    executor = make_executor(min(workers, max(len(items), 1)), preload=preload, isolate=isolate)
    out: dict[Any, Any] = {}
    with tqdm(total=total if total is not None else len(items), desc=desc, unit=unit,
              disable=not progress) as bar:
        for key, result in executor.imap(fn, items):
            if keep:
                out[key] = result
            if on_result is not None:
                on_result(key, result)
            bar.update(1)
            if postfix is not None:
                bar.set_postfix_str(postfix(key, result))
    return out
