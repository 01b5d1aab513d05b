"""Falsification numbers by hand from small tables: exact intervals, failure regions, the sampler comparison,
the failure-region volume and its drivers, the text and the boundary figure."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from results.falsify import (
    clopper_pearson,
    compare_samplers,
    failure_cells,
    failure_regions,
    failure_under,
    failure_volume,
    falsify_analysis,
    format_falsify,
    importance_volume,
    paired_volumes,
    plot_boundaries,
    search_summary,
    shared_volumes,
)

DIMS = [{"name": "a_s", "kind": "float", "low": 0.0, "high": 10.0, "choices": [], "unit": "s"},
        {"name": "b_m", "kind": "float", "low": 0.0, "high": 1.0, "choices": [], "unit": "m"},
        {"name": "scene", "kind": "choice", "low": 0.0, "high": 1.0, "choices": ["s1", "s2"], "unit": ""}]


def _rows(points, failures, search="noap-random-s0", sampler="random", seed=0, method="noap"):
    """points: (u_a, u_b, scene index) per simulation."""
    rows = []
    for i, ((ua, ub, scene), failed) in enumerate(zip(points, failures, strict=True)):
        rows.append({"search": search, "method": method, "sampler": sampler, "search_seed": seed, "index": i,
                     "protocol": "open_loop", "status": "ok", "failure": failed,
                     "failure_kind": "ttc" if failed else "", "robustness": -0.5 if failed else 2.0 + ua,
                     "u.a_s": ua, "u.b_m": ub, "u.scene": (scene + 0.5) / 2, "knob.a_s": 10 * ua, "knob.b_m": ub,
                     "scene": ["s1", "s2"][scene], "wall_time_s": 1.0})
    return pd.DataFrame(rows)


def test_clopper_pearson_is_the_exact_binomial_interval():
    low, high = clopper_pearson(0, 10)
    assert low == 0.0 and high == pytest.approx(1 - 0.025 ** (1 / 10))  # (alpha/2)^(1/n) at k = 0
    low, high = clopper_pearson(10, 10)
    assert high == 1.0 and low == pytest.approx(0.025 ** (1 / 10))
    assert all(math.isnan(v) for v in clopper_pearson(0, 0))


def test_failures_close_in_the_cube_are_one_region_and_other_scenes_never_join():
    points = [(0.10, 0.10, 0), (0.15, 0.12, 0), (0.20, 0.15, 0),  # one region (steps of ~0.06)
              (0.80, 0.80, 0),  # far: its own
              (0.12, 0.11, 1),  # close in the floats, but another scene
              (0.50, 0.50, 0)]  # a safe simulation between them
    table = _rows(points, [True, True, True, True, True, False])
    labels = failure_regions(table, DIMS, eps=0.2)
    assert len(set(labels.tolist())) == 3 and len(set(labels[:3].tolist())) == 1
    assert len(set(failure_regions(table, DIMS, eps=2.0).tolist())) == 2  # only the scene keeps them apart
    assert failure_cells(table, DIMS) == 3  # (0, 0, s1) x 3, (2, 2, s1), (0, 0, s2)


def test_search_summary_counts_first_failure_and_regions():
    table = _rows([(0.5, 0.5, 0), (0.1, 0.1, 0), (0.9, 0.9, 0), (0.12, 0.1, 0)], [False, True, True, True])
    s = search_summary(table, DIMS, eps=0.2)
    assert (s["simulations"], s["failures"], s["sims_to_first_failure"], s["regions"]) == (4, 3, 2, 2)
    assert s["failures_per_100"] == 75.0
    np.testing.assert_allclose(s["failure_rate_ci"], clopper_pearson(3, 4))


def test_comparison_is_the_mean_over_seeds_with_a_t_interval_and_a_ratio_to_random():
    searches = [{"method": "noap", "sampler": "random", "simulations": 10, "failures_per_100": f, "cells": r,
                 "sims_to_first_failure": first, "regions": r, "search_seed": i}
                for i, (f, first, r) in enumerate([(10, 4, 1), (20, None, 2)])]
    searches += [{"method": "noap", "sampler": "tpe", "simulations": 10, "failures_per_100": f, "cells": 2 * r,
                  "sims_to_first_failure": first, "regions": r, "search_seed": i}
                 for i, (f, first, r) in enumerate([(40, 2, 3), (20, 3, 3)])]
    random, tpe = compare_samplers(searches)
    assert random["sampler"] == "random" and random["searches_without_failure"] == 1
    assert random["sims_to_first_failure"][0] == pytest.approx((4 + 11) / 2)  # none: budget + 1
    mean, low, high = tpe["failures_per_100"]
    half = 12.706204736174703 * np.std([40, 20], ddof=1) / math.sqrt(2)  # t(0.975, 1 dof)
    assert mean == 30 and low == 0.0 and high == pytest.approx(30 + half)  # 30 - half < 0: clipped at 0 failures
    assert tpe["failures_per_100_vs_random"] == pytest.approx(30 / 15)
    assert tpe["regions_vs_random"] == pytest.approx(3 / 1.5) and tpe["cells_vs_random"] == pytest.approx(6 / 1.5)


def test_volume_is_the_random_failure_rate_and_names_the_knob_that_drives_it():
    rng = np.random.default_rng(0)
    u = rng.random((40, 2))
    points = [(a, b, 0) for a, b in u]
    failed = (u[:, 0] < 0.3).tolist()  # fails where a_s < 3 s
    table = _rows(points, failed)
    table.loc[~table["failure"], "robustness"] = 10 * table.loc[~table["failure"], "u.a_s"]
    (volume,) = failure_volume(table, DIMS)
    k = int(np.sum(u[:, 0] < 0.3))
    assert (volume["failures"], volume["draws"]) == (k, 40) and volume["volume"] == k / 40
    np.testing.assert_allclose(volume["volume_ci"], clopper_pearson(k, 40))
    top = volume["drivers"][0]
    assert top["knob"] == "a_s" and top["spearman_rho"] > 0.8 and top["failure_rate_high_half"] == 0.0


def test_analysis_text_and_boundary_figure(tmp_path):
    rng = np.random.default_rng(1)
    u = rng.random((12, 2))
    table = pd.concat([_rows([(a, b, 0) for a, b in u], (u[:, 0] < 0.4).tolist()),
                       _rows([(a, b, 1) for a, b in u], (u[:, 1] < 0.2).tolist(), search="noap-tpe-s0",
                             sampler="tpe")], ignore_index=True)
    spec = {"name": "t", "protocol": "open_loop", "objective": {"threshold_s": 1.5, "cap_s": 10.0},
            "region_eps": 0.3, "dims": DIMS, "scenes": ["s1", "s2"]}
    analysis = falsify_analysis(table, spec)
    text = format_falsify(analysis)
    assert "noap-tpe-s0" in text and "failure-region volume of noap" in text and "Clopper-Pearson" in text
    path = plot_boundaries(table, DIMS, "noap", tmp_path / "b.png")
    assert path is not None and path.stat().st_size > 10_000


def test_methods_on_the_same_random_draws_are_compared_pairwise_with_mcnemar():
    u = [(0.1 * i, 0.05 * i, 0) for i in range(10)]
    noap = _rows(u, [True] * 6 + [False] * 4)
    ours = _rows(u, [True] * 2 + [False] * 7 + [True], method="ours", search="ours-random-s0")
    (pair,) = paired_volumes(pd.concat([noap, ours], ignore_index=True))
    assert pair["methods"] == ["noap", "ours"] and (pair["only_first"], pair["only_second"]) == (4, 1)
    assert pair["difference"] == pytest.approx(0.3) and pair["mcnemar_p"] == pytest.approx(0.375)  # 2 * P(X<=1), n 5


def test_ratios_to_random_carry_a_bootstrap_interval_around_the_ratio_of_means():
    searches = [{"method": "noap", "sampler": sampler, "simulations": 10, "failures_per_100": f, "cells": c,
                 "sims_to_first_failure": 1, "regions": c, "search_seed": i}
                for sampler, values in (("random", [(10, 1), (20, 2), (30, 3)]), ("tpe", [(40, 4), (50, 6), (60, 5)]))
                for i, (f, c) in enumerate(values)]
    _, tpe = compare_samplers(searches)
    low, high = tpe["cells_vs_random_ci"]
    assert tpe["cells_vs_random"] == pytest.approx(2.5) and low < 2.5 < high
    assert low >= 4 / 3 and high <= 6 / 1  # the extremes a resample can reach: min(tpe) / max(random), max / min
    assert compare_samplers(searches)[1]["cells_vs_random_ci"] == [low, high]  # a fixed generator


def test_failure_under_either_objective_is_the_engines_robustness_rule():
    from sim.engine.falsify import Objective, robustness

    rows = pd.DataFrame([
        {"status": "ok", "collision_at_fault": 0.0, "ttc_min_at_fault_s": 0.9, "hidden_ttc_min_s": 2.5},
        {"status": "ok", "collision_at_fault": 1.0, "ttc_min_at_fault_s": 4.0, "hidden_ttc_min_s": 1.2},
        {"status": "ok", "collision_at_fault": 0.0, "ttc_min_at_fault_s": math.inf, "hidden_ttc_min_s": math.nan},
        {"status": "ok", "collision_at_fault": 0.0, "ttc_min_at_fault_s": 1.5, "hidden_ttc_min_s": 0.0},
        {"status": "failed", "collision_at_fault": math.nan, "ttc_min_at_fault_s": math.nan,
         "hidden_ttc_min_s": math.nan}])
    for agents in ("at_fault", "hidden"):
        expected = [robustness(r, Objective(agents=agents))[0] < 0 for r in rows.to_dict("records")]
        assert failure_under(rows, agents, 1.5, 10.0).tolist() == expected
    assert failure_under(rows, "at_fault", 1.5, 10.0).tolist() == [True, True, False, False, False]


def test_shared_volumes_use_only_the_points_every_method_drew_under_both_objectives():
    u = [(0.1 * i, 0.05 * i, 0) for i in range(8)]
    tables = []
    for method, fails, n in (("noap", [1, 1, 0, 0, 1, 0, 0, 0], 8), ("ours", [1, 0, 0, 0], 4),
                             ("srq-p", [0, 0, 0, 1, 1, 1], 6)):
        t = _rows(u[:n], [bool(f) for f in fails], method=method, search=f"{method}-random-s0")
        t["hidden_ttc_min_s"] = np.where(t["failure"], 0.5, 5.0)
        t["collision_at_fault"] = 0.0
        t["ttc_min_at_fault_s"] = np.where(np.arange(n) % 2 == 0, 1.0, 3.0)  # at fault: every even index fails
        t["progress_m"], t["stuck"] = 10.0 * np.arange(n), 0.0
        tables.append(t)
    shared = shared_volumes(pd.concat(tables, ignore_index=True), {"agents": "hidden", "threshold_s": 1.5,
                                                                    "cap_s": 10.0})
    assert shared["draws"] == 4  # ours drew 4 points
    by = {e["method"]: e for e in shared["methods"]}
    assert [by[m]["hidden"]["failures"] for m in ("noap", "ours", "srq-p")] == [2, 1, 1]
    assert all(by[m]["at_fault"]["failures"] == 2 for m in by)  # indices 0 and 2
    np.testing.assert_allclose(by["noap"]["hidden"]["ci"], clopper_pearson(2, 4))
    assert by["srq-p"]["progress_m"] == pytest.approx(15.0) and by["srq-p"]["stuck"] == 0.0  # shared points only


def test_importance_volume_recovers_a_known_volume_from_the_ce_proposal():
    """ceis searches a toy robustness whose failure set is a box of volume 0.06; weighting every draw by 1 / q of
    its proposal gives back the volume, while the search's own failure rate is far above it."""
    from sim.engine.falsify import SAMPLERS, BaseScene, falsify_from_dict

    spec = falsify_from_dict({"name": "toy", "methods": ["noap"], "budget": 60, "batch_size": 6,
                              "scenes": {"families": ["critical_left_turn"]},
                              "space": {"interactor_delay_s": [-1.0, 1.0], "occluder_setback_m": [1.0, 8.0],
                                        "ego_arrival_s": [3.0, 7.0]}},
                             scenes=(BaseScene("critical_left_turn", 0, 0, 0),))

    def toy(u):  # negative inside [0.6, 0.8] x [0, 0.3] x [0, 1]
        inside = (u[:, 0] > 0.6) & (u[:, 0] < 0.8) & (u[:, 1] < 0.3)
        return np.where(inside, -1.0, np.abs(u[:, 0] - 0.7) + np.maximum(u[:, 1] - 0.3, 0.0))

    rows = []
    for seed in range(5):
        sampler = SAMPLERS["ceis"](spec, seed)
        for _ in range(10):
            u = sampler.ask(6)
            q = sampler.last_density
            np.testing.assert_allclose(q, sampler.density(u))
            values = toy(u)
            sampler.tell(u, values)
            rows += [{"method": "noap", "sampler": "ceis", "search_seed": seed, "status": "ok",
                      "failure": bool(v < 0), "proposal_density": float(d)} for v, d in zip(values, q, strict=True)]
    (entry,) = importance_volume(pd.DataFrame(rows))
    assert entry["failures"] / entry["simulations"] > 0.15  # the search goes where the failures are
    low, high = entry["volume_ci"]
    assert low < 0.06 < high and abs(entry["volume"] - 0.06) < 0.03
    assert entry["max_weight"] <= 1 / SAMPLERS["ceis"].DEFENSIVE + 1e-9 and entry["ess"] > 50


def test_the_ce_proposal_density_is_a_density_on_the_cube():
    from sim.engine.falsify import SAMPLERS, BaseScene, falsify_from_dict

    spec = falsify_from_dict({"name": "toy", "methods": ["noap"], "budget": 6, "batch_size": 6,
                              "scenes": {"families": ["critical_left_turn"]},
                              "space": {"interactor_delay_s": [-1.0, 1.0], "occluder_setback_m": [1.0, 8.0]}},
                             scenes=(BaseScene("critical_left_turn", 0, 0, 0),))
    sampler = SAMPLERS["ceis"](spec, 0)
    sampler.mean, sampler.std = np.array([0.9, 0.2]), np.array([0.1, 0.3])  # mass near a face
    grid = (np.stack(np.meshgrid(*[np.arange(400) + 0.5] * 2, indexing="ij"), axis=-1).reshape(-1, 2)) / 400
    assert sampler.density(grid).mean() == pytest.approx(1.0, abs=1e-3)  # the integral over the unit square
