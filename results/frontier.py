"""Safety-progress frontiers: risk-aware methods compared at matched progress (issue 28 item 1, DESIGN.md 6).

A safer row that drives less is not better. Each risk-aware method is swept over its risk weight; per weight
it has a mean progress and a mean safety over scenes: a curve. Two methods are compared where they drive
equally far: at stated fractions f of NOAP's mean progress.

Steps, per protocol and scene subset (all scenes, the critical ones, the benign twins):

1. Per scene, the mean over seeds of progress and of each safety metric, at every (method, weight).
2. A method's curve: mean over scenes per weight, with percentile-bootstrap 95 % CIs over scenes
   (``scipy.stats.bootstrap``).
3. Matched progress: the target is P* = f x NOAP's mean progress. Along the method's weights in increasing
   order, the first adjacent pair (w_i, w_i+1) whose mean progress brackets P* gives lambda =
   (P(w_i) - P*) / (P(w_i) - P(w_i+1)) (linear in the weight index); every scene's safety at the match is
   (1 - lambda) S_s(w_i) + lambda S_s(w_i+1). No bracket: the method never drives that far (or that short)
   on the grid, and the comparison is not made (no extrapolation).
4. Comparisons: every pair of risk-aware methods at every fraction and safety metric: the paired difference
   over scenes (a - b), its bootstrap CI at the Bonferroni level 1 - 0.05/m and a sign-flip permutation p-value
   (``scipy.stats.permutation_test``, paired), Holm-corrected over the m comparisons of the report (Holm 1979:
   the k-th smallest p is scaled by m - k + 1, then made monotone).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

DEFAULT_SAFETY = ("critical_moments_at_fault", "collision_at_fault", "stuck")
DEFAULT_FRACTIONS = (0.90, 0.95)
SUBSETS = ("all", "critical", "benign")
CONFIDENCE = 0.95
_RESAMPLES = 2000  # bootstrap resamples (CIs of means of 10-100 scenes move in the third digit beyond this)


@dataclass(frozen=True)
class Match:
    """A method matched to a target progress: its bracketing weights and the per-scene values there.

    Attributes:
        method: the method.
        fraction: f, the target's share of NOAP's mean progress.
        target_progress_m: [m] f x NOAP's mean progress.
        weight_low, weight_high: the bracketing weights (equal when a grid weight hits the target).
        lam: [-] the interpolation share towards ``weight_high``.
        scenes: the scenes (sorted) the values are over.
        safety: metric -> (S,) values at the match, per scene.
    """

    method: str
    fraction: float
    target_progress_m: float
    weight_low: float
    weight_high: float
    lam: float
    scenes: tuple[str, ...]
    safety: dict[str, np.ndarray]

    @property
    def weight(self) -> float:
        """The weight at the match, interpolated in the weight's log (for reading, not for computing)."""
        if self.weight_low <= 0 or self.weight_high <= 0:
            return (1 - self.lam) * self.weight_low + self.lam * self.weight_high
        return math.exp((1 - self.lam) * math.log(self.weight_low) + self.lam * math.log(self.weight_high))


def _ci_mean(values: np.ndarray, confidence: float = CONFIDENCE, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean over scenes (both ends equal for a constant sample; NaN below 2)."""
    from scipy import stats

    values = np.asarray(values, np.float64)
    if values.size < 2:
        return float("nan"), float("nan")
    if np.all(values == values[0]):
        return float(values[0]), float(values[0])
    result = stats.bootstrap((values,), np.mean, confidence_level=confidence, n_resamples=_RESAMPLES,
                             method="percentile", random_state=np.random.default_rng(seed))
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def _paired_p(diff: np.ndarray, seed: int = 0) -> float:
    """Two-sided sign-flip permutation p-value of the mean paired difference (1 for an all-zero difference)."""
    from scipy import stats

    diff = np.asarray(diff, np.float64)
    if diff.size < 2 or np.all(diff == 0):
        return 1.0
    result = stats.permutation_test((diff,), np.mean, permutation_type="samples", n_resamples=9999,
                                    alternative="two-sided", random_state=np.random.default_rng(seed))
    return float(result.pvalue)


def holm(p_values: list[float]) -> list[float]:
    """Holm's step-down adjusted p-values (Holm 1979), in the input order."""
    m = len(p_values)
    order = np.argsort(p_values, kind="stable")
    adjusted = np.empty(m)
    running = 0.0
    for rank, index in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p_values[index]))
        adjusted[index] = running
    return adjusted.tolist()


def scene_table(rows: Any, safety: tuple[str, ...]) -> Any:
    """Per (protocol, scene_hazard, method, weight, scenario_id): the seed-mean of progress and each metric.

    ``rows``: episode rows with ``weight`` (NaN for the baselines); failed rows are left out."""
    ok = rows[rows["status"] == "ok"].copy()
    ok["weight"] = ok["weight"].fillna(-1.0)  # groupby drops NaN keys; -1 marks "no weight" (a baseline)
    if "scene_hazard" not in ok.columns:
        ok["scene_hazard"] = "unlabelled"
    keys = ["protocol", "scene_hazard", "method", "weight", "scenario_id"]
    return ok.groupby(keys, sort=True)[["progress_m", *safety]].mean().reset_index()


def _subset(table: Any, subset: str) -> Any:
    return table if subset == "all" else table[table["scene_hazard"] == subset]


def curves(table: Any, methods: tuple[str, ...], safety: tuple[str, ...]) -> list[dict[str, Any]]:
    """One entry per (method, weight): scenes, mean progress and safety with CIs (``table``: one subset)."""
    out = []
    for (method, weight), group in table.groupby(["method", "weight"], sort=True):
        if method not in methods:
            continue
        entry: dict[str, Any] = {"method": method, "weight": None if weight < 0 else float(weight),
                                 "scenes": len(group)}
        for column in ("progress_m", *safety):
            values = group[column].to_numpy(np.float64)
            low, high = _ci_mean(values)
            entry[column] = {"mean": float(values.mean()), "low": low, "high": high}
        out.append(entry)
    return out


def match(table: Any, method: str, target_m: float, fraction: float, safety: tuple[str, ...],
          scenes: tuple[str, ...]) -> Match | None:
    """``method`` at mean progress ``target_m`` over ``scenes`` (step 3 of the module docstring), or None."""
    mine = table[(table["method"] == method) & (table["scenario_id"].isin(scenes))]
    weights = sorted(w for w in mine["weight"].unique() if w >= 0)
    by_weight = {w: mine[mine["weight"] == w].set_index("scenario_id").reindex(list(scenes)) for w in weights}
    weights = [w for w in weights if not by_weight[w]["progress_m"].isna().any()]  # every scene at that weight
    progress = [float(by_weight[w]["progress_m"].mean()) for w in weights]
    for (w0, p0), (w1, p1) in itertools.pairwise(zip(weights, progress, strict=True)):
        if min(p0, p1) <= target_m <= max(p0, p1):
            lam = 0.0 if p0 == p1 else (p0 - target_m) / (p0 - p1)
            values = {m: (1 - lam) * by_weight[w0][m].to_numpy(np.float64) + lam * by_weight[w1][m].to_numpy(np.float64)
                      for m in safety}
            return Match(method, fraction, target_m, float(w0), float(w1), float(lam), scenes, values)
    if len(weights) == 1 and math.isclose(progress[0], target_m):
        w = weights[0]
        return Match(method, fraction, target_m, w, w, 0.0, scenes,
                     {m: by_weight[w][m].to_numpy(np.float64) for m in safety})
    return None


def frontier_analysis(rows: Any, risk_methods: tuple[str, ...], baselines: tuple[str, ...] = ("noap",),
                      fractions: tuple[float, ...] = DEFAULT_FRACTIONS,
                      safety: tuple[str, ...] = DEFAULT_SAFETY) -> dict[str, Any]:
    """Curves and matched-progress comparisons of a frontier's rows (module docstring), JSON-ready.

    ``rows``: episode rows of the risk-aware methods at each weight (``weight`` column) and of the baselines
    (``weight`` NaN); NOAP must be among the baselines (it sets the target progress).

    Returns:
        ``{"protocols": {protocol: {subset: {"scenes", "noap_progress_m", "curves", "baselines", "matches"}}},
        "comparisons": [...]}``, each comparison with its Holm-adjusted p-value over every comparison listed.
    """
    if "noap" not in baselines:
        raise ValueError("frontier_analysis: NOAP must be a baseline (its progress sets the targets)")
    table = scene_table(rows, safety)
    out: dict[str, Any] = {"safety": list(safety), "fractions": list(fractions), "risk_methods": list(risk_methods),
                           "baselines": list(baselines), "protocols": {}, "comparisons": []}
    comparisons: list[dict[str, Any]] = []
    for protocol in sorted(table["protocol"].unique()):
        per_protocol: dict[str, Any] = {}
        for subset in SUBSETS:
            part = _subset(table[table["protocol"] == protocol], subset)
            noap = part[part["method"] == "noap"]
            if noap.empty:
                continue
            # the scenes every method has rows for, at some weight: the curves and matches are over these
            scenes = set(noap["scenario_id"])
            for method in risk_methods:
                scenes &= set(part[part["method"] == method]["scenario_id"])
            scenes_t = tuple(sorted(scenes))
            if len(scenes_t) < 2:
                continue
            part = part[part["scenario_id"].isin(scenes_t)]
            noap_progress = float(part[part["method"] == "noap"]["progress_m"].mean())
            entry: dict[str, Any] = {"scenes": len(scenes_t), "noap_progress_m": noap_progress,
                                     "curves": curves(part, risk_methods, safety),
                                     "baselines": curves(part, baselines, safety), "matches": []}
            matches: dict[tuple[str, float], Match] = {}
            for fraction in fractions:
                for method in risk_methods:
                    found = match(part, method, fraction * noap_progress, fraction, safety, scenes_t)
                    entry["matches"].append({"method": method, "fraction": fraction,
                                             "target_progress_m": fraction * noap_progress,
                                             "matched": found is not None,
                                             **({"weight": found.weight, "weight_low": found.weight_low,
                                                 "weight_high": found.weight_high, "lam": found.lam,
                                                 **{m: float(found.safety[m].mean()) for m in safety}}
                                                if found else {"reason": "the weight grid never reaches it"})})
                    if found:
                        matches[(method, fraction)] = found
                for a, b in itertools.combinations(risk_methods, 2):
                    for metric in safety:
                        record = {"protocol": protocol, "subset": subset, "fraction": fraction, "a": a, "b": b,
                                  "metric": metric, "scenes": len(scenes_t)}
                        if (a, fraction) not in matches or (b, fraction) not in matches:
                            missing = [m for m in (a, b) if (m, fraction) not in matches]
                            comparisons.append({**record, "matched": False,
                                                "reason": f"{', '.join(missing)} never reaches the target"})
                            continue
                        diff = matches[(a, fraction)].safety[metric] - matches[(b, fraction)].safety[metric]
                        comparisons.append({**record, "matched": True, "diff": diff})
            per_protocol[subset] = entry
        out["protocols"][protocol] = per_protocol
    tested = [c for c in comparisons if c["matched"]]
    level = 1 - (1 - CONFIDENCE) / max(len(tested), 1)  # Bonferroni level of the printed CIs
    p_raw = [_paired_p(c["diff"], seed=i) for i, c in enumerate(tested)]
    for c, p, p_holm in zip(tested, p_raw, holm(p_raw), strict=True):
        diff = c.pop("diff")
        low, high = _ci_mean(diff, confidence=level)
        c.update(mean_diff=float(diff.mean()), ci_low=low, ci_high=high, ci_level=level, p=p, p_holm=p_holm)
    out["comparisons"] = comparisons
    return out


def format_frontier(analysis: dict[str, Any]) -> str:
    """The frontier as text: per protocol and subset the curves, then the matched comparisons."""
    safety = analysis["safety"]
    lines = []
    for protocol, subsets in analysis["protocols"].items():
        for subset, entry in subsets.items():
            lines.append(f"{protocol}, {subset} scenes (n = {entry['scenes']}): NOAP progress "
                         f"{entry['noap_progress_m']:.1f} m")
            header = f"  {'method':<10} {'weight':>6} {'progress m':>18} " + " ".join(f"{m:>30}" for m in safety)
            lines.append(header)
            for c in entry["baselines"] + entry["curves"]:
                weight = "-" if c["weight"] is None else f"{c['weight']:g}"
                cells = " ".join(f"{_cell(c[m]):>30}" for m in safety)
                lines.append(f"  {c['method']:<10} {weight:>6} {_cell(c['progress_m'], 1):>18} {cells}")
    lines.append("")
    lines.append("matched progress (a - b, paired over scenes; CI at the Bonferroni level, p Holm-corrected over "
                 f"{sum(c['matched'] for c in analysis['comparisons'])} comparisons):")
    for c in analysis["comparisons"]:
        what = f"  {c['protocol']:<11} {c['subset']:<8} {c['fraction']:.2f} x NOAP  {c['a']} - {c['b']}  {c['metric']}"
        if not c["matched"]:
            lines.append(f"{what}: not compared ({c['reason']})")
        else:
            lines.append(f"{what}: {c['mean_diff']:+.2f} [{c['ci_low']:+.2f}, {c['ci_high']:+.2f}] "
                         f"(n = {c['scenes']}, p = {c['p']:.3f}, Holm p = {c['p_holm']:.3f})")
    return "\n".join(lines) + "\n"


def _cell(stat: dict[str, float], digits: int = 2) -> str:
    return f"{stat['mean']:.{digits}f} [{stat['low']:.{digits}f}, {stat['high']:.{digits}f}]"


SAFETY_LABELS = {"critical_moments_at_fault": "at-fault critical moments [steps]",
                 "collision_at_fault": "at-fault collision rate [-]", "stuck": "stuck rate [-]"}


def _label_points(ax: Any, labels: list[tuple[str, float, float, Any]], height_pt: float = 9.0,
                  width_pt: float = 26.0) -> None:
    """Write each (text, x, y, colour) label beside its point, moved up in steps of a line's height while it
    would overlap one already written (the weights of two methods bunch where their curves meet NOAP's progress)."""
    ax.figure.canvas.draw()  # the axes' data-to-display transform is final once limits are set
    to_points = 72.0 / ax.figure.dpi
    placed: list[tuple[float, float]] = []  # label anchors in points
    for text, x, y, colour in sorted(labels, key=lambda item: (item[1], item[2])):
        px, py = (ax.transData.transform((x, y)) * to_points).tolist()
        lift = 4.0
        while any(abs(px - qx) < width_pt and abs(py + lift - qy) < height_pt for qx, qy in placed):
            lift += height_pt
        placed.append((px, py + lift))
        ax.annotate(text, (x, y), textcoords="offset points", xytext=(4, lift), fontsize=7, color=colour,
                    arrowprops=None if lift == 4.0 else {"arrowstyle": "-", "color": colour, "lw": 0.5})


def plot_frontier(analysis: dict[str, Any], path: Any, subset: str = "all") -> Any:
    """Safety against progress, one row per protocol, one column per safety metric: a line per risk-aware method
    through its weights (labelled), 95 % CI bars over scenes on both axes, the baselines as points, and the
    matched-progress targets as vertical lines. Writes ``path`` (PNG) and returns it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    safety = analysis["safety"]
    protocols = [p for p, subsets in analysis["protocols"].items() if subset in subsets]
    if not protocols:
        raise ValueError(f"plot_frontier: no protocol has the {subset!r} scenes")
    fig, axes = plt.subplots(len(protocols), len(safety), figsize=(5.2 * len(safety), 4.4 * len(protocols)),
                             squeeze=False)
    colours = plt.get_cmap("tab10")
    methods = analysis["risk_methods"] + analysis["baselines"]
    for row, protocol in enumerate(protocols):
        entry = analysis["protocols"][protocol][subset]
        for col, metric in enumerate(safety):
            ax = axes[row][col]
            labels: list[tuple[str, float, float, Any]] = []
            for k, method in enumerate(methods):
                points = [c for c in entry["curves"] + entry["baselines"] if c["method"] == method]
                if not points:
                    continue
                x = np.array([c["progress_m"]["mean"] for c in points])
                y = np.array([c[metric]["mean"] for c in points])
                xerr = np.abs(np.array([[c["progress_m"]["low"], c["progress_m"]["high"]] for c in points]).T - x)
                yerr = np.abs(np.array([[c[metric]["low"], c[metric]["high"]] for c in points]).T - y)
                baseline = method in analysis["baselines"]
                ax.errorbar(x, y, xerr=xerr, yerr=yerr, fmt="s" if baseline else "o-", color=colours(k % 10),
                            capsize=3, markersize=7 if baseline else 5, label=method, alpha=0.9)
                labels += [(f"w={c['weight']:g}", xi, yi, colours(k % 10))
                           for c, xi, yi in zip(points, x, y, strict=True) if c["weight"] is not None]
            for fraction in analysis["fractions"]:
                ax.axvline(fraction * entry["noap_progress_m"], color="grey", linestyle=":", linewidth=1)
                ax.annotate(f"{fraction:.2f} x NOAP", (fraction * entry["noap_progress_m"], 1.0),
                            xycoords=("data", "axes fraction"), rotation=90, va="top", ha="right", fontsize=7,
                            color="grey")
            _label_points(ax, labels)
            ax.set_xlabel("progress [m] (mean over scenes, 95 % CI)")
            ax.set_ylabel(SAFETY_LABELS.get(metric, metric))
            ax.set_title(f"{protocol}, {subset} scenes (n = {entry['scenes']})", fontsize=10)
            ax.grid(alpha=0.3)
            if row == 0 and col == 0:
                ax.legend(fontsize=8, loc="best")
    fig.suptitle("Safety against progress over the risk weight (lower right is better)", fontsize=12)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
