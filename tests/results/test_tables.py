"""Table I: the cap rule, per-scene averaging over seeds, the bootstrap CI, the footer's statements."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from results.tables import (
    PAPER_TABLE_I,
    bootstrap_ci,
    episode_values,
    format_table_one,
    scene_means,
    table_one,
    upgrade_legacy_columns,
)

CAP_S = 100.0
INF = np.inf
NAN = np.nan


def _episodes() -> pd.DataFrame:
    """Method ``noap`` on scenes a, b, c with two seeds each; the second seed of c failed.

    a: ordinary conflicts; b: seed 0 never on a collision course (TTC_min inf, TTC_avg NaN),
    seed 1's minimum lies above the cap (150 s) with no TTC at or below it; c: one good seed.
    """
    rows = [
        # scene, seed, status, ttc_min, ttc_avg, pair fraction, capped avg, risk, static risk, cm
        ("a", 0, "ok", 2.0, 10.0, 0.02, 98.0, 1.0, 2.0, 5),
        ("a", 1, "ok", 4.0, 20.0, 0.04, 96.0, 3.0, 4.0, 7),
        ("b", 0, "ok", INF, NAN, 0.0, 100.0, 0.0, 0.0, 0),
        ("b", 1, "ok", 150.0, NAN, 0.0, 100.0, 0.5, 1.0, 0),
        ("c", 0, "ok", 6.0, 8.0, 0.10, 90.0, 2.0, 3.0, 3),
        ("c", 1, "failed", NAN, NAN, NAN, NAN, NAN, NAN, NAN),
    ]
    frame = pd.DataFrame(rows, columns=["scenario_id", "seed", "status", "ttc_min_s", "ttc_avg_s",
                                        "ttc_pair_fraction", "ttc_avg_capped_s", "risk_score",
                                        "risk_score_static", "critical_moments"])
    frame["method"] = "noap"
    frame["ttc_min_ahead_s"] = frame["ttc_min_s"]
    frame["critical_moments_ahead"] = frame["critical_moments"]
    frame["ttc_avg_conflict_s"] = frame["ttc_avg_s"]
    frame["collision"] = [0, 1, 0, 0, 0, 0]
    frame["collision_at_fault"] = 0
    frame["planner_failures"] = 0
    return frame


def test_cap_rule_for_ttc_min() -> None:
    episodes = _episodes()
    np.testing.assert_array_equal(episode_values(episodes, "ttc_min_s", CAP_S),
                                  [2.0, 4.0, 100.0, 100.0, 6.0, NAN])  # inf and 150 s enter at the cap
    np.testing.assert_array_equal(episode_values(episodes, "ttc_min_finite_s", CAP_S),
                                  [2.0, 4.0, NAN, 100.0, 6.0, NAN])  # no finite TTC: left out
    np.testing.assert_array_equal(episode_values(episodes, "ttc_avg_s", CAP_S), episodes["ttc_avg_s"])
    row = table_one(episodes, CAP_S).iloc[0]
    np.testing.assert_allclose(row["ttc_min_s"], (3.0 + 100.0 + 6.0) / 3)
    np.testing.assert_allclose(row["ttc_min_finite_s"], (3.0 + 100.0 + 6.0) / 3)  # b keeps its 150 s seed
    assert row["ttc_min_none"] == 1 and row["ttc_min_capped"] == 2
    # A lower cap moves every capped value with it.
    low = table_one(episodes, 5.0).iloc[0]
    np.testing.assert_allclose(low["ttc_min_s"], (3.0 + 5.0 + 5.0) / 3)


def test_ttc_avg_leaves_episodes_without_a_conflict_out_and_counts_them() -> None:
    row = table_one(_episodes(), CAP_S).iloc[0]
    np.testing.assert_allclose(row["ttc_avg_s"], (15.0 + 8.0) / 2)  # scene b has no TTC_avg at all
    assert row["ttc_avg_s_scenes"] == 2 and row["ttc_avg_none"] == 2
    np.testing.assert_allclose(row["ttc_avg_capped_s"], (97.0 + 100.0 + 90.0) / 3)
    np.testing.assert_allclose(row["ttc_pair_fraction"], (0.03 + 0.0 + 0.10) / 3)


def test_seeds_are_averaged_within_a_scene_before_the_scenes() -> None:
    episodes = _episodes()
    np.testing.assert_allclose(scene_means(episodes[episodes["status"] == "ok"], "risk_score", CAP_S).to_numpy(),
                               [2.0, 0.25, 2.0])
    row = table_one(episodes, CAP_S).iloc[0]
    assert row["episodes"] == 6 and row["failed"] == 1 and row["scenes"] == 3
    np.testing.assert_allclose(row["risk_score"], (2.0 + 0.25 + 2.0) / 3)
    np.testing.assert_allclose(row["risk_score_static"], (3.0 + 0.5 + 3.0) / 3)
    np.testing.assert_allclose(row["critical_moments"], (6.0 + 0.0 + 3.0) / 3)
    assert row["collision"] == 1.0
    # Repeating a deterministic method's seeds changes neither the mean nor the CI.
    ok = episodes[episodes["status"] == "ok"]
    tripled = pd.concat([ok, ok.assign(seed=ok["seed"] + 10), ok.assign(seed=ok["seed"] + 20)])
    again = table_one(tripled, CAP_S).iloc[0]
    for column in ("risk_score", "risk_score_ci_low", "risk_score_ci_high", "ttc_min_s", "ttc_avg_s"):
        np.testing.assert_allclose(again[column], row[column], rtol=1e-12)
    # The CI is the bootstrap of the scene means.
    assert (row["risk_score_ci_low"], row["risk_score_ci_high"]) == bootstrap_ci(np.array([2.0, 0.25, 2.0]))


@pytest.mark.parametrize("size, level", [(7, 0.95), (40, 0.95), (25, 0.9)])
def test_bootstrap_ci_matches_scipy_percentile_bootstrap(size: int, level: float) -> None:
    values = np.random.default_rng(size).gamma(2.0, 1.5, size)
    reference = stats.bootstrap((values,), np.mean, confidence_level=level, n_resamples=2000,
                                method="percentile", rng=np.random.default_rng(3), vectorized=True)
    ours = bootstrap_ci(values, level=level, resamples=2000, seed=3)
    np.testing.assert_allclose(ours, (reference.confidence_interval.low, reference.confidence_interval.high),
                               rtol=1e-12)


def test_bootstrap_ci_edge_cases_and_a_hand_written_reference() -> None:
    assert all(np.isnan(bootstrap_ci(np.array([NAN, INF]))))
    assert bootstrap_ci(np.array([3.0, NAN])) == (3.0, 3.0)
    values = np.array([1.0, 2.0, 4.0, 8.0])
    rng = np.random.default_rng(0)
    means = np.array([values[rng.integers(0, 4, 4)].mean() for _ in range(2000)])  # one resample at a time
    np.testing.assert_allclose(bootstrap_ci(values), np.percentile(means, [2.5, 97.5]), rtol=1e-12)


def test_paper_numbers_are_beside_ours_not_in_place_of_them() -> None:
    episodes = _episodes()
    row = table_one(episodes, CAP_S).iloc[0]
    assert row["paper_ttc_avg_s"] == PAPER_TABLE_I["noap"]["ttc_avg_s"]
    assert row["ttc_avg_s"] != row["paper_ttc_avg_s"]
    other = table_one(episodes.assign(method="mine"), CAP_S).iloc[0]
    assert np.isnan(other["paper_ttc_min_s"]) and other["ttc_min_s"] == row["ttc_min_s"]


def test_footer_states_both_ttc_avg_definitions_and_the_cap_rule() -> None:
    text = format_table_one(table_one(_episodes(), CAP_S), CAP_S, explain=True)
    assert "enters at the cap 100 s; no finite TTC: noap 1 of 5" in text
    assert "finite TTCs <= 100 s" in text and "episodes with none, left out: noap 2" in text
    assert "Cap-substituted mean (never-meeting pairs at 100 s): noap 95.67 s" in text
    assert "share of pairs with one: noap 4.3 %" in text
    assert "static field" in text and "noap 2.17" in text
    assert format_table_one(table_one(_episodes().iloc[:0], CAP_S), CAP_S) == "no episodes"


def test_rows_of_an_older_run_are_read_with_their_old_meaning() -> None:
    old = pd.DataFrame({"scenario_id": ["a", "b"], "method": "noap", "status": "ok", "ttc_min_s": [1.0, 2.0],
                        "ttc_avg_s": [95.0, 97.0], "ttc_avg_conflict_s": [9.0, 11.0], "risk_score": [1.0, 3.0],
                        "critical_moments": [1, 2]})
    upgraded = upgrade_legacy_columns(old)
    assert upgraded["ttc_avg_capped_s"].tolist() == [95.0, 97.0]
    assert upgraded["ttc_avg_s"].tolist() == [9.0, 11.0]
    assert upgraded["risk_score_static"].tolist() == [1.0, 3.0] and upgraded["risk_score"].isna().all()
    row = table_one(old, CAP_S).iloc[0]
    assert row["ttc_avg_s"] == 10.0 and row["ttc_avg_capped_s"] == 96.0 and np.isnan(row["risk_score"])
    new = _episodes()
    assert upgrade_legacy_columns(new) is new  # newer rows pass unchanged


def test_table_one_refuses_a_bad_cap() -> None:
    with pytest.raises(ValueError, match="ttc_cap_s"):
        table_one(_episodes(), np.inf)


def test_table_one_holds_progress_beside_safety_with_a_unit_on_every_header() -> None:
    """A safer row that only drives less must show it: progress in m and as a share of NOAP's, paired."""
    from results.tables import AT_FAULT_HEADERS, PROGRESS_HEADERS, TABLE_I_HEADERS

    noap = _episodes().assign(progress_m=[40.0, 44.0, 30.0, 30.0, 50.0, NAN])
    slow = noap.assign(method="slow", progress_m=noap["progress_m"] / 2)  # half of NOAP's on every scene
    table = table_one(pd.concat([noap, slow], ignore_index=True), CAP_S).set_index("method")
    np.testing.assert_allclose(table.loc["noap", "progress_m"], (42.0 + 30.0 + 50.0) / 3)
    slow_row = table.loc["slow"]
    assert slow_row["progress_m_ci_low"] <= slow_row["progress_m"] <= slow_row["progress_m_ci_high"]
    np.testing.assert_allclose(table.loc["slow", ["progress_share_noap", "progress_share_noap_ci_low",
                                                  "progress_share_noap_ci_high"]].to_numpy(float), 0.5, atol=1e-9)
    assert table.loc["noap", "progress_share_noap"] == 1.0
    assert (table["episodes"] == 6).all() and (table["scenes"] == 3).all()
    headers = [*TABLE_I_HEADERS.values(), *AT_FAULT_HEADERS.values(), *PROGRESS_HEADERS.values()]
    assert all(re.search(r"\[[^\]]+\]$", h) for h in headers), headers
    text = format_table_one(table.reset_index(), CAP_S)
    assert "Progress [m]" in text and "Progress [% of NOAP]" in text and "Risk Score [m]" in text
    slow_line = [line for line in text.splitlines() if line.startswith("open     slow")][1]
    assert " 50.0 [ 50.0,  50.0]" in slow_line
    assert "eps" in text and "scn" in text  # episodes and scenes, the CIs' n, both counted


def test_the_terminal_table_has_one_line_for_its_rules_and_explain_gives_them() -> None:
    table = table_one(_episodes(), CAP_S)
    short, long = format_table_one(table, CAP_S), format_table_one(table, CAP_S, explain=True)
    assert "--explain" in short and "Cap rule" not in short and max(len(x) for x in short.splitlines()[-1:]) < 200
    assert "Cap rule" in long and "Fieller" in long and len(long.splitlines()) > len(short.splitlines()) + 5


def test_table_one_holds_the_stuck_rate_beside_progress() -> None:
    noap = _episodes().assign(progress_m=40.0, stuck=0.0)
    frozen = noap.assign(method="frozen", progress_m=5.0, stuck=[1.0, 1.0, 1.0, 1.0, 0.0, 0.0])
    table = table_one(pd.concat([noap, frozen], ignore_index=True), CAP_S).set_index("method")
    assert table.loc["noap", "stuck"] == 0.0
    assert table.loc["frozen", "stuck"] == pytest.approx((1.0 + 1.0 + 0.0) / 3)  # per-scene means, then over scenes
    assert "Stuck [share]" in format_table_one(table.reset_index(), CAP_S)
    assert "stuck" not in table_one(_episodes(), CAP_S)  # a run from before the column
