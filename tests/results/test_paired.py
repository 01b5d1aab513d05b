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


def test_gap_closed_is_the_share_of_the_noap_to_bound_gap_with_a_paired_ci():
    from results.tables import gap_closed, paired_ratio_ci

    table = gap_closed(_two_protocols(), ttc_cap_s=10.0, columns=("ttc_min_s",)).set_index("protocol")
    # ours - noap = 1..4 (mean 2.5), full-obs - noap = 4 everywhere: 62.5 % of the gap, in both protocols.
    for protocol, gap in (("open_loop", 4.0), ("closed_loop", -4.0)):
        row = table.loc[protocol]
        assert row["method"] == "ours" and row["gap"] == pytest.approx(gap)
        assert row["share"] == pytest.approx(0.625)
        assert row["share_ci_low"] <= 0.625 <= row["share_ci_high"] and row["share_ci_high"] > row["share_ci_low"]
    share, low, high = paired_ratio_ci(np.array([1.0, 2.0]), np.array([0.0, 0.0]))
    assert np.isnan(share) and np.isnan(low) and np.isnan(high)  # no gap: no share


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


def test_the_finite_gap_share_leaves_out_scenes_where_one_of_the_three_met_no_one():
    from results.tables import gap_closed

    # s0-s2: noap 1 s, full-obs 3 s, ours 2 s (half the gap); s3: noap never met anyone (inf), which the cap turns
    # into a gap of 10 - 3 = -7 s and the finite rule leaves out
    rows = [{"scenario_id": f"s{scene}", "method": method, "seed": 0, "status": "ok", "ttc_min_s": value}
            for scene in range(4)
            for method, value in (("noap", np.inf if scene == 3 else 1.0), ("full-obs", 3.0), ("ours", 2.0))]
    table = gap_closed(pd.DataFrame(rows), ttc_cap_s=10.0, columns=("ttc_min_s", "ttc_min_finite_s"))
    capped, finite = table.set_index("metric").loc["ttc_min_s"], table.set_index("metric").loc["ttc_min_finite_s"]
    assert capped["scenes"] == 4 and capped["gap"] == pytest.approx((3 * 2.0 - 7.0) / 4)
    assert finite["scenes"] == 3 and finite["gap"] == pytest.approx(2.0) and finite["share"] == pytest.approx(0.5)
    # a finite TTC above the cap enters the finite rule at the cap: no TTC escapes it
    rows = [{**r, "ttc_min_s": 50.0} if r["method"] == "full-obs" else r for r in rows]
    finite = gap_closed(pd.DataFrame(rows), ttc_cap_s=10.0, columns=("ttc_min_finite_s",)).iloc[0]
    assert finite["gap"] == pytest.approx(9.0) and finite["share"] == pytest.approx(1.0 / 9.0)


def test_no_ttc_escapes_the_cap_in_the_finite_pairs_and_gaps():
    """An at-fault TTC_min of 133 s stood above the 100 s cap in the finite pairs and gaps (issue 30): each TTC
    above the cap now enters at the cap, and who met no one is still left out."""
    from results.tables import gap_closed

    cap = 100.0
    rows = [{"scenario_id": f"s{scene}", "method": method, "seed": 0, "status": "ok", "ttc_min_s": 1.0,
             "ttc_min_at_fault_s": value}
            for scene in range(3)
            for method, value in (("noap", 2.0), ("full-obs", 133.0), ("ours", 140.0 if scene else np.inf))]
    episodes = pd.DataFrame(rows)
    gaps = gap_closed(episodes, ttc_cap_s=cap, columns=("ttc_min_at_fault_s", "ttc_min_at_fault_finite_s"))
    for _, row in gaps.iterrows():
        assert row["gap"] == pytest.approx(cap - 2.0), row["metric"]  # not 131 s
    pair = paired_differences(episodes, [("ours", "full-obs")], ttc_cap_s=cap,
                              columns=("ttc_min_at_fault_s",)).iloc[0]
    assert pair.finite_scenes == 2 and pair.finite_mean_diff == pytest.approx(0.0)  # 140 and 133: both the cap
    assert pair.no_finite_method == 1


def test_gap_closed_says_why_a_run_of_the_references_alone_has_no_share():
    from results.tables import format_gap_closed, gap_closed

    episodes = _two_protocols()
    references = episodes[episodes.method != "ours"]
    assert set(references.method) == {"noap", "full-obs"}
    text = format_gap_closed(gap_closed(references, ttc_cap_s=10.0, columns=("ttc_min_s",)))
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
