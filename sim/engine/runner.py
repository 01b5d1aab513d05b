"""Run episodes over scenes, protocols, methods and seeds into a results store; a failing episode becomes a row.

Each episode is a pure function of (scene, protocol, method, seed, config): it returns an episode row
(identity, status, error, metrics, provenance) and its step table; nothing is printed. Episodes run
through ``sim.engine.executor`` (in-process, or on forkserver workers that read their scene from a
``SceneRef``). The store writes one file per episode and skips episodes already written, so an
interrupted run resumes without losing or duplicating a row.
"""

from __future__ import annotations

import importlib
import time
import traceback
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from results.hazard import hazard_step_columns
from results.metrics import MetricContext, compute_metrics, step_table
from results.store import OutputRefusedError, ResultStore, RunManifest, check_output, episode_key
from results.stuck import EgoReference
from scenarios.critical_scenes import scene_hazard
from scenarios.identity import scenario_hash  # a row's scene: one canonical hash, re-exported here
from scenarios.model import Scenario
from scenarios.womd import ReadReport, SceneRef, iter_scenes_with_refs, load_scene
from sim.config import RunConfig
from sim.corpora import resolve_scene_paths
from sim.engine.executor import TaskFailure, run_tasks
from sim.planning.methods import PLANNERS, Planner, make_planner
from sim.protocols import get_protocol
from sim.protocols.hidden_agents import check_placed


def _identity(scenario_id: str, protocol: str, method: str, seed: int, config: RunConfig, code_version: str,
              scene_hash: str) -> dict[str, Any]:
    return {"scenario_id": scenario_id, "method": method, "protocol": protocol, "seed": int(seed), "status": "ok",
            "error": None, "traceback": None, "config_hash": config.hash, "code_version": code_version,
            "scenario_hash": scene_hash, "ttc_cap_s": config.ttc_cap_s}


_PLANNERS: dict[tuple[Any, ...], Planner] = {}  # this process's planners, with their models loaded (kept_planner)
_KEPT_PLANNERS = 32  # planners a process keeps: methods x optimizer and method configs (a sweep's points)


def kept_planner(method: str, config: RunConfig) -> Planner:
    """The planner of ``method`` under ``config``, built once per process and reused by the episodes after.

    A planner forgets its episode at the next one's start (``Planner.reset``, called by the episode loop), so a
    kept one plans as a new one would; it keeps what depends on no episode: its loaded models (risk model,
    predictor checkpoints), a traced network, the optimizer's problem structure. The key is the planner class and
    every field of both configs (their reprs), so another config or a method registered anew gets its own.
    """
    method_config = config.method_config(method)
    key = (PLANNERS.lookup(method), repr(config.optimizer), repr(method_config))
    planner = _PLANNERS.get(key)
    if planner is None:
        planner = make_planner(method, config.optimizer, method_config)
        while len(_PLANNERS) >= _KEPT_PLANNERS:
            _PLANNERS.pop(next(iter(_PLANNERS)))
        _PLANNERS[key] = planner
    return planner


def forget_reused() -> None:
    """Drop everything this process keeps between episodes: planners and their models, converted networks, the idle
    libsumo (the next episode starts as the first of a fresh process does)."""
    from risk.learned import forget_loaded
    from sim.protocols.closed_loop import forget_networks
    from sim.protocols.hidden_agents import forget_generators
    from sim.protocols.open_loop import forget_truths
    from sim.sumo import close_kept

    _PLANNERS.clear()
    _HASHES.clear()
    forget_networks()
    forget_generators()
    forget_truths()
    forget_loaded()
    close_kept()


_HASHES: dict[int, tuple[Scenario, str]] = {}  # this process's scene hashes, by scene object (``_scene_hash``)


def _scene_hash(scenario: Scenario) -> str:
    """``scenario_hash``, once per scene object (an episode without its scene's hash, e.g. from a notebook)."""
    entry = _HASHES.get(id(scenario))
    if entry is None or entry[0] is not scenario:
        while len(_HASHES) >= _WORKER_SCENES:
            _HASHES.pop(next(iter(_HASHES)))
        entry = _HASHES[id(scenario)] = (scenario, scenario_hash(scenario))
    return entry[1]


def run_episode(scenario: Scenario, method: str, seed: int, config: RunConfig, code_version: str = "",
                scene_hash: str = "", protocol: str | None = None, out_dir: str | Path | None = None,
                reuse: bool = True) -> tuple[dict[str, Any], dict[str, np.ndarray] | None]:
    """One episode as (row, steps); an error becomes ``status="failed"`` with the error and traceback.

    ``protocol`` defaults to the config's first; ``out_dir`` receives the files of a protocol that
    writes some (``Protocol.writes_outputs``). ``reuse`` takes the process's kept planner, network and libsumo
    (``kept_planner``; the rows are the same as from fresh ones, which ``forget_reused`` forces); False builds the
    planner anew.
    """
    protocol_name = get_protocol(protocol or config.protocols[0]).name
    row = _identity(scenario.scenario_id, protocol_name, method, seed, config, code_version,
                    scene_hash or (_scene_hash(scenario) if reuse else scenario_hash(scenario)))
    start = time.perf_counter()
    steps = None
    try:
        planner = kept_planner(method, config) if reuse else make_planner(method, config.optimizer,
                                                                           config.method_config(method))
        spec = get_protocol(protocol_name)
        if spec.writes_outputs and out_dir is not None:
            result = spec.run(scenario, planner, seed, config, out_dir=out_dir)
        else:
            result = spec.run(scenario, planner, seed, config)
        log, ego, *extra = result
        row.update(ego_id=int(scenario.tracks.ids[ego.ego_index]), ego_reason=ego.reason,
                   hidden_agents=len(ego.hidden_indices), num_steps=int(log.t_s.shape[0]),
                   scene_hazard=scene_hazard(scenario))
        if extra:
            row.update(extra[0])  # the protocol's own columns (hidden agents, SUMO collisions, ...)
        check_placed(row, config.hidden)  # too few hidden agents placed: a failed row that keeps their columns
        reference = EgoReference(ego.path.xy_m, ego.path.s_m, ego.desired_speed_mps)  # the stuck metrics' yardstick
        context = MetricContext(log, ttc_cap_s=config.ttc_cap_s, reference=reference)  # pairwise TTC once, for both
        row.update(compute_metrics(log, context=context))
        steps = step_table(log, context=context)
        steps.update(hazard_step_columns(log, context=context))  # issue 17's hazard measures
    except Exception as error:  # a sweep never dies because of one episode
        row.update(status="failed", error=f"{type(error).__name__}: {error}", traceback=traceback.format_exc())
    row["wall_time_s"] = time.perf_counter() - start
    return row, steps


@dataclass(frozen=True)
class EpisodeTask:
    """One episode as the executor ships it: a reference to the scene, not the scene."""

    scene: SceneRef
    protocol: str
    method: str
    seed: int
    config: RunConfig
    code_version: str
    scene_hash: str
    method_module: str = ""  # where the method is defined (a worker imports it if not built in)
    run_dir: str = ""  # the run's directory: a protocol's files go to run_dir/<protocol dir>/<episode key>

    @property
    def key(self) -> str:
        return episode_key(self.scene.scenario_id, self.method, self.protocol, self.seed)


_SCENES: dict[SceneRef, Scenario] = {}  # this process's scenes (the parent's, or a worker's recent ones)
_WORKER_SCENES = 16  # scenes a worker keeps (episodes of one scene are submitted together)


def _scene(ref: SceneRef) -> Scenario:
    scenario = _SCENES.get(ref)
    if scenario is None:
        scenario = load_scene(ref)
        while len(_SCENES) >= _WORKER_SCENES:
            _SCENES.pop(next(iter(_SCENES)))
        _SCENES[ref] = scenario
    return scenario


def episode_task(task: EpisodeTask) -> tuple[dict[str, Any], dict[str, np.ndarray] | None]:
    """The executor's unit: read the scene (once per process), run the episode."""
    try:
        if task.method not in PLANNERS and task.method_module:
            importlib.import_module(task.method_module)  # a method registered outside sim.planning.methods
        scenario = _scene(task.scene)
    except Exception as error:
        row = _identity(task.scene.scenario_id, task.protocol, task.method, task.seed, task.config,
                        task.code_version, task.scene_hash)
        row.update(status="failed", error=f"{type(error).__name__}: {error}", traceback=traceback.format_exc())
        return row, None
    out_dir = None
    if task.run_dir and get_protocol(task.protocol).writes_outputs:
        out_dir = Path(task.run_dir) / "sumo" / task.key
    return run_episode(scenario, task.method, task.seed, task.config, task.code_version, task.scene_hash,
                       protocol=task.protocol, out_dir=out_dir)


def _failure_row(task: EpisodeTask, failure: TaskFailure) -> dict[str, Any]:
    row = _identity(task.scene.scenario_id, task.protocol, task.method, task.seed, task.config,
                    task.code_version, task.scene_hash)
    error = failure.error
    if failure.worker_died:
        error = f"the worker process died running this episode ({failure.error})"  # what, in failure.error
    row.update(status="failed", error=error, traceback=failure.traceback)
    return row


class PreflightError(ValueError):
    """What a run refuses before its first episode: a method, checkpoint, sensor, worker count or output."""


def _check_writable(out_dir: Path) -> None:
    """``out_dir`` (or its nearest existing ancestor, where it will be made) takes a file; nothing is left."""
    import tempfile

    if out_dir.exists() and not out_dir.is_dir():
        raise PreflightError(f"output {out_dir}: exists and is not a directory")
    probe_dir = out_dir
    while not probe_dir.exists():
        probe_dir = probe_dir.parent
    if not probe_dir.is_dir():
        raise PreflightError(f"output {out_dir}: {probe_dir} is not a directory")
    try:
        with tempfile.NamedTemporaryFile(dir=probe_dir, prefix=".riskmap-probe-"):
            pass
    except OSError as error:
        raise PreflightError(f"output {out_dir}: cannot write in {probe_dir} ({error.strerror or error})") from None


def preflight(config: RunConfig, out_dir: str | Path, workers: int = 1) -> None:
    """Everything a run can check before its first episode; raises ``PreflightError`` naming what is wrong.

    Checks: ``workers`` >= 1; every method builds with its config, loads its checkpoints (a missing or
    corrupt file is named, as is a missing extra such as torch) and accepts the run's config
    (``Planner.check_run_config``); ``out_dir`` is writable.
    Seeds (>= 0) and the other config fields are checked by ``RunConfig`` itself.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise PreflightError(f"workers must be an integer >= 1, got {workers!r}")
    for method in config.methods:
        try:
            planner = make_planner(method, config.optimizer, config.method_config(method))
            planner.check_run_config(config)
        except KeyError as error:
            raise PreflightError(error.args[0] if error.args else str(error)) from None
        except ValueError as error:
            raise PreflightError(f"method {method}: {error}") from None
        except ImportError as error:
            raise PreflightError(f"method {method}: {needed_extra(error)}") from None
    if config.hidden.generates:
        _check_hidden_generator(config)
    _check_writable(Path(out_dir))
    try:
        check_output(out_dir, "run")  # not a directory another run or a sweep is writing, nor a sweep's
    except OutputRefusedError as error:
        raise PreflightError(str(error)) from None


EXTRAS = {"torch": "ml", "libsumo": "sim", "casadi": "sim", "osqp": "sim", "ray": "ray", "optuna": "falsify",
          "cma": "falsify"}
"""Third-party package -> the extra of ``pyproject.toml`` that installs it."""


def missing_extra(error: ImportError) -> str | None:
    """The one line for an ImportError of a package an extra installs (None for any other import error)."""
    package = (error.name or "").split(".")[0]
    if package not in EXTRAS:
        return None
    return (f"needs {package}, which is not installed (pip install -c requirements.lock -e \".[{EXTRAS[package]}]\"; "
            "the README's commands install every extra)")


def needed_extra(error: ImportError) -> str:
    """``missing_extra``'s line for ``error``, raised during an ``except``; any other import error is raised again
    whole (our own import failed: a bug to see, not an install to fix)."""
    missing = missing_extra(error)
    if missing is None:
        raise error
    return missing


def _check_hidden_generator(config: RunConfig) -> None:
    """The run's hidden-agent generator builds and loads its checkpoint (a corrupt file is named here, not at the
    manifest or in every episode)."""
    from scenarios.generators import make_hidden_generator

    try:
        make_hidden_generator(config.hidden.generator, config.fov, config.hidden.checkpoint)
    except ImportError as error:
        raise PreflightError(f"hidden agents ({config.hidden.generator}): {needed_extra(error)}") from None
    except Exception as error:  # a checkpoint that does not load, whatever the reader raises
        raise PreflightError(f"hidden agents ({config.hidden.generator}): cannot load "
                             f"{config.hidden.checkpoint or 'its default checkpoint'}: {error}") from None


def check_scene_lengths(config: RunConfig, scene_steps: dict[str, int]) -> None:
    """Refuse a ``start_step`` a scene cannot start from (``PreflightError`` naming the field, its value, the
    protocols and the scene's length): every protocol starts the ego there and needs a step after it."""
    start = config.open_loop.start_step
    short = {sid: steps for sid, steps in scene_steps.items() if start > steps - 2}
    if short:
        scene, steps = min(short.items(), key=lambda item: item[1])
        raise PreflightError(
            f"[open_loop] start_step = {start} is past what protocol(s) {', '.join(config.protocols)} can start from "
            f"in {len(short)} of {len(scene_steps)} scene(s): scene {scene!r} has {steps} steps (0..{steps - 1}), "
            f"so start_step must be at most {steps - 2} there")


def run(scene_paths: list[str], out_dir: str | Path, config: RunConfig, progress: bool = True,
        report: ReadReport | None = None, on_error: str = "skip", retry_failed: bool = False,
        workers: int = 1) -> Any:
    """Run every (scene, protocol, method, seed) of ``scene_paths`` into ``out_dir``; returns the episode rows.

    Unreadable records are skipped and listed in ``report`` (``on_error="skip"``); episodes already in
    the store are not re-run, except failed ones with ``retry_failed`` (their row is replaced). With
    ``workers > 1`` episodes run in worker processes; the numbers are the same as in-process.
    """
    import results

    preflight(config, out_dir, workers)  # methods, checkpoints, sensor, workers, output: before any work
    report = report if report is not None else ReadReport()
    refs: list[SceneRef] = []
    hashes: dict[str, str] = {}
    lengths: dict[str, int] = {}
    scene_paths = resolve_scene_paths([str(p) for p in scene_paths], progress)
    for ref, scenario in iter_scenes_with_refs(scene_paths, on_error=on_error, report=report):
        refs.append(ref)
        hashes[scenario.scenario_id] = scenario_hash(scenario)
        lengths[scenario.scenario_id] = scenario.num_steps
        if workers <= 1:
            _SCENES[ref] = scenario  # in-process episodes need not read it again
    if not refs:  # nothing to run: no run directory either
        raise ValueError(f"no readable scene in {' '.join(map(str, scene_paths))}"
                         + (f" ({report.summary()})" if report.skipped else ""))
    counts = Counter(ref.scenario_id for ref in refs)
    duplicates = sorted(sid for sid, count in counts.items() if count > 1)
    if duplicates:
        raise PreflightError(f"scenario id(s) {duplicates[:5]} occur more than once in "
                             f"{' '.join(map(str, scene_paths))}")
    check_scene_lengths(config, lengths)  # before the run directory is made
    store = ResultStore(out_dir)
    from sim.engine.overlap import model_overlap, run_checkpoints

    # every model the run may load against its scenes (sim.engine.overlap); the CLI warns from the manifest
    manifest = RunManifest.create(config.to_dict(), hashes, config.seeds,
                                  model_overlap(hashes, run_checkpoints(config)))
    store.open(manifest)  # locks the directory; rows carry this process's code version, also when resuming
    try:
        _run_tasks(store, manifest, refs, hashes, config, retry_failed, workers, progress, out_dir)
    finally:
        store.close()
        for ref in refs:
            _SCENES.pop(ref, None)
    return results.load(out_dir)


def _run_tasks(store: ResultStore, manifest: RunManifest, refs: list[SceneRef], hashes: dict[str, str],
               config: RunConfig, retry_failed: bool, workers: int, progress: bool, out_dir: str | Path) -> None:
    """Every episode of ``refs`` not yet in ``store`` (``run``'s body, under the run lock)."""
    import results

    done = store.completed_keys()
    if retry_failed and done:
        previous = results.load(out_dir)
        failed = previous[previous["status"] != "ok"]
        done -= {episode_key(r.scenario_id, r.method, r.protocol, r.seed) for r in failed.itertuples()}
    modules = {method: PLANNERS[method].__module__ for method in config.methods}
    tasks = [EpisodeTask(ref, protocol, method, seed, config, manifest.code_version, hashes[ref.scenario_id],
                         modules[method], str(out_dir))
             for protocol in config.protocols for ref in refs for method in config.methods for seed in config.seeds]
    todo = {task.key: task for task in tasks if task.key not in done}

    def write(key: str, result: Any) -> None:
        if isinstance(result, TaskFailure):
            store.write_episode(_failure_row(todo[key], result), None)
        else:
            store.write_episode(*result)

    def postfix(key: str, result: Any) -> str:
        task = todo[key]
        status = "failed" if isinstance(result, TaskFailure) else result[0]["status"]
        return f"{task.scene.scenario_id} {task.protocol} {task.method}: {status}"

    # libsumo can segfault where SUMO over TraCI would only fail: with one worker, episodes of such
    # protocols still run in a worker process (a crash costs its row), the others in this process.
    isolated = {key for key, task in todo.items() if get_protocol(task.protocol).isolated}
    groups = [(todo, False)] if workers > 1 else [({k: t for k, t in todo.items() if k not in isolated}, False),
                                                 ({k: t for k, t in todo.items() if k in isolated}, True)]
    from sim.engine.worker_modules import learned_modules

    preload = ("sim.engine.preload", *learned_modules(config.methods))  # what every episode imports, once
    for group, isolate in groups:
        if group:
            run_tasks(episode_task, group, workers=workers, progress=progress, desc="episodes", unit="ep",
                      on_result=write, postfix=postfix, preload=preload, keep=False, isolate=isolate)
