"""Per-scene paired differences of a run's methods."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from results.tables import paired_differences


def _episodes() -> pd.DataFrame:
    rows = []
    for scene, (a, b) in enumerate([(3.0, 1.0), (2.0, 2.0), (1.0, 4.0), (np.inf, 5.0)]):
        for seed in (0, 1):  # two seeds per scene, averaged first
            rows.append({"scenario_id": f"s{scene}", "method": "ours", "seed": seed, "status": "ok",
                         "ttc_min_s": a, "critical_moments": 1.0 + seed, "ttc_pair_fraction": 0.1})
            rows.append({"scenario_id": f"s{scene}", "method": "noap", "seed": seed, "status": "ok",
                         "ttc_min_s": b, "critical_moments": 1.0, "ttc_pair_fraction": 0.1})
    rows.append({"scenario_id": "s9", "method": "ours", "seed": 0, "status": "failed", "ttc_min_s": 0.0,
                 "critical_moments": 99.0, "ttc_pair_fraction": 0.1})
    return pd.DataFrame(rows)


def test_paired_differences_per_scene_with_the_cap():
    table = paired_differences(_episodes(), [("ours", "noap")], ttc_cap_s=10.0,
                               columns=("ttc_min_s", "critical_moments"))
    ttc = table[table.metric == "ttc_min_s"].iloc[0]
    # differences +2, 0, -3 and (cap 10) - 5 = +5; the failed episode's scene has no pair.
    assert ttc.scenes == 4 and (ttc.higher, ttc.equal, ttc.lower) == (2, 1, 1)
    assert ttc.mean_diff == pytest.approx(1.0) and ttc.median_diff == pytest.approx(1.0)
    assert ttc.ci_low <= ttc.mean_diff <= ttc.ci_high
    cm = table[table.metric == "critical_moments"].iloc[0]
    assert cm.mean_diff == pytest.approx(0.5) and cm.higher == 4


def test_paired_differences_refuses_an_unknown_method():
    with pytest.raises(ValueError, match="'opbp'"):
        paired_differences(_episodes(), [("opbp", "noap")], ttc_cap_s=10.0)


def test_hidden_critical_scenes_are_those_where_the_method_met_a_hidden_agent_closely():
    from results.tables import hidden_critical_scenes

    episodes = _episodes()
    episodes["hidden_ttc_min_s"] = np.where(episodes["scenario_id"].isin(["s1", "s3"]), 2.0, np.inf)
    episodes.loc[(episodes.scenario_id == "s3") & (episodes.method == "noap"), "hidden_ttc_min_s"] = 4.0
    assert hidden_critical_scenes(episodes, "noap") == ["s1"]
    assert hidden_critical_scenes(episodes, "ours") == ["s1", "s3"]
    assert hidden_critical_scenes(episodes.drop(columns="hidden_ttc_min_s"), "noap") == []


def test_paired_figure_draws_one_panel_per_metric(tmp_path):
    from results.plots import paired_figure

    table = paired_differences(_episodes(), [("ours", "noap")], ttc_cap_s=10.0,
                               columns=("ttc_min_s", "critical_moments"))
    path = paired_figure(table, tmp_path / "paired.png", title="toy")
    assert path.is_file() and path.stat().st_size > 1000


def _two_protocols() -> pd.DataFrame:
    """noap, ours and full-obs on 4 scenes under both protocols; the closed loop's numbers differ in sign."""
    rows = []
    for protocol, sign in (("open_loop", 1.0), ("closed_loop", -1.0)):
        for scene in range(4):
            for method, value in (("noap", 2.0), ("ours", 2.0 + sign * (1.0 + scene)), ("full-obs", 2.0 + 4.0 * sign)):
                rows.append({"scenario_id": f"s{scene}", "method": method, "protocol": protocol, "seed": 0,
                             "status": "ok", "ttc_min_s": value, "critical_moments": 1.0, "ttc_pair_fraction": 0.1,
                             "hidden_ttc_min_s": 1.0 if (protocol, scene) == ("open_loop", 0) else np.inf})
    return pd.DataFrame(rows)


def test_a_mixed_run_is_paired_protocol_by_protocol():
    table = paired_differences(_two_protocols(), [("ours", "noap")], ttc_cap_s=10.0, columns=("ttc_min_s",))
    by_protocol = table.set_index("protocol")
    assert sorted(by_protocol.index) == ["closed_loop", "open_loop"]
    # +1..+4 in the open loop, -1..-4 in the closed loop: averaged together they would cancel to 0.
    assert by_protocol.loc["open_loop", "mean_diff"] == pytest.approx(2.5)
    assert by_protocol.loc["closed_loop", "mean_diff"] == pytest.approx(-2.5)
    assert (by_protocol["scenes"] == 4).all()


def test_a_pair_is_reported_only_where_both_methods_ran():
    episodes = _two_protocols()
    episodes = episodes[~((episodes.method == "ours") & (episodes.protocol == "closed_loop"))]
    table = paired_differences(episodes, [("ours", "noap")], ttc_cap_s=10.0, columns=("ttc_min_s",))
    assert list(table["protocol"]) == ["open_loop"]


def _counts(spread: float = 0.0) -> pd.DataFrame:
    """noap, ours and full-obs on 4 scenes, both protocols: at-fault critical moments (a count), noap 10 a scene,
    full-obs 10 - 4 (open) / 10 + 4 (closed), ours 1..4 steps fewer (open) / more (closed); ``spread`` adds
    +-spread to full-obs scene by scene."""
    rows = []
    for protocol, sign in (("open_loop", -1.0), ("closed_loop", 1.0)):
        for scene in range(4):
            wobble = spread * (1 if scene % 2 else -1)
            for method, value in (("noap", 10.0), ("ours", 10.0 + sign * (1.0 + scene)),
                                  ("full-obs", 10.0 + 4.0 * sign + wobble)):
                rows.append({"scenario_id": f"s{scene}", "method": method, "protocol": protocol, "seed": 0,
                             "status": "ok", "critical_moments_at_fault": value, "ttc_min_s": 1.0})
    return pd.DataFrame(rows)


def test_gap_closed_is_the_share_of_the_noap_to_bound_gap_with_fiellers_ci():
    from results.tables import fieller_ratio_ci, gap_closed

    table = gap_closed(_counts(), ttc_cap_s=10.0, columns=("critical_moments_at_fault",)).set_index("protocol")
    # ours - noap = 1..4 steps (mean 2.5), full-obs - noap = 4 everywhere: 62.5 % of the gap, in both protocols.
    for protocol, gap in (("open_loop", -4.0), ("closed_loop", 4.0)):
        row = table.loc[protocol]
        assert row["method"] == "ours" and row["gap"] == pytest.approx(gap) and row["share_reason"] == ""
        assert row["share"] == pytest.approx(0.625)
        assert row["share_ci_low"] <= 0.625 <= row["share_ci_high"] and row["share_ci_high"] > row["share_ci_low"]
    # the denominator has no spread: Fieller's interval is the numerator's t interval divided by the gap
    low, high = table.loc["open_loop", ["share_ci_low", "share_ci_high"]]
    half = 3.182446305284263 * np.std([1.0, 2.0, 3.0, 4.0], ddof=1) / 2 / 4  # t(0.975, 3) * s / sqrt(n) / gap
    np.testing.assert_allclose([low, high], [0.625 - half, 0.625 + half], rtol=1e-9)
    share, low, high, reason = fieller_ratio_ci(np.array([1.0, 2.0]), np.array([0.0, 0.0]))
    assert np.isnan(share) and np.isnan(low) and np.isnan(high) and reason == "denominator 0"


def test_a_share_is_a_dash_with_its_reason_when_the_gap_ci_holds_zero():
    """The issue's `0.60 [-28641870.90, 0.78]`: a gap near 0 made the ratio bootstrap explode. Now no share."""
    from results.tables import format_gap_closed, format_table_one, gap_closed, table_one

    # full-obs - noap = -2, +10, -2, +10 (mean +4, but the scenes disagree): the gap's bootstrap CI holds 0
    episodes = _counts(spread=6.0)
    episodes = episodes[episodes.protocol == "closed_loop"]
    row = gap_closed(episodes, ttc_cap_s=10.0, columns=("critical_moments_at_fault",)).iloc[0]
    assert row["gap_ci_low"] <= 0 <= row["gap_ci_high"]
    assert np.isnan(row["share"]) and np.isnan(row["share_ci_low"]) and np.isnan(row["share_ci_high"])
    assert row["share_reason"] == "gap CI holds 0"
    assert "ours - (gap CI holds 0)" in format_gap_closed(gap_closed(episodes, 10.0))
    table = table_one(episodes, 10.0)
    text = format_table_one(table, 10.0)
    ours_line = next(line for line in text.splitlines()[-4:] if " ours " in line)
    assert "- (gap CI holds 0)" in ours_line and "nan" not in ours_line
    from results.report import _table_one_html  # the report's Table I: the same dash and reason

    page = _table_one_html(table, "", "closed_loop")
    assert page.count("– <small>(gap CI holds 0)</small>") == 1 and "<th>scenes" in page and "<th>episodes" in page


def test_the_share_ci_never_blows_up_on_a_small_noisy_gap():
    from results.tables import fieller_ratio_ci

    rng = np.random.default_rng(3)
    for _ in range(200):  # gaps whose mean is near 0 against their spread: bounded intervals or none at all
        gap = rng.normal(0.3, 1.0, 8)
        share, low, high, reason = fieller_ratio_ci(gap * 0.5 + rng.normal(0, 0.1, 8), gap)
        if reason:
            assert reason == "Fieller CI unbounded" and np.isnan(low) and np.isnan(high)
        else:
            assert low <= share <= high and high - low < 1e3


def test_gap_closed_gives_no_share_of_a_ttc():
    from results.tables import GAP_COLUMNS, gap_closed

    assert not any("ttc" in c for c in GAP_COLUMNS)
    for column in ("ttc_min_s", "ttc_min_finite_s", "ttc_min_at_fault_s"):
        with pytest.raises(ValueError, match="no share of a TTC"):
            gap_closed(_two_protocols(), ttc_cap_s=10.0, columns=(column,))


def test_minimum_ttcs_are_also_paired_over_finite_scenes_with_the_rest_counted():
    from results.tables import format_paired

    table = paired_differences(_episodes(), [("ours", "noap")], ttc_cap_s=10.0,
                               columns=("ttc_min_s", "critical_moments"))
    ttc, moments = table.iloc[0], table.iloc[1]
    # scene s3: ours never met anyone (inf): out of the finite pairs, counted on ours' side
    assert ttc.finite_scenes == 3 and ttc.finite_mean_diff == pytest.approx((2.0 + 0.0 - 3.0) / 3)
    assert (ttc.no_finite_method, ttc.no_finite_baseline, ttc.no_finite_both) == (1, 0, 0)
    assert ttc.finite_ci_low <= ttc.finite_mean_diff <= ttc.finite_ci_high
    assert np.isnan(moments.finite_mean_diff) and np.isnan(moments.no_finite_method)
    text = format_paired(table, 10.0)
    assert "finite pairs" in text and "ours only 1, noap only 0, both 0" in text
    assert text.count("finite pairs") == 1  # not for critical moments


def test_paired_records_give_int_counts_and_finite_fields_only_where_they_apply():
    import json

    from results.tables import paired_records

    table = paired_differences(_episodes(), [("ours", "noap")], ttc_cap_s=10.0,
                               columns=("ttc_min_s", "critical_moments"))
    ttc, moments = paired_records(table)
    assert ttc["finite_scenes"] == 3 and isinstance(ttc["finite_scenes"], int) and isinstance(ttc["scenes"], int)
    assert "finite_scenes" not in moments and "no_finite_method" not in moments
    assert '"finite_scenes": 3,' in json.dumps(ttc)  # not 3.0


def test_a_scene_counts_as_never_meeting_only_when_no_seed_met_anyone():
    # ours meets someone in one seed of s0 and in no seed of s1; DESIGN.md's rule averages the finite seeds
    rows = [{"scenario_id": scene, "method": method, "seed": seed, "status": "ok", "ttc_min_s": value}
            for scene, method, seed, value in [("s0", "ours", 0, np.inf), ("s0", "ours", 1, 3.0),
                                               ("s0", "noap", 0, 2.0), ("s0", "noap", 1, 2.0),
                                               ("s1", "ours", 0, np.inf), ("s1", "ours", 1, np.inf),
                                               ("s1", "noap", 0, 1.0), ("s1", "noap", 1, np.nan)]]
    ttc = paired_differences(pd.DataFrame(rows), [("ours", "noap")], ttc_cap_s=10.0, columns=("ttc_min_s",)).iloc[0]
    assert ttc.finite_scenes == 1 and ttc.finite_mean_diff == pytest.approx(3.0 - 2.0)
    assert (ttc.no_finite_method, ttc.no_finite_baseline, ttc.no_finite_both) == (1, 0, 0)


def test_no_ttc_escapes_the_cap_in_the_finite_pairs():
    """An at-fault TTC_min of 133 s stood above the 100 s cap in the finite pairs (issue 30): each TTC above the
    cap now enters at the cap, and who met no one is still left out."""
    cap = 100.0
    rows = [{"scenario_id": f"s{scene}", "method": method, "seed": 0, "status": "ok", "ttc_min_s": 1.0,
             "ttc_min_at_fault_s": value}
            for scene in range(3)
            for method, value in (("noap", 2.0), ("full-obs", 133.0), ("ours", 140.0 if scene else np.inf))]
    pair = paired_differences(pd.DataFrame(rows), [("ours", "full-obs")], ttc_cap_s=cap,
                              columns=("ttc_min_at_fault_s",)).iloc[0]
    assert pair.finite_scenes == 2 and pair.finite_mean_diff == pytest.approx(0.0)  # 140 and 133: both the cap
    assert pair.no_finite_method == 1


def test_gap_closed_says_why_a_run_of_the_references_alone_has_no_share():
    from results.tables import format_gap_closed, gap_closed

    episodes = _two_protocols()
    references = episodes[episodes.method != "ours"]
    assert set(references.method) == {"noap", "full-obs"}
    text = format_gap_closed(gap_closed(references, ttc_cap_s=10.0, columns=("critical_moments",)))
    assert "not available" in text and "another method" in text


def test_the_median_ci_is_not_swamped_by_scenes_at_the_cap():
    # 18 scenes 0.5 s better, 2 where only the baseline never meets anyone (it enters at the cap, 100 s)
    rows = []
    for scene in range(20):
        ours, noap = (2.0, 100.0) if scene < 2 else (1.5, 1.0)
        rows += [{"scenario_id": f"s{scene}", "method": "ours", "seed": 0, "status": "ok", "ttc_min_s": ours},
                 {"scenario_id": f"s{scene}", "method": "noap", "seed": 0, "status": "ok", "ttc_min_s": noap}]
    ttc = paired_differences(pd.DataFrame(rows), [("ours", "noap")], ttc_cap_s=100.0, columns=("ttc_min_s",)).iloc[0]
    assert ttc.mean_diff < 0 and ttc.ci_low < 0  # the two cap scenes outweigh the other 18
    assert ttc.median_diff == pytest.approx(0.5) and ttc.median_ci_low == pytest.approx(0.5)
    assert ttc.median_ci_low <= ttc.median_diff <= ttc.median_ci_high
