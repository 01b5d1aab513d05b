"""``riskmap frontier``: each risk-aware method swept over its risk weight, the baselines once, and the
safety-progress comparison of ``results.frontier`` on the rows.

A frontier spec is a sweep spec (scenes, ``[config]``, protocols, seeds; ``sim.engine.sweep``) with a
``[frontier]`` table instead of ``methods`` and ``[grid]``::

    [frontier]
    methods = ["ours", "o-risk"]          # risk-aware methods, swept over the weight
    weight = "optimizer.w_risk"            # the RunConfig key of their risk weight
    weights = [0.5, 1, 2, 4, 8]
    baselines = ["noap", "full-obs"]       # run once, at the base config (NOAP sets the target progress)
    fractions = [0.90, 0.95]               # matched progress, as shares of NOAP's
    safety = ["critical_moments_at_fault", "collision_at_fault", "stuck"]

It runs as two sweeps in one directory, ``DIR/risk`` (the methods at every weight) and ``DIR/baselines``, with
the sweep engine's resume, engines and failure rows; ``DIR/frontier.{json,txt,png,html}`` are the analysis.
"""

from __future__ import annotations

import copy
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from results.frontier import DEFAULT_FRACTIONS, DEFAULT_SAFETY
from sim.engine.sweep import SweepSpec, knob_column, read_toml, spec_from_dict

FRONTIER_KEYS = ("methods", "weight", "weights", "baselines", "fractions", "safety")

BUILTIN_FRONTIER = '''# The built-in frontier (`riskmap frontier` with no spec): the two learned risk maps over the
# paper's risk weight, against NOAP and the full-observability bound, on the built-in mixed corpus
# (critical scenes at sim.corpora.MIXED_HAZARD_PREVALENCE, the rest their benign twins), both protocols.
name = "frontier-builtin"
protocols = ["open_loop", "closed_loop"]
seeds = [0]

[scenes]
builtin = "mixed"
limit = 24

[frontier]
methods = ["ours", "o-risk"]
weight = "optimizer.w_risk"
weights = [0.5, 1.0, 2.0, 4.0, 8.0]
baselines = ["noap", "full-obs"]
'''


@dataclass(frozen=True)
class FrontierSpec:
    """A frontier: the two sweeps it runs and what it compares.

    Attributes:
        risk: the sweep of the risk-aware methods over the weight.
        baselines: the sweep of the baselines (no grid).
        weight_key: the dotted ``RunConfig`` key of the weight.
        weights: the weights.
        methods: the risk-aware methods.
        baseline_methods: the baselines.
        fractions: matched-progress targets as shares of NOAP's progress.
        safety: the safety metrics compared.
    """

    risk: SweepSpec
    baselines: SweepSpec
    weight_key: str
    weights: tuple[float, ...]
    methods: tuple[str, ...]
    baseline_methods: tuple[str, ...]
    fractions: tuple[float, ...]
    safety: tuple[str, ...]


def frontier_from_dict(data: dict[str, Any], where: str = "frontier spec") -> FrontierSpec:
    """A ``FrontierSpec`` from parsed TOML; unknown keys and bad values are refused by name."""
    from results.metrics import METRICS

    data = copy.deepcopy(data)
    table = data.pop("frontier", None)
    if not isinstance(table, dict):
        raise ValueError(f"{where}: needs a [frontier] table ({', '.join(FRONTIER_KEYS)})")
    for key in ("methods", "grid", "design"):
        if key in data:
            raise ValueError(f"{where}: {key!r} belongs to sweeps; a frontier sets its methods and grid in [frontier]")
    unknown = sorted(set(table) - set(FRONTIER_KEYS))
    if unknown:
        raise ValueError(f"{where}.frontier: unknown key(s) {unknown}; known: {list(FRONTIER_KEYS)}")
    methods = tuple(table.get("methods", ()))
    weights = tuple(float(w) for w in table.get("weights", ()))
    baselines = tuple(table.get("baselines", ("noap", "full-obs")))
    fractions = tuple(float(f) for f in table.get("fractions", DEFAULT_FRACTIONS))
    safety = tuple(table.get("safety", DEFAULT_SAFETY))
    weight_key = str(table.get("weight", "optimizer.w_risk"))
    if not methods:
        raise ValueError(f"{where}.frontier.methods: name at least one risk-aware method")
    if len(weights) < 2 or any(w < 0 for w in weights) or list(weights) != sorted(set(weights)):
        raise ValueError(f"{where}.frontier.weights: expected >= 2 increasing weights >= 0, got {list(weights)}")
    if "noap" not in baselines:
        raise ValueError(f"{where}.frontier.baselines: NOAP must be a baseline (its progress sets the targets)")
    if set(methods) & set(baselines):
        raise ValueError(f"{where}.frontier: {sorted(set(methods) & set(baselines))} both swept and baseline")
    if not fractions or not all(0 < f <= 1.5 for f in fractions):
        raise ValueError(f"{where}.frontier.fractions: expected shares of NOAP's progress in (0, 1.5], got "
                         f"{list(fractions)}")
    unknown_metrics = [m for m in safety if m not in METRICS]
    if unknown_metrics:
        raise ValueError(f"{where}.frontier.safety: unknown metric(s) {unknown_metrics} (riskmap list metrics)")
    risk = spec_from_dict({**data, "name": f"{data.get('name', 'frontier')}-risk", "methods": list(methods),
                           "grid": {weight_key: list(weights)}}, f"{where} (risk sweep)")
    base = spec_from_dict({**data, "name": f"{data.get('name', 'frontier')}-baselines", "methods": list(baselines)},
                          f"{where} (baseline sweep)")
    return FrontierSpec(risk, base, weight_key, weights, methods, baselines, fractions, safety)


def load_frontier_spec(path: str | Path | None) -> FrontierSpec:
    """The frontier of TOML file ``path`` (None: ``BUILTIN_FRONTIER``)."""
    if path is None:
        return frontier_from_dict(tomllib.loads(BUILTIN_FRONTIER), "builtin frontier")
    return frontier_from_dict(read_toml(path, "frontier spec"), str(path))


def run_frontier(spec: FrontierSpec, out_dir: str | Path, **sweep_options: Any) -> list[Any]:
    """Run both sweeps into ``out_dir/risk`` and ``out_dir/baselines`` (resumable); their ``SweepResult``s."""
    from sim.engine.sweep import run_sweep

    out = Path(out_dir)
    return [run_sweep(spec.risk, out / "risk", corpora_dir=corpora_dir(out), **sweep_options),
            run_sweep(spec.baselines, out / "baselines", corpora_dir=corpora_dir(out), **sweep_options)]


def corpora_dir(out_dir: str | Path) -> Path:
    """Where both sweeps of a frontier find a ``[scenes.build]`` corpus: built once, in the risk sweep's."""
    return Path(out_dir) / "risk" / "corpora"


def frontier_rows(spec: FrontierSpec, out_dir: str | Path) -> Any:
    """Both sweeps' episode rows with a ``weight`` column (NaN for the baselines)."""
    import pandas as pd

    from results.store import load_sweep

    out = Path(out_dir)
    risk, base = load_sweep(out / "risk"), load_sweep(out / "baselines")
    if len(risk):
        risk = risk.assign(weight=risk[knob_column(spec.weight_key)].astype(float))
    if len(base):
        base = base.assign(weight=float("nan"))
    return pd.concat([frame for frame in (risk, base) if len(frame)], ignore_index=True)


def write_frontier(spec: FrontierSpec, out_dir: str | Path) -> dict[str, Any]:
    """Analyse the rows and write ``frontier.json``, ``frontier.txt``, ``frontier-<subset>.png`` and
    ``frontier.html``; returns the analysis."""
    import json

    from results.frontier import format_frontier, frontier_analysis, plot_frontier
    from results.store import json_ready

    out = Path(out_dir)
    analysis = frontier_analysis(frontier_rows(spec, out), spec.methods, spec.baseline_methods, spec.fractions,
                                 spec.safety)
    analysis["weight_key"] = spec.weight_key
    (out / "frontier.json").write_text(json.dumps(json_ready(analysis), indent=2, allow_nan=False) + "\n")
    text = format_frontier(analysis)
    (out / "frontier.txt").write_text(text)
    figures = []
    subsets = sorted({s for per in analysis["protocols"].values() for s in per},
                     key=("all", "critical", "benign").index)
    for subset in subsets:
        figures.append(plot_frontier(analysis, out / f"frontier-{subset}.png", subset=subset))
    _write_html(out / "frontier.html", text, figures)
    return analysis


def _write_html(path: Path, text: str, figures: list[Path]) -> None:
    import base64
    import html

    images = "".join(f'<h2>{html.escape(p.stem)}</h2><img style="max-width:100%" '
                     f'src="data:image/png;base64,{base64.b64encode(p.read_bytes()).decode()}">' for p in figures)
    path.write_text(f"<!doctype html><html><head><meta charset='utf-8'><title>riskmap frontier</title></head>"
                    f"<body><h1>Safety-progress frontier</h1>{images}<h2>Numbers</h2><pre>{html.escape(text)}</pre>"
                    "</body></html>\n")
