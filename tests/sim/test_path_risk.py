"""The path-risk diagnostic on two real critical scenes: both shipped maps, both bands, steps split by approach."""

from __future__ import annotations

import numpy as np
import pytest

from sim.engine.path_risk import format_profile, path_risk_profile


def test_both_maps_get_each_band_and_every_planning_step_is_counted_once(tmp_path) -> None:
    from sim.corpus import CorpusConfig, build_corpus

    shards = build_corpus(CorpusConfig(family="critical", n=2, seed=4711, scenes_per_map=1, workers=0),
                          tmp_path / "val", progress=False, cache_dir=tmp_path / "cache").shards
    profile = path_risk_profile([str(s) for s in shards])
    assert profile["scenes"] == 2 and profile["approach_steps"] > 0 and profile["other_steps"] > 0
    keys = {(b["model"], b["band"]) for b in profile["bands"]}
    assert keys == {(m, band) for m in ("learned-raw", "learned-augmented")
                    for band in ("0-15 m", "15-40 m", "max 0-40 m")}
    for b in profile["bands"]:
        assert 0.0 <= b["approach"] <= 1.0 and 0.0 <= b["other"] <= 1.0 and np.isfinite(b["ratio"])
    assert "approach steps" in format_profile(profile)


def test_scenes_without_a_hidden_agent_coming_into_view_are_refused(tmp_path) -> None:
    from scenarios.womd import write_scenarios
    from tests.sim.test_open_loop import _scene, _track

    path = tmp_path / "plain.tfrecord"
    write_scenarios(path, [_scene([_track(0.0, 0.0, 8.0, 0.0), _track(60.0, 0.0, 1.0, 0.0)], scenario_id="plain")])
    with pytest.raises(ValueError, match="no approach step"):
        path_risk_profile([str(path)])
