"""The occlusion-critical selection (``scenarios.critical``) and the families it keeps scenes of."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from scenarios.critical import TESTS, CriticalConfig, mark_selected, nominal_progress, select_scene, selection_row
from scenarios.critical_scenes import CRITICAL_FAMILIES, build_critical_scene, critical_map
from scenarios.selection import CONFLICT_TYPES, stored_choice

SEED = 5  # no corpus uses it


def _kept(family: str, tries: int = 6):
    for attempt in range(tries):
        try:
            scene = build_critical_scene(family, SEED, 0, attempt)
        except ValueError:
            continue
        selection = select_scene(scene)
        if selection.kept and selection.ego_index == scene.sdc_index:
            return scene, selection
    pytest.fail(f"no attempt of {family} gave a kept scene")


@pytest.mark.parametrize("family", list(CRITICAL_FAMILIES))
def test_a_kept_scene_has_an_occluded_interactor_that_meets_every_threshold(family) -> None:
    _, selection = _kept(family)
    config = CriticalConfig()
    best = selection.interactors[0]
    assert best.failed == "" and best.passed == len(TESTS)
    assert best.interaction_type in CONFLICT_TYPES
    assert best.conflict_gap_m < config.conflict_distance_m
    assert best.time_gap_s <= config.max_time_gap_s + 1e-9
    assert best.hidden_s >= config.min_hidden_s - 1e-9
    assert best.visible_lead_s <= config.max_visible_lead_s + 1e-9
    # the hidden interval ends at the first-visible time, before the agent reaches the conflict
    assert math.isclose(best.hidden_from_s + best.hidden_s, best.hidden_to_s, abs_tol=1e-9)
    assert best.hidden_to_s <= best.other_arrival_s + 1e-9


def _buildable(family: str, index: int) -> list[int]:
    out = []
    for attempt in range(8):
        try:
            build_critical_scene(family, SEED, index, attempt)
            out.append(attempt)
        except ValueError:
            pass
    return out


def test_the_same_arguments_give_the_same_scene_and_the_map_does_not_depend_on_the_attempt() -> None:
    index = next(i for i in range(6) if len(_buildable("critical_t_junction", i)) >= 2)
    first, second = _buildable("critical_t_junction", index)[:2]
    a = build_critical_scene("critical_t_junction", SEED, index, first)
    b = build_critical_scene("critical_t_junction", SEED, index, first)
    np.testing.assert_array_equal(a.tracks.xy_m, b.tracks.xy_m)
    assert a.metadata_json == b.metadata_json
    c = build_critical_scene("critical_t_junction", SEED, index, second)
    assert c.metadata["map_scenario_id"] == a.metadata["map_scenario_id"] == critical_map(
        "critical_t_junction", SEED, index).scenario_id
    assert not np.array_equal(a.tracks.xy_m, c.tracks.xy_m)


def test_the_logged_ego_lets_the_interactor_pass_and_drives_through_the_conflict() -> None:
    scene, selection = _kept("critical_narrow_road")
    tracks = scene.tracks
    ego, other = scene.sdc_index, selection.interactors[0].other_index
    both = tracks.valid[ego] & tracks.valid[other]
    gap = np.linalg.norm(tracks.xy_m[ego, both] - tracks.xy_m[other, both], axis=1)
    assert gap.min() > 3.0  # the log itself has no collision
    conflict = np.asarray(selection.interactors[0].conflict_xy_m)
    assert np.linalg.norm(tracks.xy_m[ego, tracks.valid[ego]] - conflict, axis=1).min() < 1.0


def test_nominal_progress_goes_to_the_speed_limit_at_the_comfortable_acceleration() -> None:
    scene, _ = _kept("critical_consecutive")
    config = CriticalConfig()
    nominal = nominal_progress(scene, scene.sdc_index, config)
    speed = np.diff(nominal.s_m) / scene.dt_s
    assert np.all(np.abs(np.diff(speed)) <= config.nominal_accel_mps2 * scene.dt_s + 1e-9)
    assert speed[-1] == pytest.approx(nominal.desired_speed_mps, abs=0.2)


def test_the_evidence_is_stored_and_the_episodes_read_the_ego_from_it() -> None:
    scene, selection = _kept("critical_left_turn")
    marked = mark_selected(scene, selection)
    evidence = marked.metadata["critical_selection"]
    assert evidence["kept"] and evidence["interactors"][0]["other_id"] == selection.interactors[0].other_id
    for key in ("hidden_from_s", "hidden_to_s", "first_visible_s", "conflict_xy_m", "time_gap_s", "interaction_type"):
        assert key in evidence["interactors"][0]
    choice = stored_choice(marked)
    assert choice is not None and choice.ego_index == scene.sdc_index
    assert {i.other_id for i in choice.interactions} == {i.other_id for i in selection.interactors}


def test_a_scene_without_occlusion_is_left_out_with_the_test_it_failed() -> None:
    scene, _ = _kept("critical_t_junction")
    no_occluders = scene.replace(road_map=dataclasses.replace(scene.road_map, occluders=()))
    verdict = select_scene(no_occluders, dataclasses.replace(CriticalConfig(), egos="sdc"))
    assert not verdict.kept
    assert verdict.nearest is not None and verdict.nearest.failed in ("hidden", "seen_late")
    row = selection_row(verdict, no_occluders)
    assert row["failed"] == verdict.nearest.failed and not row["kept"] and row["tests_passed"] >= 4


def test_a_zero_time_gap_threshold_leaves_the_scene_out_for_the_time_gap() -> None:
    scene, selection = _kept("critical_narrow_road")
    assert selection.interactors[0].time_gap_s > 0  # the scripted arrival times are not step-exact
    verdict = select_scene(scene, dataclasses.replace(CriticalConfig(), egos="sdc", max_time_gap_s=0.0))
    assert not verdict.kept
    assert verdict.nearest.failed == "time_gap" and verdict.nearest.threshold == 0.0


def test_the_real_womd_scene_gets_a_reason(womd_scenario) -> None:
    verdict = select_scene(womd_scenario)
    assert verdict.reason
    assert verdict.kept or verdict.nearest is None or verdict.nearest.failed in TESTS
