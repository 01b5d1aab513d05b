"""Where risk maps put risk on the ego's own path: near it, or at the conflict ahead (issue 18's diagnosis).

Along NOAP's open-loop drive (every map reads the same views), each planning step asks every risk model for
its R(s, t) on the path and averages it over bands of the path ahead of the ego (default 0-15 m and 15-40 m)
and takes its maximum over the whole look-ahead. Steps are split into the *approach*, the ``window_s``
before a hidden agent first becomes visible, and the others. A map that marks conflict zones raises its far
band in the approach; a map whose risk rides with the ego raises its near band. The paper's risk cost
(sum R v^2) brakes on the near band at once and acts on the far band only once the ego is in it, so the two
kinds of map need different costs (``OptimizerConfig.risk_cost``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim.config import RunConfig
from sim.planning.methods.noap import NoapPlanner

DEFAULT_BANDS_M = ((0.0, 15.0), (15.0, 40.0))


@dataclass(frozen=True)
class BandRisk:
    """One model's risk on one band of the path ahead, in the approach window and elsewhere.

    Attributes:
        model: the risk model (``risk.models``).
        band: ``"0-15 m"`` (a band's mean) or ``"max 0-40 m"`` (the maximum over the look-ahead).
        approach: mean over approach steps [-].
        other: mean over the other steps [-].
        ratio: ``approach / other`` [-] (NaN when ``other`` is 0).
    """

    model: str
    band: str
    approach: float
    other: float
    ratio: float


class _Probe(NoapPlanner):
    """NOAP that, at each step, records every model's mean R(s, t) per band ahead (it never plans with them)."""

    name = "noap"

    def __init__(self, config: RunConfig, models: dict[str, Any], bands_m: Sequence[tuple[float, float]]) -> None:
        super().__init__(config.optimizer)
        self.models, self.bands_m = models, tuple(bands_m)
        self.rows: list[dict[str, float]] = []

    def reset(self) -> None:
        super().reset()
        for model in self.models.values():
            model.reset()
        self.rows = []

    def _plan(self, planner_input: Any) -> Any:
        query = planner_input.risk_query(self.horizon_t_s)
        row: dict[str, float] = {"step": float(planner_input.step)}
        reach = max(hi for _, hi in self.bands_m)
        for name, model in self.models.items():
            risk = model.predict(query)
            ahead = risk.s_m - planner_input.s_m  # (M,) [m]
            for lo, hi in self.bands_m:
                band = (ahead >= lo) & (ahead <= hi)
                row[f"{name}|{lo:g}-{hi:g} m"] = float(risk.values[:, band].mean()) if band.any() else np.nan
            whole = (ahead >= 0) & (ahead <= reach)
            row[f"{name}|max 0-{reach:g} m"] = float(risk.values[:, whole].max()) if whole.any() else np.nan
        self.rows.append(row)
        return super()._plan(planner_input)


def path_risk_profile(scene_paths: Sequence[str], models: Sequence[str] = ("learned-raw", "learned-augmented"),
                      bands_m: Sequence[tuple[float, float]] = DEFAULT_BANDS_M, window_s: float = 2.0,
                      config: RunConfig | None = None, seed: int = 0) -> dict[str, Any]:
    """Each model's band risks in the approach to hidden agents and elsewhere, over the scenes' NOAP drives.

    Returns:
        ``{"bands": [BandRisk as dicts], "scenes": N, "approach_steps": n, "other_steps": m, ...}``.

    Raises:
        ValueError: no scene has a hidden agent that comes into view after the first step (no approach).
    """
    from risk.models import make_risk_model
    from scenarios.womd import iter_scenarios
    from sim.protocols import get_protocol

    config = config or RunConfig()
    probe = _Probe(config, {m: make_risk_model(m) for m in models}, bands_m)
    protocol = get_protocol("open")
    approach: dict[str, list[float]] = {}
    other: dict[str, list[float]] = {}
    scenes = approach_steps = other_steps = 0
    for scene in iter_scenarios([str(p) for p in scene_paths]):
        probe.reset()
        log, *_ = protocol.run(scene, probe, seed, config)
        steps_before = round(window_s / log.dt_s)
        approach_window: set[int] = set()
        for agent in np.flatnonzero(log.agent_hidden):
            seen = np.flatnonzero(log.agent_visible[agent])
            if seen.size and seen[0] > 0:
                approach_window |= set(range(max(0, int(seen[0]) - steps_before), int(seen[0])))
        scenes += 1
        for row in probe.rows:
            in_approach = int(row["step"]) in approach_window
            approach_steps += in_approach
            other_steps += not in_approach
            for key, value in row.items():
                if key != "step" and np.isfinite(value):
                    (approach if in_approach else other).setdefault(key, []).append(value)
    if not approach_steps:
        raise ValueError(f"no approach step in {scenes} scene(s): no hidden agent comes into view after the "
                         "first step (use occlusion-critical scenes, riskmap scenes build --family critical)")
    bands = []
    for key in other:
        model, band = key.split("|")
        a, o = float(np.mean(approach.get(key, [np.nan]))), float(np.mean(other[key]))
        bands.append(dataclasses.asdict(BandRisk(model, band, a, o, a / o if o > 0 else float("nan"))))
    return {"bands": bands, "scenes": scenes, "approach_steps": approach_steps, "other_steps": other_steps,
            "window_s": window_s, "seed": seed, "protocol": "open_loop (NOAP's drive)"}


def format_profile(profile: dict[str, Any]) -> str:
    """The profile as a text table."""
    lines = [f"risk on the ego's path ahead along NOAP's drive: {profile['scenes']} scenes, "
             f"{profile['approach_steps']} approach steps (the {profile['window_s']:g} s before a hidden agent "
             f"is first seen), {profile['other_steps']} others",
             f"{'model':<20} {'band':<12} {'approach':>9} {'other':>9} {'ratio':>6}"]
    for b in profile["bands"]:
        lines.append(f"{b['model']:<20} {b['band']:<12} {b['approach']:>9.4f} {b['other']:>9.4f} {b['ratio']:>6.2f}")
    return "\n".join(lines)
