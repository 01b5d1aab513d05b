"""A worker reuses its planners, models, networks and libsumo across episodes, and its rows stay those of a fresh
start: on both protocols, across scenes, seeds and methods, after a failed episode too."""

from __future__ import annotations

import numpy as np
import pytest

from sim.config import ClosedLoopConfig, OpenLoopConfig, RunConfig, run_hidden
from sim.engine import runner
from sim.protocols import closed_loop
from tests.sim.test_closed_loop import _straight_scene

pytestmark = pytest.mark.sumo

TIMINGS = ("wall_time_s", "solve_time_median_ms", "step_median_ms", "traceback")


def _junction_scene():
    """The T-junction of test_closed_loop's fixture (recorded SUMO traffic, traffic lights)."""
    import tempfile

    from networks.convert import convert_scenario
    from scenarios.synthetic import build_map
    from sim.corpora import DEFAULT_CORPUS_SCENES
    from sim.corpus import CorpusConfig, build_scene

    config = CorpusConfig(family="all", n=DEFAULT_CORPUS_SCENES, seed=0, scenes_per_map=5)
    map_scenario = build_map("t_junction", 0, 1)
    scene = build_scene(map_scenario, 14, config, convert_scenario(map_scenario, tempfile.mkdtemp(prefix="riskmap-")))
    assert not isinstance(scene, str), scene
    return scene


def _wrong_way_scene():
    """An ego driving against its only lane: the network converts, SUMO starts, and the episode fails inside it
    (no route under the ego's path)."""
    scene = _straight_scene([(150.0, -8.0), (60.0, 0.0)], "wrong-way")
    return scene


def _same(a: dict, b: dict) -> list[str]:
    def equal(x: object, y: object) -> bool:
        if isinstance(x, float) and isinstance(y, float) and np.isnan(x) and np.isnan(y):
            return True
        return type(x) is type(y) and x == y

    return [k for k in a if k not in TIMINGS and not equal(a[k], b.get(k))] + sorted(set(b) - set(a))


def _episodes(methods: tuple[str, ...]) -> list:
    junction, road, wrong = _junction_scene(), _straight_scene([(0.0, 8.0), (40.0, 6.0)], "road"), _wrong_way_scene()
    config = RunConfig(protocols=("open", "closed"), seeds=(0, 1), hidden=run_hidden(generator="rule", min_placed=0),
                       open_loop=OpenLoopConfig(plan_steps=15), closed_loop=ClosedLoopConfig(max_steps=15))
    order = [(junction, 0), (junction, 1), (road, 0), (wrong, 0), (junction, 0)]
    return [(scene, method, seed, config, protocol) for protocol in ("closed", "open") for scene, seed in order
            for method in methods]


def _check(methods: tuple[str, ...], tmp_path, monkeypatch) -> None:
    from sim.sumo import SumoSimulation

    road_at, lookups = SumoSimulation.road_at, []

    def counted_road_at(self, *args, **kwargs):  # SUMO's convertRoad: route matching's cost
        lookups.append(1)
        return road_at(self, *args, **kwargs)

    monkeypatch.setattr(SumoSimulation, "road_at", counted_road_at)
    episodes = _episodes(methods)
    runner.forget_reused()
    fresh = []
    for k, (scene, method, seed, config, protocol) in enumerate(episodes):
        runner.forget_reused()  # every episode as the first of a new process
        fresh.append(runner.run_episode(scene, method, seed, config, protocol=protocol, out_dir=tmp_path / f"f{k}"))
    from sim.sumo import start_counts

    before, fresh_lookups = start_counts(), len(lookups)
    reused = [runner.run_episode(scene, method, seed, config, protocol=protocol,
                                 out_dir=tmp_path / f"r{k}" if k % 3 == 0 else None)  # some write SUMO's files
              for k, (scene, method, seed, config, protocol) in enumerate(episodes)]
    after = start_counts()
    assert after["reloaded"] - before["reloaded"] >= 2, (before, after)  # libsumo was kept
    # the logged vehicles' routes were matched once per scene and network, not once per episode
    assert 0 < len(lookups) - fresh_lookups < fresh_lookups / 2, (fresh_lookups, len(lookups) - fresh_lookups)
    assert closed_loop._NETWORKS and runner._PLANNERS
    failed = [(row["scenario_id"], row["protocol"]) for row, _ in fresh if row["status"] != "ok"]
    assert failed == [("wrong-way", "closed_loop")] * len(methods), [row["error"] for row, _ in fresh]
    for (a, steps_a), (b, steps_b), episode in zip(fresh, reused, episodes, strict=True):
        assert _same(a, b) == [], (episode[0].scenario_id, episode[1], episode[2], episode[4], _same(a, b))
        assert (steps_a is None) == (steps_b is None)
        for column in steps_a or {}:
            if column != "solve_time_ms":
                np.testing.assert_array_equal(steps_a[column], steps_b[column], err_msg=column)
    runner.forget_reused()


def test_reused_planners_networks_and_libsumo_give_a_fresh_starts_rows(tmp_path, monkeypatch) -> None:
    _check(("noap", "srq-p"), tmp_path, monkeypatch)


@pytest.mark.torch
def test_a_kept_learned_model_gives_a_fresh_starts_rows(tmp_path, monkeypatch) -> None:
    _check(("ours", "opbp"), tmp_path, monkeypatch)  # a kept risk model and a kept predictor
