"""The results store: one Parquet file per episode (episode row + step rows) and a run manifest.

Layout of a run directory::

    RUN_DIR/manifest.json              code version, config and its hash, scenario hashes, seeds, versions
    RUN_DIR/episodes/<key>.parquet     one row per (scenario, method, protocol, seed)
    RUN_DIR/steps/<key>.parquet        one row per step of that episode

Files are written under a name starting with "." and renamed when complete, so a killed writer
never leaves a half file that a directory read would trip over (pyarrow skips dot-files), and a
resumed run knows exactly which episodes are done: those with an episode file. Such temporaries
are removed when the run is resumed. A write that fails (a full disk) raises an OSError naming the file.

One lock rule for runs and sweeps: while a process writes a run or a sweep directory it holds ``DIR/.lock``
(flock; the kernel releases it when the process dies), which names it (command, pid, host, start time, command
line); any other writer of that directory, run or sweep, is refused naming it (``RunLockedError``). A sweep holds
its top directory and each point's. A run into a directory that holds a sweep's results, or a sweep into one
that holds a run's, is refused too, naming what is there (``MixedLayoutError``). Both are ``OutputRefusedError``:
refused before any episode runs.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import re
import uuid
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from scenarios.provenance import TEMPORARY_SUFFIX, atomic_write, code_version, write_text_atomic

MANIFEST_NAME = "manifest.json"
EPISODE_KEY_COLUMNS = ("scenario_id", "method", "protocol", "seed")
_LIBRARIES = ("riskmap", "numpy", "scipy", "pandas", "pyarrow", "casadi", "osqp", "eclipse-sumo", "libsumo",
              "torch", "ray")


def canonical_json(value: Any) -> str:
    """JSON with sorted keys and no whitespace: the text a hash is taken of."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)


def config_hash(config: Mapping[str, Any]) -> str:
    """sha256 (first 16 hex digits) of the canonical JSON of ``config``."""
    return hashlib.sha256(canonical_json(config).encode()).hexdigest()[:16]


def library_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in _LIBRARIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return versions


@dataclass(frozen=True)
class RunManifest:
    """What a run was: enough to trace every row to its code, config, scenes and seeds."""

    run_id: str
    created_utc: str
    code_version: str
    config: dict[str, Any]
    config_hash: str
    scenario_hashes: dict[str, str]
    seeds: tuple[int, ...]
    library_versions: dict[str, str] = field(default_factory=dict)
    model_overlap: dict[str, Any] = field(default_factory=dict)
    """Per shipped learned model, the evaluation scenes of this run it was trained or validated on
    (``sim.engine.overlap.model_overlap``: ``scenes_known``, ``model_scenes``, ``evaluation_scenes_seen``, ``seen``)."""

    @staticmethod
    def create(config: Mapping[str, Any], scenario_hashes: Mapping[str, str],
               seeds: Iterable[int], model_overlap: Mapping[str, Any] | None = None,
               code: str | None = None, libraries: Mapping[str, str] | None = None) -> RunManifest:
        """A new run's manifest; ``code`` and ``libraries``: ``code_version()`` and ``library_versions()`` as the
        caller read them (a sweep reads them once for all its points: two git commands and a dozen package
        metadata reads each time), None reads them now."""
        return RunManifest(run_id=uuid.uuid4().hex[:12], created_utc=datetime.now(UTC).isoformat(),
                           code_version=code if code is not None else code_version(), config=dict(config),
                           config_hash=config_hash(config), scenario_hashes=dict(scenario_hashes),
                           seeds=tuple(int(s) for s in seeds),
                           library_versions=dict(libraries if libraries is not None else library_versions()),
                           model_overlap=dict(model_overlap or {}))

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, sort_keys=True, default=str)

    @staticmethod
    def from_json(text: str) -> RunManifest:
        raw = json.loads(text)
        raw["seeds"] = tuple(raw.get("seeds", ()))
        return RunManifest(**raw)


def episode_key(scenario_id: str, method: str, protocol: str, seed: int) -> str:
    """A file-name-safe key for one episode."""
    raw = f"{scenario_id}__{method}__{protocol}__s{seed}"
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", raw)
    if safe == raw:
        return raw
    return f"{safe}__{hashlib.sha1(raw.encode()).hexdigest()[:8]}"  # two ids that differ only in unsafe characters


LOCK_NAME = ".lock"  # held (flock) by the process writing a run or sweep directory; names it


def _write_parquet_atomic(frame: Any, path: Path) -> None:
    atomic_write(path, lambda temporary: frame.to_parquet(temporary, index=False))


class OutputRefusedError(Exception):
    """An output directory this command may not write: held by another command, or holding the other layout.
    Raised before any episode runs (the CLI's exit status 2)."""


class RunLockedError(OutputRefusedError, OSError):
    """Another process (or command) is writing the directory (the message names it: command, pid, start time)."""


class MixedLayoutError(OutputRefusedError, ValueError):
    """A run into a sweep's directory, or a sweep into a run's (the message names what is there)."""


COMMANDS = ("run", "sweep")
"""The two writers of an output directory, each with its layout: a run's ``manifest.json`` and ``episodes/``, a
sweep's ``sweep.json`` and ``points/`` (one run directory per point, written by the sweep alone)."""

_HELD_LOCKS: dict[Path, tuple[int, int, str]] = {}  # dir -> (lock file descriptor, holds in this process, command)


def _holder_text(command: str) -> str:
    import socket
    import sys

    started = datetime.now(UTC).isoformat(timespec="seconds")
    return (f"riskmap {command}, pid {os.getpid()} on {socket.gethostname()}, started {started}; command line: "
            + " ".join(sys.argv)[:300])


def _acquire_lock(run_dir: Path, command: str = "run") -> None:
    """Hold ``run_dir/.lock`` (flock, released by the kernel when the process dies) for ``command``, or raise
    RunLockedError naming the holder. One rule for runs and sweeps: whoever holds a directory's lock, of either
    command, keeps every other writer out of it."""
    import fcntl

    if command not in COMMANDS:
        raise ValueError(f"unknown writer {command!r}; known: {', '.join(COMMANDS)}")
    key = run_dir.resolve()
    if key in _HELD_LOCKS:
        fd, count, holder = _HELD_LOCKS[key]
        if holder != command:
            raise RunLockedError(f"{run_dir} is in use by riskmap {holder} in this process (pid {os.getpid()}); "
                                 f"a {command} needs another --out")
        _HELD_LOCKS[key] = (fd, count + 1, holder)
        return
    path = run_dir / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as error:
        raise OSError(error.errno, f"cannot open the lock {path}: {error.strerror}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = os.pread(fd, 4096, 0).decode("utf-8", errors="replace").strip() or "an unknown process"
        os.close(fd)
        raise RunLockedError(f"{run_dir} is in use by {holder}; wait for it to end or use another --out") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, _holder_text(command).encode(), 0)
    _HELD_LOCKS[key] = (fd, 1, command)


def _release_lock(run_dir: Path) -> None:
    key = run_dir.resolve()
    if key not in _HELD_LOCKS:
        return
    fd, count, command = _HELD_LOCKS.pop(key)
    if count > 1:
        _HELD_LOCKS[key] = (fd, count - 1, command)
        return
    os.ftruncate(fd, 0)
    os.close(fd)  # releases the flock


def _count(folder: Path, pattern: str) -> int:
    return sum(1 for p in folder.glob(pattern) if not p.name.startswith((".", "_"))) if folder.is_dir() else 0


def refuse_other_layout(out_dir: str | os.PathLike[str], command: str) -> None:
    """Raise MixedLayoutError when ``out_dir`` holds the other command's results (a run's in a sweep's place or
    the other way round), naming what is there."""
    out_dir = Path(out_dir)
    if command == "run" and (is_sweep(out_dir) or (out_dir / POINTS_DIR).is_dir()):
        raise MixedLayoutError(f"{out_dir} holds a sweep ({SWEEP_FILE}, {_count(out_dir / POINTS_DIR, '*')} point "
                               "folder(s)); a run needs another --out (the sweep resumes there)")
    if command == "sweep" and ((out_dir / MANIFEST_NAME).is_file() or (out_dir / "episodes").is_dir()):
        raise MixedLayoutError(f"{out_dir} holds a run ({MANIFEST_NAME}, "
                               f"{_count(out_dir / 'episodes', '*.parquet')} episode file(s)); a sweep needs another "
                               "--out (the run resumes there)")


def check_output(out_dir: str | os.PathLike[str], command: str) -> None:
    """Raise what ``OutputLock(out_dir, command)`` would (held by another writer, the other layout) without
    keeping the lock: a check before work that comes ahead of the lock (building a corpus)."""
    if Path(out_dir).is_dir():
        with OutputLock(out_dir, command):
            pass


class OutputLock:
    """``with OutputLock(out_dir, command):`` holds ``out_dir`` for ``command`` (``run`` or ``sweep``): its lock,
    then the check that it holds no results of the other layout (``refuse_other_layout``). A directory made here
    that is left with nothing but the lock, because what ran in it failed, is removed on the way out."""

    def __init__(self, out_dir: str | os.PathLike[str], command: str) -> None:
        self.out_dir = Path(out_dir)
        self.command = command
        self._made = False

    def __enter__(self) -> OutputLock:
        self._made = not self.out_dir.exists()
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise OSError(error.errno, f"cannot make the directory {self.out_dir}: {error.strerror}") from None
        try:
            _acquire_lock(self.out_dir, self.command)
        except BaseException:
            self._remove_if_empty()
            raise
        try:
            refuse_other_layout(self.out_dir, self.command)
        except BaseException:
            _release_lock(self.out_dir)
            self._remove_if_empty()
            raise
        return self

    def __exit__(self, kind: object, *_: object) -> None:
        _release_lock(self.out_dir)
        if kind is not None:
            self._remove_if_empty()

    def _remove_if_empty(self) -> None:
        if self._made and self.out_dir.is_dir() and {p.name for p in self.out_dir.iterdir()} <= {LOCK_NAME}:
            (self.out_dir / LOCK_NAME).unlink(missing_ok=True)
            self.out_dir.rmdir()


def _scalar(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    return value


class ResultStore:
    """Append-only store of episode results under one run directory."""

    def __init__(self, run_dir: str | os.PathLike[str], command: str = "run") -> None:
        self.run_dir = Path(run_dir)
        self.command = command  # who writes it: a run, or a sweep (one of its points)
        self._locked = False

    @property
    def manifest_path(self) -> Path:
        return self.run_dir / MANIFEST_NAME

    def open(self, manifest: RunManifest) -> RunManifest:
        """Start or resume a run; returns the manifest in force.

        Resuming a directory whose manifest has another config hash raises ``ValueError``: rows of
        two configurations must not mix. The scenario hashes must agree where both name a scene.
        """
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise OSError(error.errno, f"cannot make the run directory {self.run_dir}: {error.strerror}") from None
        if not self._locked:
            _acquire_lock(self.run_dir, self.command)
            self._locked = True
        try:
            refuse_other_layout(self.run_dir, "run")  # a sweep's point is a run directory too
        except MixedLayoutError:
            self.close()
            raise
        self.remove_stale_temporaries()
        if self.manifest_path.exists():
            existing = RunManifest.from_json(self.manifest_path.read_text())
            if existing.config_hash != manifest.config_hash:
                raise ValueError(f"{self.manifest_path}: run was made with config {existing.config_hash}, "
                                 f"this one is {manifest.config_hash}; use another --out directory")
            clashes = [sid for sid, h in manifest.scenario_hashes.items()
                       if existing.scenario_hashes.get(sid, h) != h]
            if clashes:
                raise ValueError(f"{self.manifest_path}: scenario(s) {clashes[:3]} changed "
                                 "since the run began")
            merged = dict(existing.scenario_hashes) | dict(manifest.scenario_hashes)
            seeds = tuple(sorted(set(existing.seeds) | set(manifest.seeds)))
            overlap = manifest.model_overlap or existing.model_overlap  # the latest check of the models
            manifest = RunManifest(**{**asdict(existing), "scenario_hashes": merged, "seeds": seeds,
                                      "model_overlap": overlap})
        write_text_atomic(self.manifest_path, manifest.to_json())
        return manifest

    def close(self) -> None:
        """Release the run directory's lock (taken by ``open``); the store can be opened again."""
        if self._locked:
            _release_lock(self.run_dir)
            self._locked = False

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def remove_stale_temporaries(self) -> list[Path]:
        """Delete what killed writers left (``.<name>.<pid>.tmp``); only while this store holds the lock."""
        if not self._locked:
            raise RuntimeError(f"{self.run_dir}: temporaries are removed only under the run lock (open first)")
        stale = [p for folder in (self.run_dir, self.run_dir / "episodes", self.run_dir / "steps")
                 if folder.is_dir() for p in folder.glob(f".*{TEMPORARY_SUFFIX}")]
        for path in stale:
            path.unlink(missing_ok=True)
        return stale

    def manifest(self) -> RunManifest:
        if not self.manifest_path.exists():
            raise ValueError(f"{self.run_dir}: not a run directory (no {MANIFEST_NAME})")
        return RunManifest.from_json(self.manifest_path.read_text())

    def completed_keys(self) -> set[str]:
        folder = self.run_dir / "episodes"
        if not folder.is_dir():
            return set()
        return {p.stem for p in folder.glob("*.parquet") if not p.name.startswith((".", "_"))}

    def write_episode(self, row: Mapping[str, Any], steps: Mapping[str, np.ndarray] | None = None) -> str:
        """Write one episode row (and its step rows); returns the episode key. Idempotent per key."""
        return self.write_encoded(encode_episode(row, steps))

    def write_encoded(self, encoded: EncodedEpisode) -> str:
        """Write an episode ``encode_episode`` made (maybe in a worker process): its files' bytes as they are."""
        if encoded.steps is not None:
            atomic_write(self.run_dir / "steps" / f"{encoded.key}.parquet",
                         lambda temporary: temporary.write_bytes(encoded.steps))
        # The episode file is written last: its presence means the episode is complete.
        atomic_write(self.run_dir / "episodes" / f"{encoded.key}.parquet",
                     lambda temporary: temporary.write_bytes(encoded.episode))
        return encoded.key


@dataclass(frozen=True)
class EncodedEpisode:
    """An episode's two Parquet files as bytes (``encode_episode``), for ``ResultStore.write_encoded``.

    Attributes:
        key: the episode key (its files' names).
        episode: the episode row's file.
        steps: the step rows' file (None: the episode has none).
    """

    key: str
    episode: bytes
    steps: bytes | None


def _parquet_bytes(frame: Any) -> bytes:
    import io

    buffer = io.BytesIO()
    frame.to_parquet(buffer, index=False)
    return buffer.getvalue()


def encode_episode(row: Mapping[str, Any], steps: Mapping[str, np.ndarray] | None = None) -> EncodedEpisode:
    """The files ``ResultStore.write_episode`` writes for ``row`` and ``steps``, as bytes: a worker encodes its
    episodes, so that the process writing them (a sweep's driver) only puts bytes on disk."""
    import pandas as pd

    missing = [c for c in EPISODE_KEY_COLUMNS if c not in row]
    if missing:
        raise ValueError(f"episode row lacks key column(s) {missing}")
    key = episode_key(*(row[c] for c in EPISODE_KEY_COLUMNS))
    step_bytes = None
    if steps is not None:
        step_frame = pd.DataFrame({k: np.asarray(v) for k, v in steps.items()})
        for position, column in enumerate(EPISODE_KEY_COLUMNS):
            if column not in step_frame:
                step_frame.insert(position, column, row[column])
        step_bytes = _parquet_bytes(step_frame)
    return EncodedEpisode(key, _parquet_bytes(pd.DataFrame([{k: _scalar(v) for k, v in row.items()}])), step_bytes)


def _read_folder(folder: Path) -> Any:
    import pandas as pd

    files = sorted(p for p in folder.glob("*.parquet") if not p.name.startswith((".", "_")))
    if not files:
        return pd.DataFrame()
    return pd.concat([pd.read_parquet(p) for p in files], ignore_index=True)


def load(run_dir: str | os.PathLike[str]) -> Any:
    """Episode rows of a run as a pandas DataFrame, one row per (scenario, method, protocol, seed)."""
    run_dir = Path(run_dir)
    if not (run_dir / MANIFEST_NAME).exists():
        raise ValueError(f"{run_dir}: not a run directory (no {MANIFEST_NAME})")
    frame = _read_folder(run_dir / "episodes")
    if len(frame):
        frame = frame.sort_values(list(EPISODE_KEY_COLUMNS), kind="stable").reset_index(drop=True)
    return frame


def load_steps(run_dir: str | os.PathLike[str]) -> Any:
    """Step rows of a run as a pandas DataFrame (keyed by the episode key columns and ``t_s``)."""
    return _read_folder(Path(run_dir) / "steps")


SWEEP_FILE = "sweep.json"
"""A sweep directory's index (``sim.engine.sweep``): the spec, its points and knob keys, the engine runs."""
POINTS_DIR = "points"


def is_sweep(out_dir: str | os.PathLike[str]) -> bool:
    """Whether ``out_dir`` is a sweep (one results store per point under ``points/``), not a run."""
    return (Path(out_dir) / SWEEP_FILE).is_file()


def sweep_info(out_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """The sweep's index: ``spec``, ``knobs`` (keys), ``points`` (``point_id``, ``knobs``), ``runs``."""
    path = Path(out_dir) / SWEEP_FILE
    if not path.is_file():
        raise ValueError(f"{out_dir}: not a sweep directory (no {SWEEP_FILE})")
    return json.loads(path.read_text())


def point_dirs(out_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """point id -> its run directory, for the points that have one (in the index's order)."""
    root = Path(out_dir) / POINTS_DIR
    return {p["point_id"]: root / p["point_id"] for p in sweep_info(out_dir)["points"]
            if (root / p["point_id"] / MANIFEST_NAME).is_file()}


def load_sweep(out_dir: str | os.PathLike[str]) -> Any:
    """Every episode row of a sweep as one DataFrame, with its ``point_id`` and ``knob.<key>`` columns."""
    import pandas as pd

    frames = [frame for run_dir in point_dirs(out_dir).values() if len(frame := load(run_dir))]
    if not frames:
        return pd.DataFrame()
    frame = pd.concat(frames, ignore_index=True)
    return frame.sort_values(["point_id", *EPISODE_KEY_COLUMNS], kind="stable").reset_index(drop=True)


def json_ready(value: object) -> object:
    """NaN and infinities become null: JSON files and stdout must stay strict JSON for other tools."""
    if isinstance(value, float):
        return value if value == value and abs(value) != float("inf") else None
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    return value
