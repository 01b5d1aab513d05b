"""The one executor: keyed tasks in-process or on forkserver workers, the same results, dead workers survived."""

from __future__ import annotations

import os

import pytest

from sim.engine.executor import InlineExecutor, ProcessExecutor, TaskFailure, make_executor, run_tasks


def _square(task: int) -> int:  # runs in a worker process
    if task == 7:
        raise ValueError("seven is refused")
    return task * task


def _dies_on_three(task: int) -> int:  # runs in a worker process
    if task == 3:
        os._exit(3)  # the worker dies as under SIGKILL or a segfault
    return task + 100


def test_inline_and_two_workers_give_the_same_results_and_failures_are_values() -> None:
    tasks = {f"t{i}": i for i in range(10)}
    inline = run_tasks(_square, tasks, workers=1, progress=False)
    pooled = run_tasks(_square, tasks, workers=2, progress=False)
    assert set(inline) == set(pooled) == set(tasks)
    for key in tasks:
        if key == "t7":
            assert isinstance(inline[key], TaskFailure) and isinstance(pooled[key], TaskFailure)
            assert inline[key].error == pooled[key].error == "ValueError: seven is refused"
            assert "Traceback" in pooled[key].traceback and not pooled[key].worker_died
        else:
            assert inline[key] == pooled[key] == tasks[key] ** 2


def test_a_killed_worker_costs_only_its_own_task() -> None:
    executor = ProcessExecutor(2)
    results = dict(executor.imap(_dies_on_three, ((i, i) for i in range(8))))
    assert sorted(results) == list(range(8))
    assert isinstance(results[3], TaskFailure) and results[3].worker_died
    assert all(results[i] == i + 100 for i in range(8) if i != 3)
    assert executor.pool_restarts >= 1


def test_an_isolated_single_worker_survives_a_task_that_kills_its_process() -> None:
    executor = make_executor(1, isolate=True)
    assert isinstance(executor, ProcessExecutor) and isinstance(make_executor(1), InlineExecutor)
    results = dict(executor.imap(_dies_on_three, ((i, i) for i in range(5))))
    assert isinstance(results[3], TaskFailure) and results[3].worker_died
    assert all(results[i] == i + 100 for i in range(5) if i != 3)


def test_tasks_are_pulled_lazily_so_a_caller_can_stop_submitting() -> None:
    seen: list[int] = []

    def tasks():
        i = 0
        while len(seen) < 3:  # decided from the results so far
            yield i, i
            i += 1

    for _key, result in InlineExecutor().imap(_square, tasks()):
        seen.append(result)
    assert seen == [0, 1, 4]


def test_unknown_backend_is_refused() -> None:
    with pytest.raises(ValueError, match="known: local"):
        make_executor(2, backend="mars")
    assert isinstance(make_executor(1), InlineExecutor)


def _pid(task: int) -> int:  # runs in a worker process
    return os.getpid()


def test_a_kept_pool_serves_every_batch_until_closed_and_a_plain_one_does_not() -> None:
    kept = ProcessExecutor(1, keep_pool=True)
    try:
        first = {pid for _, pid in kept.imap(_pid, [(0, 0)])}
        second = {pid for _, pid in kept.imap(_pid, [(1, 1)])}
        assert first == second  # the same worker: what it loaded stays loaded
    finally:
        kept.close()
    plain = ProcessExecutor(1)
    assert {pid for _, pid in plain.imap(_pid, [(0, 0)])} != {pid for _, pid in plain.imap(_pid, [(1, 1)])}
