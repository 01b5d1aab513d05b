"""The hazard measures of issue 17 (``results.hazard``) on the hand-made log of ``test_metrics``."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from results.hazard import HAZARD_STEP_COLUMNS, format_hazard, hazard_measures, hazard_step_columns
from tests.results.test_metrics import leader_ttc_s, make_log


def test_a_hidden_leader_is_critical_while_unseen_until_a_second_after_it_is_seen() -> None:
    log = make_log()  # the hidden leader is seen from step 20 on
    columns = hazard_step_columns(log)
    critical = leader_ttc_s(log) < 3.0
    unseen = np.arange(log.num_steps) <= 30  # a surprise until a reaction time (1 s, 10 steps) after it is seen
    np.testing.assert_array_equal(columns["hidden_unseen_1s"], unseen)
    np.testing.assert_array_equal(columns["hidden_critical_unseen"], critical & unseen)
    assert columns["hidden_critical_unseen"].any()
    # the leader is ahead and the only agent with a finite TTC: it is the lowest-TTC agent ahead
    np.testing.assert_allclose(columns["ttc_min_ahead_s"], leader_ttc_s(log), atol=1e-9)
    assert columns["ttc_min_ahead_hidden"].all()


def test_a_leader_seen_all_along_is_never_critical_while_unseen() -> None:
    log = make_log()
    visible = log.agent_valid.copy()
    columns = hazard_step_columns(make_log(agent_visible=visible))
    assert not columns["hidden_critical_unseen"][1:].any()  # step 0 has no second before it
    assert not columns["hidden_unseen_1s"][1:].any()


def test_the_measures_count_episodes_and_critical_steps_per_protocol() -> None:
    rows = []
    for seed, visible_from in ((0, 20), (1, 0)):
        log = make_log()
        visible = log.agent_valid.copy()
        visible[0, :visible_from] = False
        columns = hazard_step_columns(make_log(agent_visible=visible))
        frame = pd.DataFrame(columns)
        frame["scenario_id"], frame["seed"], frame["method"], frame["protocol"] = "s", seed, "noap", "open_loop"
        rows.append(frame)
    measures = hazard_measures(pd.concat(rows))["open_loop"]
    assert measures["episodes"] == 2 and measures["episodes_unseen_critical"] == 1
    assert measures["unseen_critical_share"] == pytest.approx(0.5)
    assert measures["hidden_lowest_share"] == pytest.approx(1.0)
    assert "1/2 episodes" in format_hazard({"open_loop": measures})


def test_a_step_table_without_the_columns_is_refused() -> None:
    with pytest.raises(ValueError, match="no column"):
        hazard_measures(pd.DataFrame({"method": ["noap"], "protocol": ["open_loop"]}))
    assert set(HAZARD_STEP_COLUMNS) == set(hazard_step_columns(make_log()))


def test_a_car_that_appears_just_before_a_last_moment_ttc_counts_as_a_surprise() -> None:
    """A turning ego's straight-line TTC becomes finite only at the last moment: seen 0.2 s before a TTC under
    3 s is still a surprise (the old rule, "nothing seen in the second before", called it seen)."""
    log = make_log()
    critical = np.flatnonzero(leader_ttc_s(log) < 3.0)
    visible = log.agent_valid.copy()
    visible[0, :critical[0] - 2] = False  # first seen 2 steps before its TTC drops under 3 s
    columns = hazard_step_columns(make_log(agent_visible=visible))
    assert columns["hidden_critical_unseen"][critical[0]]


def test_the_hazard_line_says_no_critical_steps_instead_of_nan() -> None:
    """A run in which no agent ahead comes within 3 s has no critical step: the line says so (it printed nan %)."""
    frame = pd.DataFrame(hazard_step_columns(make_log()))
    frame["ttc_min_ahead_s"] = np.inf  # nothing ahead on a collision course
    frame["scenario_id"], frame["seed"], frame["method"], frame["protocol"] = "s", 0, "noap", "open_loop"
    measures = hazard_measures(frame)
    assert measures["open_loop"]["critical_ahead_steps"] == 0
    line = format_hazard(measures)
    assert "nan" not in line and "no critical steps" in line
    assert "/1 episodes" in line  # the first measure keeps its count
