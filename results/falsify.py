"""Falsification results: failure rates, the sampler comparison, failure-region volumes and boundary plots.

Input: the simulation table of ``riskmap falsify`` (``sim.engine.falsify.load_tables``: one row per
simulation with ``search``, ``method``, ``sampler``, ``search_seed``, ``index``, ``robustness``, ``failure``,
``u.<dim>`` unit coordinates and ``knob.<name>`` values, NaN where a knob does not act on the scene) and the
search dimensions (the spec's ``dims``).

Numbers, each with the rule it follows:

1. Failure rate of a search: k failures of n simulations, with the exact (Clopper-Pearson) 95 % interval
   (``scipy.stats.binomtest(k, n).proportion_ci(method="exact")``).
2. Distinct failure regions: single-linkage clusters (``scipy.cluster.hierarchy``) of the failures' unit
   coordinates, cut at distance ``eps`` (Euclidean in the unit cube over the float knobs; failures in different
   cells of a choice dimension, e.g. another base scene or twin, never join; a knob that does not act on a scene
   sits at the cube's centre). A DBSCAN with min_samples 1 gives the same clusters. Beside them (2b), the distinct
   failure cells of a grid of 3 bins per float knob times the choices (``failure_cells``), which do not reward a
   sampler for spreading a few failures thinly.
3. Sampler comparison, per method and sampler over its search seeds: failures per 100 simulations, simulations to
   the first failure (a search with none counts as budget + 1 and is counted apart), distinct regions; each a mean
   over seeds with a Student-t 95 % interval over seeds, and its ratio to random's mean.
4. Failure-region volume of a method: the share of the searched space (the product of the knob ranges, uniform,
   times the base scenes) that fails, estimated by the random sampler's failure rate pooled over its seeds (a
   uniform draw fails with probability equal to that share), with the Clopper-Pearson interval. What drives it:
   per float knob the Spearman correlation of the knob with robustness over the random draws where it acts, the
   failure rates of its lower and upper half and of its thirds (the grid of rule 2b: a per-knob partial
   dependence over uniform draws); per choice the failure rate of each choice. The volume is given under the
   spec's objective and under the other one (``agents`` at fault / hidden), from the same rows
   (``failure_under``: every row holds both TTCs).
5. Shared volumes: the draws that are the same point for every method of the table (random searches of the same
   seed and index), every method's volume on them under both objectives, with Clopper-Pearson intervals.
6. Importance-weighted volume of a search whose sampler knows its proposal density ``q`` (``proposal_density``;
   ``ceis``): the nominal density is 1 on the cube, so a draw's weight is ``w = 1 / q``; the self-normalised
   estimate ``sum(w f) / sum(w)`` (Owen 2013, "Monte Carlo theory, methods and examples", ch. 9, eq. 9.6) with its
   delta-method standard error ``sqrt(sum(w^2 (f - est)^2)) / sum(w)`` (eq. 9.9) and a normal 95 % interval
   clipped to [0, 1], the unbiased plain estimate ``mean(w f)`` beside it, and the effective sample size
   ``sum(w)^2 / sum(w^2)``. Each draw is weighted by the proposal it was drawn from (an adaptive proposal keeps
   the plain estimate unbiased). Pooled over the seeds of a method and sampler.
7. Ratios to random (rule 3) carry a percentile bootstrap 95 % interval: the seeds of each sampler resampled with
   replacement, apart (the searches are not paired), 4000 times with a fixed generator.
"""

from __future__ import annotations

import html
import itertools
import math
from pathlib import Path
from typing import Any

import numpy as np

CONFIDENCE = 0.95
SCENE_DIM = "scene"


def clopper_pearson(k: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Exact binomial interval of k successes in n trials ((nan, nan) when n is 0)."""
    if n == 0:
        return math.nan, math.nan
    from scipy.stats import binomtest

    ci = binomtest(int(k), int(n)).proportion_ci(confidence_level=confidence, method="exact")
    return float(ci.low), float(ci.high)


def _t_ci(values: np.ndarray, confidence: float = CONFIDENCE, low: float = -math.inf) -> tuple[float, float, float]:
    """(mean, low, high): Student-t interval of the mean over seeds (the bounds are the mean for one seed), its
    lower bound clipped at ``low``, the least value the quantity takes (0 failures, 1 simulation)."""
    values = np.asarray(values, np.float64)
    mean = float(values.mean()) if len(values) else math.nan
    if len(values) < 2:
        return mean, mean, mean
    from scipy.stats import t

    half = float(t.ppf(0.5 + confidence / 2, len(values) - 1) * values.std(ddof=1) / math.sqrt(len(values)))
    return mean, max(mean - half, low), mean + half


def _region_coords(table: Any, dims: list[dict[str, Any]]) -> np.ndarray:
    """(n, F + C) coordinates for clustering: float knobs' unit coordinates (0.5 where the knob does not act),
    then each choice's cell index times a large offset, so that cells never join."""
    columns = []
    for dim in dims:
        u = table[f"u.{dim['name']}"].to_numpy(np.float64)
        if dim["kind"] == "float":
            acts = table[f"knob.{dim['name']}"].notna().to_numpy()
            columns.append(np.where(acts, u, 0.5))
        else:
            n = len(dim["choices"])
            cell = np.minimum(np.floor(u * n), n - 1)
            if dim["name"] != SCENE_DIM:
                cell = np.where(table[f"knob.{dim['name']}"].notna().to_numpy(), cell, -1)
            columns.append(cell * 1e3)
    return np.stack(columns, axis=1) if columns else np.zeros((len(table), 0))  # (n, D)


def failure_regions(table: Any, dims: list[dict[str, Any]], eps: float) -> np.ndarray:
    """Region labels (1..R) of ``table``'s failures (rule 2); (0,) when there are none."""
    failures = table[table["failure"].astype(bool)]
    if not len(failures):
        return np.zeros(0, np.int64)
    if len(failures) == 1:
        return np.ones(1, np.int64)
    from scipy.cluster.hierarchy import fcluster, linkage

    tree = linkage(_region_coords(failures, dims), method="single")
    return fcluster(tree, t=eps, criterion="distance").astype(np.int64)


def failure_cells(table: Any, dims: list[dict[str, Any]], bins: int = 3) -> int:
    """Distinct failure cells (rule 2b): failures' cells of a grid of ``bins`` equal bins per float knob times
    every choice's cells (a knob that does not act on a scene is a cell of its own). Unlike the regions, the
    count does not grow with how thinly a sampler spreads its failures, only with how many parts it reaches."""
    failures = table[table["failure"].astype(bool)]
    if not len(failures):
        return 0
    columns = []
    for dim in dims:
        u = failures[f"u.{dim['name']}"].to_numpy(np.float64)
        n = bins if dim["kind"] == "float" else len(dim["choices"])
        cell = np.minimum(np.floor(u * n), n - 1)
        if dim["name"] != SCENE_DIM:
            cell = np.where(failures[f"knob.{dim['name']}"].notna().to_numpy(), cell, -1)
        columns.append(cell)
    return len({tuple(row) for row in np.stack(columns, axis=1).tolist()})


def search_summary(rows: Any, dims: list[dict[str, Any]], eps: float) -> dict[str, Any]:
    """One search's numbers (rules 1 and 2)."""
    rows = rows.sort_values("index", kind="stable")
    n = len(rows)
    failed = rows["failure"].astype(bool).to_numpy()
    k = int(failed.sum())
    low, high = clopper_pearson(k, n)
    first = int(rows["index"].to_numpy()[failed][0]) + 1 if k else None
    first_row = rows.iloc[0]
    return {"search": str(first_row["search"]), "method": str(first_row["method"]),
            "sampler": str(first_row["sampler"]), "search_seed": int(first_row["search_seed"]), "simulations": n,
            "failures": k, "failure_rate": k / n if n else math.nan, "failure_rate_ci": [low, high],
            "failures_per_100": 100.0 * k / n if n else math.nan, "sims_to_first_failure": first,
            "regions": len(set(failure_regions(rows, dims, eps).tolist())), "cells": failure_cells(rows, dims),
            "errors": int((rows["status"] != "ok").sum()),
            "collisions": int((rows["failure_kind"] == "collision").sum()),
            "wall_time_s_per_sim": float(rows["wall_time_s"].mean())}


BOOTSTRAP_DRAWS = 4000


def _ratio_ci(values: np.ndarray, reference: np.ndarray, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Percentile bootstrap interval of mean(values) / mean(reference), each resampled apart (rule 7):
    ``scipy.stats.bootstrap`` over the two samples, unpaired. A resample whose reference mean is 0 gives an
    infinite ratio (the interval's top is then inf); a reference of zeros alone gives no interval (NaN, NaN)."""
    from scipy import stats

    values, reference = np.asarray(values, np.float64), np.asarray(reference, np.float64)
    if len(values) < 2 or len(reference) < 2 or not np.any(reference > 0):
        return math.nan, math.nan

    def ratio(top: np.ndarray, bottom: np.ndarray, axis: int = -1) -> np.ndarray:
        top, bottom = np.mean(top, axis=axis), np.mean(bottom, axis=axis)
        return np.where(bottom > 0, top / np.where(bottom > 0, bottom, 1.0), np.inf)

    with np.errstate(invalid="ignore"):  # inf - inf between two infinite resamples: the top stays inf
        interval = stats.bootstrap((values, reference), ratio, n_resamples=BOOTSTRAP_DRAWS, confidence_level=confidence,
                                   method="percentile", rng=np.random.default_rng(31)).confidence_interval
    high = float(interval.high)
    return float(interval.low), math.inf if math.isnan(high) else high


def compare_samplers(searches: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (method, sampler) over seeds (rule 3), with ratios to random's means."""
    out = []
    keys = sorted({(s["method"], s["sampler"]) for s in searches}, key=lambda k: (k[0], k[1] != "random", k[1]))
    for method, sampler in keys:
        group = [s for s in searches if s["method"] == method and s["sampler"] == sampler]
        budget = max(s["simulations"] for s in group)
        firsts = np.array([s["sims_to_first_failure"] or budget + 1 for s in group], np.float64)
        entry = {"method": method, "sampler": sampler, "seeds": len(group), "budget": budget,
                 "failures_per_100": _t_ci(np.array([s["failures_per_100"] for s in group]), low=0.0),
                 "sims_to_first_failure": _t_ci(firsts, low=1.0),
                 "searches_without_failure": sum(s["sims_to_first_failure"] is None for s in group),
                 "regions": _t_ci(np.array([s["regions"] for s in group], np.float64), low=0.0),
                 "cells": _t_ci(np.array([s.get("cells", 0) for s in group], np.float64), low=0.0)}
        out.append(entry)
    for entry in out:
        base = next((e for e in out if e["method"] == entry["method"] and e["sampler"] == "random"), None)
        group = [s for s in searches if s["method"] == entry["method"] and s["sampler"] == entry["sampler"]]
        reference = [s for s in searches if s["method"] == entry["method"] and s["sampler"] == "random"]
        for name in ("failures_per_100", "regions", "cells"):
            ref = base[name][0] if base else math.nan
            entry[f"{name}_vs_random"] = entry[name][0] / ref if ref and ref > 0 else math.nan
            entry[f"{name}_vs_random_ci"] = list(_ratio_ci(np.array([s.get(name, 0) for s in group], np.float64),
                                                           np.array([s.get(name, 0) for s in reference], np.float64)))
    return out


def failure_under(table: Any, agents: str, threshold_s: float, cap_s: float) -> np.ndarray:
    """(n,) bool: each row's failure under an objective (``sim.engine.falsify.robustness``, vectorised over the
    metric columns every row holds): hidden, ``min(hidden TTC or the cap, cap) < threshold``; at fault, an at-fault
    collision or ``min(at-fault TTC, cap) < threshold``. A row whose episode failed (not ``ok``) is no failure."""
    ok = (table["status"] == "ok").to_numpy()
    if agents == "hidden":
        ttc = table["hidden_ttc_min_s"].to_numpy(np.float64)
        ttc = np.where(np.isnan(ttc), cap_s, ttc)
        return ok & (np.minimum(ttc, cap_s) - threshold_s < 0)
    collision = np.nan_to_num(table["collision_at_fault"].to_numpy(np.float64), nan=0.0) > 0
    ttc = table["ttc_min_at_fault_s"].to_numpy(np.float64)
    return ok & (collision | (np.minimum(ttc, cap_s) - threshold_s < 0))


METRICS_OF = {"hidden": ("hidden_ttc_min_s",), "at_fault": ("collision_at_fault", "ttc_min_at_fault_s")}


def _objectives(objective: dict[str, Any], table: Any) -> list[str]:
    """The spec's objective first, then the other where the table holds its metrics."""
    first = objective.get("agents", "at_fault")
    return [first, *[a for a in ("at_fault", "hidden") if a != first and all(c in table for c in METRICS_OF[a])]]


def _failed(rows: Any, agents: str, objective: dict[str, Any]) -> np.ndarray:
    """The rows' failures under ``agents``: the table's own flag for the spec's objective, else recomputed."""
    if agents == objective.get("agents", "at_fault"):
        return rows["failure"].to_numpy(bool) & (rows["status"] == "ok").to_numpy()
    return failure_under(rows, agents, float(objective["threshold_s"]), float(objective["cap_s"]))


def shared_volumes(table: Any, objective: dict[str, Any]) -> dict[str, Any]:
    """Every method's volume on the draws that are the same point for all of them (rule 5)."""
    draws = table[(table["sampler"] == "random") & (table["status"] == "ok")]
    methods = sorted(draws["method"].unique())
    if len(methods) < 2:
        return {}
    u_columns = sorted(c for c in draws if c.startswith("u."))
    parts = {m: draws[draws["method"] == m].set_index(["search_seed", "index"]).sort_index() for m in methods}
    common = parts[methods[0]].index
    for m in methods[1:]:
        common = common.intersection(parts[m].index)
    reference = parts[methods[0]].loc[common, u_columns].to_numpy()
    for m in methods[1:]:
        common = common[np.all(parts[m].loc[common, u_columns].to_numpy() == reference, axis=1)]
        reference = parts[methods[0]].loc[common, u_columns].to_numpy()
    out: dict[str, Any] = {"draws": len(common), "methods": []}
    if not len(common):
        return out
    for m in methods:
        rows = parts[m].loc[common]
        entry: dict[str, Any] = {"method": m}
        # a planner that does not go does not fail: its progress and stuck share stand beside its volume
        for name in ("progress_m", "stuck"):
            if name in rows:
                entry[name] = float(np.nanmean(rows[name].to_numpy(np.float64)))
        for agents in _objectives(objective, rows):
            failed = _failed(rows, agents, objective)
            k = int(failed.sum())
            entry[agents] = {"failures": k, "volume": k / len(rows), "ci": list(clopper_pearson(k, len(rows)))}
        out["methods"].append(entry)
    return out


def importance_volume(table: Any) -> list[dict[str, Any]]:
    """Per method and sampler whose every row has a finite proposal density, other than random: the
    importance-weighted volume (rule 6)."""
    out = []
    if "proposal_density" not in table:
        return out
    for (method, sampler), rows in table.groupby(["method", "sampler"], sort=True):
        q = rows["proposal_density"].to_numpy(np.float64)
        if sampler == "random" or not len(q) or not np.all(np.isfinite(q) & (q > 0)):
            continue
        w = 1.0 / q
        f = rows["failure"].to_numpy(bool) & (rows["status"] == "ok").to_numpy()
        estimate = float(np.sum(w * f) / np.sum(w))
        se = float(np.sqrt(np.sum(w ** 2 * (f - estimate) ** 2)) / np.sum(w))
        from scipy.stats import norm

        z = float(norm.ppf(0.5 + CONFIDENCE / 2))
        out.append({"method": method, "sampler": sampler, "seeds": int(rows["search_seed"].nunique()),
                    "simulations": len(rows), "failures": int(f.sum()), "volume": estimate, "se": se,
                    "volume_ci": [max(estimate - z * se, 0.0), min(estimate + z * se, 1.0)],
                    "volume_plain": float(np.mean(w * f)), "ess": float(np.sum(w) ** 2 / np.sum(w ** 2)),
                    "max_weight": float(w.max())})
    return out


def failure_volume(table: Any, dims: list[dict[str, Any]], objective: dict[str, Any] | None = None
                   ) -> list[dict[str, Any]]:
    """Per method, the failing share of the space from its random draws, with what drives it (rule 4)."""
    from scipy.stats import spearmanr

    out = []
    for method in sorted(table["method"].unique()):
        draws = table[(table["method"] == method) & (table["sampler"] == "random") & (table["status"] == "ok")]
        if not len(draws):
            continue
        n, k = len(draws), int(draws["failure"].sum())
        entry: dict[str, Any] = {"method": method, "protocol": str(draws["protocol"].iloc[0]),
                                 "draws": n, "failures": k, "volume": k / n,
                                 "volume_ci": list(clopper_pearson(k, n)), "drivers": []}
        if objective is not None and len(_objectives(objective, draws)) > 1:
            other = _objectives(objective, draws)[1]
            failed = _failed(draws, other, objective)
            entry["other_objective"] = {"agents": other, "failures": int(failed.sum()), "volume": float(failed.mean()),
                                        "volume_ci": list(clopper_pearson(int(failed.sum()), n))}
        for dim in dims:
            name = dim["name"]
            column = "scene" if name == SCENE_DIM else f"knob.{name}"
            acting = draws[draws[column].notna()]
            if dim["kind"] == "float":
                if len(acting) < 3 or acting[column].nunique() < 2 or acting["robustness"].nunique() < 2:
                    continue
                rho, p = spearmanr(acting[column], acting["robustness"])
                middle = 0.5 * (dim["low"] + dim["high"])
                halves = {}
                below = acting[column] < middle
                for label, part in (("low", acting[below]), ("high", acting[~below])):
                    halves[label] = part["failure"].mean() if len(part) else math.nan
                third = np.minimum(np.floor(3 * (acting[column].to_numpy(np.float64) - dim["low"])
                                            / (dim["high"] - dim["low"])), 2)
                thirds = [float(acting["failure"].to_numpy(bool)[third == i].mean()) if np.any(third == i)
                          else math.nan for i in range(3)]
                entry["drivers"].append({"knob": name, "kind": "float", "spearman_rho": float(rho), "p": float(p),
                                         "failure_rate_low_half": float(halves["low"]),
                                         "failure_rate_high_half": float(halves["high"]),
                                         "failure_rate_thirds": thirds, "n": len(acting)})
            else:
                rates = {}
                for choice in dim["choices"]:
                    part = acting[acting[column] == choice]
                    rates[choice] = {"n": len(part), "failure_rate": float(part["failure"].mean()) if len(part)
                                     else math.nan,
                                     "ci": list(clopper_pearson(int(part["failure"].sum()), len(part)))}
                entry["drivers"].append({"knob": name, "kind": "choice", "rates": rates})
        entry["drivers"].sort(key=lambda d: -abs(d.get("spearman_rho", 0.0)) if d["kind"] == "float" else 1.0)
        out.append(entry)
    return out


def paired_volumes(table: Any) -> list[dict[str, Any]]:
    """Methods whose random draws are the same points (same search seeds and indices: the random sampler learns
    nothing) compared on them: b draws fail for the first method only, c for the second only; the difference of
    their volumes is (b - c) / n, with the exact McNemar p-value (binomial test of b in b + c at 1/2)."""
    from scipy.stats import binomtest

    draws = table[(table["sampler"] == "random") & (table["status"] == "ok")]
    u_columns = sorted(c for c in draws if c.startswith("u."))
    out = []
    for a, b in itertools.combinations(sorted(draws["method"].unique()), 2):
        left = draws[draws["method"] == a].set_index(["search_seed", "index"])
        right = draws[draws["method"] == b].set_index(["search_seed", "index"])
        common = left.index.intersection(right.index)
        same = np.all(left.loc[common, u_columns].to_numpy() == right.loc[common, u_columns].to_numpy(), axis=1)
        common = common[same]
        if not len(common):
            continue
        fa, fb = left.loc[common, "failure"].to_numpy(bool), right.loc[common, "failure"].to_numpy(bool)
        only_a, only_b = int(np.sum(fa & ~fb)), int(np.sum(~fa & fb))
        p = binomtest(only_a, only_a + only_b, 0.5).pvalue if only_a + only_b else 1.0
        out.append({"methods": [a, b], "draws": len(common), "volume": [float(fa.mean()), float(fb.mean())],
                    "only_first": only_a, "only_second": only_b, "difference": (only_a - only_b) / len(common),
                    "mcnemar_p": float(p)})
    return out


def falsify_analysis(table: Any, spec: dict[str, Any]) -> dict[str, Any]:
    """Every number of the report (rules 1-4) from the simulation table and the spec (``FalsifySpec.to_dict``)."""
    dims, eps = spec["dims"], float(spec["region_eps"])
    searches = [search_summary(rows, dims, eps) for _, rows in table.groupby("search", sort=True)]
    pooled = []
    for (method, sampler), rows in table.groupby(["method", "sampler"], sort=True):
        k, n = int(rows["failure"].sum()), len(rows)
        pooled.append({"method": method, "sampler": sampler, "simulations": n, "failures": k,
                       "failure_rate": k / n, "failure_rate_ci": list(clopper_pearson(k, n))})
    several_seeds = any(len({s["search_seed"] for s in searches if s["method"] == m and s["sampler"] == sm}) > 1
                        for m, sm in {(s["method"], s["sampler"]) for s in searches})
    return {"name": spec["name"], "protocol": spec["protocol"], "objective": spec["objective"],
            "region_eps": eps, "dims": dims, "scenes": spec["scenes"], "searches": searches, "pooled": pooled,
            "comparison": compare_samplers(searches) if several_seeds or
            len({s["sampler"] for s in searches}) > 1 else [],
            "volume": failure_volume(table, dims, spec["objective"]) if (table["sampler"] == "random").any() else [],
            "paired_volumes": paired_volumes(table),
            "shared_volumes": shared_volumes(table, spec["objective"]),
            "importance_volume": importance_volume(table),
            "wall_time_s_per_sim": float(table["wall_time_s"].mean())}


def _ci(values: Any, digits: int = 1) -> str:
    mean, low, high = values
    if low == high:
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def format_falsify(analysis: dict[str, Any]) -> str:
    """The analysis as text: the searches, the sampler comparison, the failure-region volumes."""
    objective = analysis["objective"]
    if objective.get("agents", "at_fault") == "hidden":
        rule = (f"robustness = min(TTC_min with the hidden interactor, {objective['cap_s']:g} s) - "
                f"{objective['threshold_s']:g} s (none in the scene: the cap)")
    else:
        rule = (f"robustness = min(TTC_min at fault, {objective['cap_s']:g} s) - {objective['threshold_s']:g} s, "
                f"-{objective['threshold_s']:g} s at an at-fault collision")
    lines = [f"falsification {analysis['name']} ({analysis['protocol']}): {rule}; failure: robustness < 0",
             f"space: {', '.join(_describe_dim(d) for d in analysis['dims'])}",
             *([f"search seeds: {' '.join(map(str, analysis['search_seeds']))} (a report over these alone)"]
               if analysis.get("search_seeds") is not None else []),
             f"episode wall time: {analysis['wall_time_s_per_sim']:.2f} s per simulation (mean, one worker)", "",
             "searches (failure rate with its Clopper-Pearson 95 % interval; regions: single-linkage clusters at "
             f"eps {analysis['region_eps']:g}; cells: failure cells of 3 bins per float knob x the choices)",
             f"{'search':<28}{'sims':>6}{'fail':>6}  {'rate [95% CI]':<22}{'first':>7}{'regions':>9}{'cells':>7}"
             f"{'errors':>8}"]
    for s in analysis["searches"]:
        low, high = s["failure_rate_ci"]
        rate = f"{s['failure_rate']:.3f} [{low:.3f}, {high:.3f}]"
        first = s["sims_to_first_failure"] or "-"
        lines.append(f"{s['search']:<28}{s['simulations']:>6}{s['failures']:>6}  {rate:<22}{first!s:>7}"
                     f"{s['regions']:>9}{s['cells']:>7}{s['errors']:>8}")
    if analysis["comparison"]:
        lines += ["", "samplers against random (mean over search seeds, Student-t 95 % CI over seeds; first: a search "
                      "without failure counts as budget + 1)",
                  f"{'method':<10}{'sampler':<9}{'seeds':>6}  {'failures/100':<24}{'sims to first':<28}"
                  f"{'regions':<22}{'cells':<22}{'x random (fail, regions, cells)':<24}"]
        for c in analysis["comparison"]:
            ratios = ", ".join(f"{c[f'{n}_vs_random']:.2f}" + _ratio_text(c.get(f"{n}_vs_random_ci"))
                               for n in ("failures_per_100", "regions", "cells"))
            none = f" ({c['searches_without_failure']} none)" if c["searches_without_failure"] else ""
            lines.append(f"{c['method']:<10}{c['sampler']:<9}{c['seeds']:>6}  {_ci(c['failures_per_100']):<24}"
                         f"{_ci(c['sims_to_first_failure']) + none:<28}{_ci(c['regions']):<22}"
                         f"{_ci(c['cells']):<22}{ratios}")
    for v in analysis["volume"]:
        low, high = v["volume_ci"]
        lines += ["", f"failure-region volume of {v['method']} ({v['protocol']}): {v['volume']:.3f} "
                      f"[{low:.3f}, {high:.3f}] of the space ({v['failures']} of {v['draws']} uniform draws fail)"]
        if "other_objective" in v:
            o = v["other_objective"]
            lines.append(f"  under the {o['agents']} objective, the same draws: {o['volume']:.3f} "
                         f"[{o['volume_ci'][0]:.3f}, {o['volume_ci'][1]:.3f}] ({o['failures']} fail)")
        for d in v["drivers"]:
            if d["kind"] == "float":
                thirds = " / ".join(f"{r:.2f}" for r in d.get("failure_rate_thirds", []))
                lines.append(f"  {d['knob']:<26} spearman(knob, robustness) {d['spearman_rho']:+.2f} (p {d['p']:.3g});"
                             f" failure rate by third {thirds}")
            else:
                rates = ", ".join(f"{c} {r['failure_rate']:.2f} (n {r['n']})" for c, r in d["rates"].items())
                lines.append(f"  {d['knob']:<26} failure rate by choice: {rates}")
    for pair in analysis.get("paired_volumes", []):
        a, b = pair["methods"]
        lines += ["", f"{a} against {b} on the same {pair['draws']} uniform draws: volume {pair['volume'][0]:.3f} vs "
                      f"{pair['volume'][1]:.3f}; {pair['only_first']} draws fail for {a} only, {pair['only_second']} "
                      f"for {b} only (exact McNemar p {pair['mcnemar_p']:.3g})"]
    shared = analysis.get("shared_volumes") or {}
    if shared.get("methods"):
        agents = [a for a in ("hidden", "at_fault") if a in shared["methods"][0]]
        lines += ["", f"volumes on the {shared['draws']} uniform draws every method shares (Clopper-Pearson 95 %; "
                      "progress: mean metres; stuck: share of episodes)",
                  f"{'method':<12}" + "".join(f"{a + ' objective':<30}" for a in agents) + "progress  stuck"]
        for entry in shared["methods"]:
            cells = "".join(f"{_volume_text(entry[a]):<30}" for a in agents)
            lines.append(f"{entry['method']:<12}{cells}{entry.get('progress_m', math.nan):>8.1f}"
                         f"{entry.get('stuck', math.nan):>7.2f}")
    for v in analysis.get("importance_volume", []):
        low, high = v["volume_ci"]
        lines += ["", f"importance-weighted volume of {v['method']} from {v['sampler']} ({v['seeds']} seed(s), "
                      f"{v['simulations']} sims, {v['failures']} failures): {v['volume']:.3f} [{low:.3f}, {high:.3f}] "
                      f"(self-normalised, delta-method 95 %); plain {v['volume_plain']:.3f}; effective sample size "
                      f"{v['ess']:.1f}"]
    return "\n".join(lines) + "\n"


def _ratio_text(ci: list[float] | None) -> str:
    if not ci or not all(math.isfinite(x) for x in ci):
        return ""
    return f" [{ci[0]:.2f}, {ci[1]:.2f}]"


def _volume_text(v: dict[str, Any]) -> str:
    return f"{v['volume']:.3f} [{v['ci'][0]:.3f}, {v['ci'][1]:.3f}] ({v['failures']})"


def _describe_dim(dim: dict[str, Any]) -> str:
    if dim["kind"] == "float":
        return f"{dim['name']} [{dim['low']:g}, {dim['high']:g}] {dim['unit']}".rstrip()
    return f"{dim['name']} {{{', '.join(dim['choices'])}}}"


def plot_boundaries(table: Any, dims: list[dict[str, Any]], method: str, path: str | Path) -> Path | None:
    """Failure boundary of ``method`` per pair of float knobs: every simulation (all samplers) in the pair's plane,
    coloured by robustness (red below zero), failures as crosses, over the failing share of the simulations in
    each cell of a 8 x 8 grid (the other knobs marginalised as the searches sampled them). None with < 2 knobs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import TwoSlopeNorm

    floats = [d for d in dims if d["kind"] == "float"]
    rows = table[(table["method"] == method) & (table["status"] == "ok")]
    pairs = list(itertools.combinations(floats, 2))
    if not pairs or not len(rows):
        return None
    cols = min(3, len(pairs))
    nrows = math.ceil(len(pairs) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.6 * cols, 4.0 * nrows), squeeze=False, layout="constrained")
    lo = float(rows["robustness"].min())
    hi = float(rows["robustness"].max())
    norm = TwoSlopeNorm(vcenter=0.0, vmin=min(lo, -1e-3), vmax=max(hi, 1e-3))
    scatter = None
    for ax, (a, b) in zip(axes.flat, pairs, strict=False):
        part = rows[rows[f"knob.{a['name']}"].notna() & rows[f"knob.{b['name']}"].notna()]
        x, y = part[f"knob.{a['name']}"].to_numpy(float), part[f"knob.{b['name']}"].to_numpy(float)
        failed = part["failure"].to_numpy(bool)
        edges_x, edges_y = np.linspace(a["low"], a["high"], 9), np.linspace(b["low"], b["high"], 9)
        total, _, _ = np.histogram2d(x, y, bins=(edges_x, edges_y))  # (8, 8)
        fails, _, _ = np.histogram2d(x[failed], y[failed], bins=(edges_x, edges_y))  # (8, 8)
        share = np.where(total > 0, fails / np.maximum(total, 1), np.nan)
        ax.pcolormesh(edges_x, edges_y, share.T, cmap="Greys", vmin=0, vmax=1, alpha=0.45, shading="flat")
        scatter = ax.scatter(x[~failed], y[~failed], c=part["robustness"].to_numpy(float)[~failed], cmap="RdBu",
                             norm=norm, s=16, edgecolors="0.4", linewidths=0.3)
        ax.scatter(x[failed], y[failed], c=part["robustness"].to_numpy(float)[failed], cmap="RdBu", norm=norm,
                   s=30, marker="X", edgecolors="black", linewidths=0.4)
        ax.set_xlim(a["low"], a["high"])
        ax.set_ylim(b["low"], b["high"])
        ax.set_xlabel(f"{a['name']} [{a['unit']}]")
        ax.set_ylabel(f"{b['name']} [{b['unit']}]")
        ax.set_title(f"{len(part)} sims, {int(failed.sum())} failures", fontsize=9)
    for ax in list(axes.flat)[len(pairs):]:
        ax.axis("off")
    if scatter is not None:
        fig.colorbar(scatter, ax=axes, shrink=0.8, label="robustness [s] (< 0: failure)")
    fig.suptitle(f"{method}: failure boundary per knob pair (grey: failing share per cell; X: failure)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_html(path: str | Path, text: str, figures: list[Path]) -> Path:
    """The report page: the text, then each boundary figure (relative links)."""
    path = Path(path)
    images = "\n".join(f'<h2>{html.escape(f.stem)}</h2>\n<img src="{html.escape(f.name)}" '
                       f'alt="{html.escape(f.stem)}" style="max-width:100%">' for f in figures)
    path.write_text("<!doctype html>\n<html><head><meta charset=\"utf-8\"><title>riskmap falsify</title></head>\n"
                    f"<body>\n<h1>Falsification</h1>\n<pre>{html.escape(text)}</pre>\n{images}\n</body></html>\n")
    return path
