"""Run episodes over scenes, methods and seeds into a results store; a failing episode becomes a row.

Each episode is a pure function of (scene, method, seed, config): it returns an episode row (identity,
status, error, metrics, provenance) and its step table; nothing is printed. The store writes one
file per episode and skips episodes already written, so an interrupted run resumes without losing
or duplicating a row.
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
import traceback
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from results.metrics import DEFAULT_TTC_CAP_S, MetricContext, compute_metrics, step_table
from results.store import ResultStore, RunManifest, config_hash, episode_key
from scenarios.model import Scenario
from scenarios.womd import ReadReport, encode_scenario, iter_scenarios
from sim.open_loop import OpenLoopConfig, run_open_loop
from sim.optimizer import OptimizerConfig
from sim.planning import make_planner

PROTOCOL_NAMES = {"open": "open_loop", "open_loop": "open_loop"}


@dataclass(frozen=True)
class RunConfig:
    """Everything that determines a run's numbers (hashed into the manifest and every row)."""

    protocol: str = "open_loop"
    methods: tuple[str, ...] = ("noap",)
    seeds: tuple[int, ...] = (0,)
    ttc_cap_s: float = DEFAULT_TTC_CAP_S
    open_loop: OpenLoopConfig = field(default_factory=OpenLoopConfig)
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)

    def __post_init__(self) -> None:
        from sim.planning import PLANNERS

        if self.protocol not in PROTOCOL_NAMES.values():
            raise ValueError(f"unknown protocol {self.protocol!r}; known: open (the paper's log replay)")
        if not isinstance(self.methods, tuple) or not all(isinstance(m, str) for m in self.methods):
            raise ValueError(f"RunConfig.methods: expected a tuple of names, got {self.methods!r}")
        if not isinstance(self.seeds, tuple) or not all(isinstance(s, int) for s in self.seeds):
            raise ValueError(f"RunConfig.seeds: expected a tuple of ints, got {self.seeds!r}")
        if not self.methods or not self.seeds:
            raise ValueError("RunConfig: give at least one method and one seed")
        object.__setattr__(self, "methods", tuple(m.lower() for m in self.methods))
        unknown = [m for m in self.methods if m not in PLANNERS]
        if unknown:
            raise ValueError(f"RunConfig.methods: unknown method(s) {unknown}; known: {', '.join(sorted(PLANNERS))}")
        if not np.isfinite(self.ttc_cap_s) or self.ttc_cap_s <= 0:
            raise ValueError(f"RunConfig.ttc_cap_s: must be finite and > 0, got {self.ttc_cap_s}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @property
    def hash(self) -> str:
        return config_hash(self.to_dict())


def scenario_hash(scenario: Scenario) -> str:
    """sha256 (16 hex digits) of the scenario's WOMD encoding: a row's scene, exactly."""
    return hashlib.sha256(encode_scenario(scenario)).hexdigest()[:16]


def run_episode(scenario: Scenario, method: str, seed: int, config: RunConfig,
                code_version: str = "", scene_hash: str = "") -> tuple[dict[str, Any], dict[str, np.ndarray] | None]:
    """One episode as (row, steps); an error becomes ``status="failed"`` with the error and traceback."""
    row: dict[str, Any] = {"scenario_id": scenario.scenario_id, "method": method, "protocol": config.protocol,
                           "seed": int(seed), "status": "ok", "error": None, "traceback": None,
                           "config_hash": config.hash, "code_version": code_version,
                           "scenario_hash": scene_hash or scenario_hash(scenario), "ttc_cap_s": config.ttc_cap_s}
    start = time.perf_counter()
    steps = None
    try:
        planner = make_planner(method, config.optimizer)
        log, ego = run_open_loop(scenario, planner, seed=seed, config=config.open_loop)
        row.update(ego_id=int(scenario.tracks.ids[ego.ego_index]), ego_reason=ego.reason,
                   hidden_agents=len(ego.hidden_indices), num_steps=int(log.t_s.shape[0]))
        context = MetricContext(log, ttc_cap_s=config.ttc_cap_s)  # pairwise TTC once, for both
        row.update(compute_metrics(log, context=context))
        steps = step_table(log, context=context)
    except Exception as error:  # a sweep never dies because of one episode
        row.update(status="failed", error=f"{type(error).__name__}: {error}", traceback=traceback.format_exc())
    row["wall_time_s"] = time.perf_counter() - start
    return row, steps


DEFAULT_CORPUS_SCENES = 40


def default_corpus(progress: bool = True, cache_dir: str | Path | None = None) -> Path:
    """The built-in scene corpus (all four families, seed 0), built on first use and cached.

    It lives under ``$RISKMAP_CACHE_DIR/corpus/<config hash>`` (default ``~/.cache/riskmap``); a
    corpus whose manifest is present is complete (the builder writes it last) and is reused.
    """
    import os

    from sim.corpus import CorpusConfig, build_corpus

    config = CorpusConfig(family="all", n=DEFAULT_CORPUS_SCENES, seed=0, scenes_per_map=5)
    root = Path(cache_dir or os.environ.get("RISKMAP_CACHE_DIR") or Path.home() / ".cache" / "riskmap")
    out = root / "corpus" / config_hash(config.to_dict())
    if not (out / "manifest.json").is_file():
        summary = build_corpus(config, out, progress=progress)
        if summary.num_scenes == 0:
            raise ValueError(f"the built-in corpus at {out} has no scene: {summary.rejection_counts}")
    return out


def _episodes(scenes: Iterable[Scenario], config: RunConfig) -> Iterator[tuple[Scenario, str, int]]:
    for scenario in scenes:
        for method in config.methods:
            for seed in config.seeds:
                yield scenario, method, seed


Episode = tuple[bytes, str, int, RunConfig, str, str]  # (encoded scene, method, seed, config, code, hash)


def _run_encoded(episode: Episode) -> tuple[dict[str, Any], dict[str, np.ndarray] | None]:
    """A worker's episode: the scene travels as its WOMD bytes (exact, and cheap to pickle)."""
    from scenarios.womd import decode_scenario

    data, method, seed, config, code, scene_hash = episode
    return run_episode(decode_scenario(data), method, seed, config, code, scene_hash)


def _worker_died_row(episode: Episode, scenario_id: str, error: BaseException) -> dict[str, Any]:
    _, method, seed, config, code, scene_hash = episode
    return {"scenario_id": scenario_id, "method": method, "protocol": config.protocol, "seed": int(seed),
            "status": "failed", "error": f"the worker process died running this episode alone ({error!r})",
            "traceback": None, "config_hash": config.hash, "code_version": code, "scenario_hash": scene_hash,
            "ttc_cap_s": config.ttc_cap_s}


def _run_pooled(work: list[tuple[str, Episode]], workers: int, store: ResultStore, bar: Any,
                episode_fn: Any = _run_encoded) -> None:
    """Episodes on ``workers`` forkserver processes (libsumo-safe, never threads); the parent writes rows.

    A worker killed mid-episode breaks the whole pool, and every episode without a row becomes a suspect:
    suspects then run one at a time in a pool of their own, so an episode that kills its worker there is
    a failed row and the others go on.
    """
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    context = multiprocessing.get_context("forkserver")
    pending = dict(enumerate(work))
    suspects: set[int] = set()

    def done(index: int, row: dict[str, Any], steps: dict[str, np.ndarray] | None) -> None:
        store.write_episode(row, steps)
        scenario_id = pending.pop(index)[0]
        bar.update(1)
        bar.set_postfix_str(f"{scenario_id} {row['method']}: {row['status']}")

    while pending:
        for index in sorted(suspects & set(pending)):
            with ProcessPoolExecutor(max_workers=1, mp_context=context) as alone:
                try:
                    done(index, *alone.submit(episode_fn, pending[index][1]).result())
                except BrokenProcessPool as error:
                    scenario_id, episode = pending[index]
                    done(index, _worker_died_row(episode, scenario_id, error), None)
        suspects.clear()
        if not pending:
            break
        with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
            futures = {pool.submit(episode_fn, episode): index for index, (_, episode) in pending.items()}
            while futures:
                finished, _ = wait(futures, return_when=FIRST_COMPLETED)
                for future in finished:
                    index = futures.pop(future)
                    try:
                        done(index, *future.result())
                    except BrokenProcessPool:
                        suspects.add(index)


def run(scene_paths: list[str], out_dir: str | Path, config: RunConfig, progress: bool = True,
        report: ReadReport | None = None, on_error: str = "skip", retry_failed: bool = False,
        workers: int = 1) -> Any:
    """Run every (scene, method, seed) of ``scene_paths`` into ``out_dir``; returns the episode rows.

    Unreadable records are skipped and listed in ``report`` (``on_error="skip"``); episodes already in
    the store are not re-run, except failed ones with ``retry_failed`` (their row is replaced). With
    ``workers > 1`` episodes run in worker processes; the numbers are the same as in-process.
    """
    from tqdm import tqdm

    import results

    for method in config.methods:
        make_planner(method)  # unknown method names fail before any work
    report = report if report is not None else ReadReport()
    scenes = list(iter_scenarios(scene_paths, on_error=on_error, report=report))
    hashes = {s.scenario_id: scenario_hash(s) for s in scenes}
    counts = Counter(s.scenario_id for s in scenes)
    duplicates = sorted(sid for sid, count in counts.items() if count > 1)
    if duplicates:
        raise ValueError(f"scenario id(s) {duplicates[:5]} occur more than once in {' '.join(map(str, scene_paths))}")
    store = ResultStore(out_dir)
    manifest = RunManifest.create(config.to_dict(), hashes, config.seeds)
    store.open(manifest)  # rows carry this process's code version, also when resuming an older run
    done = store.completed_keys()
    if retry_failed and done:
        previous = results.load(out_dir)
        failed = previous[previous["status"] != "ok"]
        done -= {episode_key(r.scenario_id, r.method, r.protocol, r.seed) for r in failed.itertuples()}
    todo = [(s, m, seed) for s, m, seed in _episodes(scenes, config)
            if episode_key(s.scenario_id, m, config.protocol, seed) not in done]
    bar = tqdm(total=len(todo), desc=f"{config.protocol} episodes", unit="ep", disable=not progress)
    if workers > 1 and len(todo) > 1:
        encoded = {s.scenario_id: encode_scenario(s) for s, _, _ in todo}
        _run_pooled([(s.scenario_id, (encoded[s.scenario_id], m, seed, config, manifest.code_version,
                                      hashes[s.scenario_id])) for s, m, seed in todo],
                    min(workers, len(todo)), store, bar)
    else:
        for scenario, method, seed in todo:
            row, steps = run_episode(scenario, method, seed, config, manifest.code_version,
                                     hashes[scenario.scenario_id])
            store.write_episode(row, steps)
            bar.update(1)
            bar.set_postfix_str(f"{scenario.scenario_id} {method}: {row['status']}")
    bar.close()
    return results.load(out_dir)
