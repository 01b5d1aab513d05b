"""Perception uncertainty beyond the FOV: the training pool's scene test (paper, Experimental Setup)."""

from __future__ import annotations

import dataclasses

from scenarios.uncertainty import lanes_into_path, view_blocked_into_path
from tests.scenarios.crossroads import CROSS_LANE, EGO_LANE, FAR_LANE, crossroads_scenario


def test_the_crossing_lane_leads_into_the_path_and_the_building_hides_it():
    scene = crossroads_scenario(with_hidden_car=False)  # no logged interaction at all
    lanes = lanes_into_path(scene, 0)
    # The northbound lane crosses the ego's path; the ego's own lane is parallel; the far lane never meets it.
    assert CROSS_LANE in lanes and EGO_LANE not in lanes and FAR_LANE not in lanes
    blocked, evidence = view_blocked_into_path(scene, 0)
    assert blocked and evidence["steps_blocked"] >= 1 and evidence["longest_hidden_m"] >= 5.0


def test_without_the_building_nothing_on_the_crossing_lane_is_hidden():
    scene = crossroads_scenario(with_hidden_car=False)
    open_map = scene.replace(road_map=dataclasses.replace(scene.road_map, occluders=()))
    blocked, evidence = view_blocked_into_path(open_map, 0)
    assert not blocked and evidence["steps_blocked"] == 0


def test_the_training_pool_option_leaves_the_default_corpus_hash_alone():
    import pytest

    from sim.corpus import CorpusConfig

    assert "pool" not in CorpusConfig().to_dict()  # corpora built before the option keep their key
    assert CorpusConfig(pool="view_uncertainty").to_dict()["pool"] == "view_uncertainty"
    with pytest.raises(ValueError, match="pool"):
        CorpusConfig(pool="everything")


def test_the_pool_ego_is_drawn_without_regard_to_interactions():
    import numpy as np

    from scenarios.selection import SelectionConfig
    from scenarios.uncertainty import pool_ego

    scene = crossroads_scenario()  # the ego (track 0) has an occluded crossing with the hidden car (track 1)
    picks = set()
    for seed in range(6):
        choice, evidence = pool_ego(scene, SelectionConfig(), np.random.default_rng(seed))
        assert evidence["steps_blocked"] >= 1 and "training pool" in choice.reason
        picks.add(choice.ego_index)
    assert 0 in picks  # the ego qualifies; whoever is drawn, interactions are recorded, not required
    open_map = scene.replace(road_map=dataclasses.replace(scene.road_map, occluders=()), tracks=scene.tracks)
    assert pool_ego(crossroads_scenario(with_hidden_car=False).replace(road_map=open_map.road_map),
                    SelectionConfig(), np.random.default_rng(0)) is None
