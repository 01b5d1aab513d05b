"""The occlusion-critical families' knobs and benign twins (issue 28 item 3, issue 31's search space)."""

from __future__ import annotations

import numpy as np
import pytest

from scenarios.critical import CriticalConfig, select_scene
from scenarios.critical_scenes import CRITICAL_KNOBS, CriticalKnobs, build_critical_scene
from scenarios.identity import scenario_hash

SEED = 3


def test_knobs_left_unset_give_the_drawn_scene_bitwise():
    drawn = build_critical_scene("critical_t_junction", SEED, 0)
    assert scenario_hash(build_critical_scene("critical_t_junction", SEED, 0, knobs=CriticalKnobs())) == \
        scenario_hash(drawn)
    assert "knobs" not in drawn.metadata and "twin" not in drawn.metadata


def test_a_set_knob_moves_its_value_and_nothing_else():
    drawn = build_critical_scene("critical_narrow_road", SEED, 0)
    moved = build_critical_scene("critical_narrow_road", SEED, 0, knobs=CriticalKnobs(interactor_delay_s=1.5))
    a, b = drawn.metadata["script"], moved.metadata["script"]
    assert b["interactor_arrival_s"] == pytest.approx(b["ego_nominal_arrival_s"] + 1.5)
    for key in ("ego_start_speed_mps", "ego_nominal_arrival_s", "interactor_speed_mps", "ego_lane_ids"):
        assert a[key] == b[key], key
    np.testing.assert_array_equal(drawn.tracks.xy_m[0, 0], moved.tracks.xy_m[0, 0])  # the ego starts where it did
    assert moved.scenario_id != drawn.scenario_id
    assert moved.metadata["knobs"]["set"] == {"interactor_delay_s": 1.5}


def test_the_removed_twin_drops_the_interactor_and_keeps_every_other_track():
    drawn = build_critical_scene("critical_left_turn", SEED, 0)
    twin = build_critical_scene("critical_left_turn", SEED, 0, knobs=CriticalKnobs(twin="removed"))
    assert list(twin.tracks.ids) == [i for i in drawn.tracks.ids if i != 101]
    np.testing.assert_array_equal(twin.tracks.xy_m, drawn.tracks.xy_m[[0, 2]])  # ego and the waiting occluder
    assert twin.metadata["twin"] == {"kind": "removed", "of": drawn.scenario_id}
    assert not select_scene(twin, CriticalConfig()).kept


def test_the_shifted_twin_passes_the_conflict_out_of_conflict_time():
    knobs = CriticalKnobs(twin="shifted")
    twin = build_critical_scene("critical_t_junction", SEED, 0, knobs=knobs)
    script = twin.metadata["script"]
    assert script["interactor_arrival_s"] == pytest.approx(script["ego_nominal_arrival_s"] - knobs.twin_shift_s)
    verdict = select_scene(twin, CriticalConfig())
    assert not verdict.kept


def test_knobs_are_refused_by_name_outside_their_domain():
    typo = r"unknown scene knob knobs\.'interactor_dealy_s'.*did you mean 'interactor_delay_s'"
    with pytest.raises(ValueError, match=typo):
        CriticalKnobs.from_dict({"interactor_dealy_s": 1.0})
    low, high = CRITICAL_KNOBS["interactor_delay_s"].low, CRITICAL_KNOBS["interactor_delay_s"].high
    with pytest.raises(ValueError, match=rf"knobs.interactor_delay_s = 9.0 is outside \[{low:g}, {high:g}\] s"):
        CriticalKnobs(interactor_delay_s=9.0)
    with pytest.raises(ValueError, match="not one of"):
        CriticalKnobs(twin="gone")
    with pytest.raises(ValueError, match="applies to critical_left_turn only"):
        build_critical_scene("critical_t_junction", SEED, 0, knobs=CriticalKnobs(occluder_setback_m=2.0))
