"""A guard process: runs a command whose whole process tree dies with the guard's parent, whatever kills it.

``python -m sim.engine.guard PARENT_PID DIR -- COMMAND...`` starts ``COMMAND`` (its output into ``DIR/guard.log``)
and watches ``PARENT_PID``. When that process is gone (SIGKILL included), or the guard gets SIGTERM or SIGINT, or
the command exits, the guard kills every process below it and exits; when the parent is gone it also removes
``DIR`` (the command's working files), which the parent would otherwise have removed.

The guard is a child subreaper (Linux ``PR_SET_CHILD_SUBREAPER``): a process whose own parent dies is
re-parented to the guard, not to init, so a daemon that the command spawns and detaches (Ray's raylet, its agents
and workers) is still below the guard and found by a walk of ``/proc``. The guard is meant to be started in a
session of its own (``start_new_session``), so a terminal's Ctrl-C reaches the parent alone, which then shuts
the command down in order.

This module imports only the standard library: it runs before anything else is loaded.
"""

from __future__ import annotations

import contextlib
import os
import select
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

PR_SET_CHILD_SUBREAPER = 36
GRACE_S = 2.0  # [s] after a SIGTERM from the parent, before the rest is killed (the parent is gone: no grace)
POLL_S = 0.1  # [s] how often the guard looks at its parent where pidfd_open is unavailable


def _set_subreaper() -> bool:
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (from /proc; zombies left out: they have exited)."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if fields[0] != "Z":
            parents[int(entry.name)] = int(fields[1])
    found: set[int] = set()
    frontier = {pid}
    while frontier:
        frontier = {child for child, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


def _reap() -> None:
    while True:
        try:
            pid, _ = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return


def kill_tree(grace_s: float) -> None:
    """SIGTERM (when ``grace_s`` > 0) then SIGKILL every process below this one, until none is left."""
    me = os.getpid()
    if grace_s > 0:
        for pid in _descendants(me):
            _signal(pid, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        while _descendants(me) and time.monotonic() < deadline:
            _reap()
            time.sleep(0.05)
    for _ in range(100):  # a process may fork while we kill: go round until nothing is left
        left = _descendants(me)
        if not left:
            break
        for pid in left:
            _signal(pid, signal.SIGKILL)
        time.sleep(0.02)
        _reap()
    _reap()


def _signal(pid: int, signum: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.kill(pid, signum)


def _parent_gone(parent_pid: int) -> bool:
    if os.getppid() != parent_pid:
        return True
    try:
        os.kill(parent_pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return True
    return False


LOG_NAME = "guard.log"


def guard(parent_pid: int, workdir: str, command: list[str]) -> int:
    """Run ``command`` until ``parent_pid`` is gone or a signal comes, then kill the tree; the exit status."""
    stop = {"signal": 0}

    def on_signal(signum: int, _frame: object) -> None:
        stop["signal"] = signum

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    _set_subreaper()
    if _parent_gone(parent_pid):
        return 1
    try:
        pidfd = os.pidfd_open(parent_pid)
    except (AttributeError, OSError):
        pidfd = None
    with open(os.path.join(workdir, LOG_NAME), "ab") as out:
        child = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)
    grace = GRACE_S
    while not stop["signal"]:
        if pidfd is not None:
            try:
                readable, _, _ = select.select([pidfd], [], [], 0.5)
            except InterruptedError:
                continue
            parent_gone = bool(readable) or _parent_gone(parent_pid)
        else:
            time.sleep(POLL_S)
            parent_gone = _parent_gone(parent_pid)
        if parent_gone:
            grace = 0.0  # nobody is left to shut down in order for
            break
        if child.poll() is not None:
            break
        _reap()
    kill_tree(grace)
    if grace == 0.0:
        shutil.rmtree(workdir, ignore_errors=True)
    return 0


def main(argv: list[str]) -> int:
    if len(argv) < 4 or argv[2] != "--":
        sys.stderr.write("usage: python -m sim.engine.guard PARENT_PID DIR -- COMMAND...\n")
        return 2
    return guard(int(argv[0]), argv[1], argv[3:])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
