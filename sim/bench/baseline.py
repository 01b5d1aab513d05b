"""Run a benchmark side by side with another commit's code: ``riskmap bench NAME ... --baseline REF``.

The baseline is the same benchmark (same name, same arguments) in a git worktree of ``REF``, kept under
``<cache>/baselines/<commit>`` (``$RISKMAP_CACHE_DIR``, default ``~/.cache/riskmap``) and reused by later
runs. Both sides run as subprocesses of this one (``python -m sim.cli bench NAME ARGS --json``, each with
its own tree first on ``PYTHONPATH``), alternating round by round (current, baseline, current, ...), so a
busy machine slows both alike. Each run must print one JSON object (its last line that starts with
``{``); nested objects are flattened to dotted keys.

Interface (small on purpose, so another bench or a CLI can reuse it):

- ``split_baseline_args(argv) -> (argv_without, ref | None, rounds)``: takes ``--baseline REF`` and
  ``--baseline-rounds N`` (default 3) out of a bench's arguments.
- ``compare(name, argv, ref, rounds) -> dict``: the report, one JSON-ready object:
  ``current`` and ``baseline`` (per numeric field, the median over rounds), ``ratio`` (current median /
  baseline median, per field both sides have with a non-zero baseline), ``absent_in_baseline`` (numeric
  fields the baseline tree does not print: reported absent, never as zero), ``other`` (non-numeric fields
  of the last current run), ``baseline_ref`` / ``baseline_commit`` / ``current_commit``, ``rounds``, and
  ``loadavg_before`` / ``loadavg_after`` (1-minute load average), since the figures are only as quiet as the
  machine.
"""

from __future__ import annotations

import fcntl
import json
import os
import statistics
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

DEFAULT_ROUNDS = 3
REPO_ROOT = Path(__file__).resolve().parents[2]


def split_baseline_args(argv: Sequence[str]) -> tuple[list[str], str | None, int]:
    """``argv`` without ``--baseline REF`` / ``--baseline-rounds N``; the ref (None if absent) and the rounds."""
    rest: list[str] = []
    ref, rounds = None, DEFAULT_ROUNDS
    items = iter(argv)
    for item in items:
        key, has_value, value = item.partition("=")
        if key in ("--baseline", "--baseline-rounds"):
            if not has_value:
                value = next(items, None)
                if value is None:
                    raise ValueError(f"{key}: expected a value")
            if key == "--baseline":
                ref = value
            else:
                rounds = int(value)
                if rounds < 1:
                    raise ValueError(f"--baseline-rounds: expected >= 1, got {rounds}")
        else:
            rest.append(item)
    return rest, ref, rounds


def _git(*args: str, cwd: Path = REPO_ROOT) -> str:
    done = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True)
    if done.returncode != 0:
        raise ValueError(f"git {' '.join(args)}: {done.stderr.strip()}")
    return done.stdout.strip()


def baseline_tree(ref: str) -> tuple[Path, str]:
    """A worktree of ``ref``'s commit under the cache (made once, then reused); its path and full commit hash."""
    from scenarios.provenance import cache_path

    commit = _git("rev-parse", "--verify", f"{ref}^{{commit}}")
    root = cache_path("baselines")
    root.mkdir(parents=True, exist_ok=True)
    tree = root / commit
    with open(root / ".lock", "w") as lock:  # several sessions may ask for the same commit at once
        fcntl.flock(lock, fcntl.LOCK_EX)
        if tree.exists() and (tree / ".git").exists():
            if _git("rev-parse", "HEAD", cwd=tree) == commit:
                return tree, commit
            raise ValueError(f"baseline tree {tree} is not at {commit}; remove it")
        _git("worktree", "prune")  # a cache entry deleted by hand leaves a stale registration
        _git("worktree", "add", "--detach", str(tree), commit)
    return tree, commit


def run_once(tree: Path, name: str, argv: Sequence[str]) -> dict[str, Any]:
    """One run of ``riskmap bench NAME ARGV --json`` on the code of ``tree``: its JSON object, flattened."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    args = list(argv) if "--json" in argv else [*argv, "--json"]
    done = subprocess.run([sys.executable, "-m", "sim.cli", "bench", name, *args], cwd=tree, env=env,
                          capture_output=True, text=True)
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if done.returncode != 0 or not lines:
        raise RuntimeError(f"bench {name} in {tree} exited {done.returncode}:\n{done.stderr[-3000:]}")
    return flatten(json.loads(lines[-1]))


def flatten(report: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested objects as dotted keys: ``{"a": {"b": 1}}`` -> ``{"a.b": 1}``."""
    flat: dict[str, Any] = {}
    for key, value in report.items():
        if isinstance(value, Mapping):
            flat.update(flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _numeric(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _medians(runs: list[dict[str, Any]]) -> dict[str, float]:
    keys = [key for key in runs[0] if all(_numeric(run.get(key)) for run in runs)]
    return {key: statistics.median(float(run[key]) for run in runs) for key in keys}


def compare(name: str, argv: Sequence[str], ref: str, rounds: int = DEFAULT_ROUNDS) -> dict[str, Any]:
    """Run bench ``name`` with ``argv`` on this tree and on ``ref``'s, alternating ``rounds`` times; the report."""
    tree, commit = baseline_tree(ref)
    load_before = os.getloadavg()[0]
    current_runs, baseline_runs = [], []
    for _ in range(rounds):
        current_runs.append(run_once(REPO_ROOT, name, argv))
        baseline_runs.append(run_once(tree, name, argv))
    try:
        current_commit = _git("rev-parse", "HEAD")
        if _git("status", "--porcelain", "--untracked-files=no"):
            current_commit += "+dirty"
    except ValueError:
        current_commit = "unknown"
    return {
        "bench": name, "args": list(argv), "rounds": rounds,
        "baseline_ref": ref, "baseline_commit": commit, "current_commit": current_commit,
        "loadavg_before": round(load_before, 2), "loadavg_after": round(os.getloadavg()[0], 2),
        **summarise(current_runs, baseline_runs),
    }


def summarise(current_runs: list[dict[str, Any]], baseline_runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Medians per numeric field on each side, their ratios, the fields the baseline lacks, the rest."""
    current, baseline = _medians(current_runs), _medians(baseline_runs)
    return {
        "current": current, "baseline": baseline,
        "ratio": {key: current[key] / baseline[key] for key in current if baseline.get(key)},
        "absent_in_baseline": sorted(key for key in current if key not in baseline),
        "other": {key: value for key, value in current_runs[-1].items() if not _numeric(value)},
    }
