"""Is the hazard there? The two measures of issue 17 item 4, from a run's step tables.

A corpus of occlusion-critical scenes is only worth its name if a planner that ignores occlusion
(NOAP) actually meets the hidden agent in a critical way. Two measures, both from the per-step
columns that ``hazard_step_columns`` adds to every episode's step table:

- **unseen critical scenes**: the share of a method's episodes (one protocol) in which a hidden agent
  (``EpisodeLog.agent_hidden``, the scene's occluded interactors and generated hidden agents) comes
  within ``CRITICAL_TTC_S`` of the ego while it is a surprise: not yet seen, or first seen less than
  ``unseen_window_s`` (1 s, a driver's perception-reaction time) before (``hidden_critical_unseen``).
  Issue 28 changed the rule from "no hidden agent perceived in the second before": under it a car that
  appears 0.2 s before a constant-velocity TTC of 0.5 s counted as seen, which is what a left turn across
  oncoming traffic gives (the turning ego's straight-line TTC becomes finite only at the last moment); on
  the 11 left-turn scenes of a fresh seed (4242) NOAP collided at fault in 8 open-loop episodes that the
  old rule called unhazardous;
- **hidden lowest-TTC share**: over the critical-moment steps counting agents ahead of the ego only
  (``ttc_min_ahead_s`` < 3 s; an agent ahead is one not behind the ego's centre along its heading, as
  ``results.metrics.MetricContext.ahead``), the share at which the lowest-TTC agent ahead is hidden
  (``ttc_min_ahead_hidden``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from results.episode import EpisodeLog
from results.metrics import CRITICAL_TTC_S, MetricContext

UNSEEN_WINDOW_S = 1.0  # [s] "unseen in the second before"
HAZARD_TARGET = 0.70  # [-] share of NOAP's episodes with an unseen critical hidden agent a critical corpus needs
HAZARD_STEP_COLUMNS = ("ttc_min_ahead_s", "ttc_min_ahead_hidden", "hidden_unseen_1s", "hidden_critical_unseen")


def hazard_step_columns(log: EpisodeLog, context: MetricContext | None = None,
                        unseen_window_s: float = UNSEEN_WINDOW_S) -> dict[str, np.ndarray]:
    """Per-step (T,) columns of the hazard measures.

    Columns: ``ttc_min_ahead_s`` (raw TTC of the lowest-TTC agent ahead, inf if none),
    ``ttc_min_ahead_hidden`` (that agent is hidden), ``hidden_unseen_1s`` (no hidden agent had been
    perceived more than ``unseen_window_s`` before the step: each is unseen so far or first seen within it;
    an agent seen at the first step is no surprise), ``hidden_critical_unseen`` (some hidden agent within
    ``CRITICAL_TTC_S`` at the step that is unseen so far or first seen within the window).
    """
    ctx = context if context is not None and context.log is log else MetricContext(log)
    ttc = ctx.pairs.ttc_s  # (T, A)
    ahead_ttc = np.where(ctx.ahead, ttc, np.inf)  # (T, A)
    num_steps = log.num_steps
    if log.num_agents:
        nearest = ahead_ttc.argmin(axis=1)  # (T,)
        ahead_min = ahead_ttc[np.arange(num_steps), nearest]
        ahead_hidden = np.isfinite(ahead_min) & log.agent_hidden[nearest]
    else:
        ahead_min, ahead_hidden = np.full(num_steps, np.inf), np.zeros(num_steps, bool)
    hidden = np.flatnonzero(log.agent_hidden)
    window = max(round(unseen_window_s / log.dt_s), 1)
    steps = np.arange(num_steps)
    visible = log.agent_visible[hidden]  # (H, T)
    first = np.where(visible.any(axis=1), visible.argmax(axis=1), num_steps)  # (H,) first step seen (T: never)
    first = np.where(first == 0, -num_steps, first)  # seen from the first step: seen all along, no surprise
    surprise = first[:, None] >= steps[None, :] - window  # (H, T) unseen so far, or first seen within the window
    critical = ttc[:, hidden].T < CRITICAL_TTC_S  # (H, T)
    return {"ttc_min_ahead_s": ahead_min, "ttc_min_ahead_hidden": ahead_hidden,
            "hidden_unseen_1s": surprise.all(axis=0) if hidden.size else np.ones(num_steps, bool),
            "hidden_critical_unseen": (critical & surprise).any(axis=0)}


def hazard_measures(steps: Any, method: str = "noap") -> dict[str, dict[str, float]]:
    """The two measures per protocol for ``method``'s episodes of a run's step table (pandas).

    Returns:
        protocol -> ``episodes``, ``episodes_unseen_critical``, ``unseen_critical_share``,
        ``critical_ahead_steps``, ``hidden_lowest_steps``, ``hidden_lowest_share`` (nan where no step).

    Raises:
        ValueError: the step table lacks the columns (a run from before they were recorded).
    """
    missing = [c for c in HAZARD_STEP_COLUMNS if c not in steps.columns]
    if missing:
        raise ValueError(f"hazard_measures: the step table has no column(s) {missing} (rerun the episodes)")
    out: dict[str, dict[str, float]] = {}
    mine = steps[steps["method"] == method]
    for protocol, group in mine.groupby("protocol", sort=True):
        per_episode = group.groupby(["scenario_id", "seed"])["hidden_critical_unseen"].any()
        critical = group[group["ttc_min_ahead_s"] < CRITICAL_TTC_S]
        hidden_lowest = int(critical["ttc_min_ahead_hidden"].sum())
        out[str(protocol)] = {
            "episodes": int(per_episode.size), "episodes_unseen_critical": int(per_episode.sum()),
            "unseen_critical_share": float(per_episode.mean()) if per_episode.size else float("nan"),
            "critical_ahead_steps": len(critical), "hidden_lowest_steps": hidden_lowest,
            "hidden_lowest_share": hidden_lowest / len(critical) if len(critical) else float("nan")}
    return out


def format_hazard(measures: dict[str, dict[str, float]], method: str = "noap") -> str:
    """One line per protocol, e.g. for the end of a run's report."""
    lines = []
    for protocol, m in measures.items():
        unseen = (f"in {m['episodes_unseen_critical']}/{m['episodes']} episodes "
                  f"({100 * m['unseen_critical_share']:.0f} %, want >= {100 * HAZARD_TARGET:.0f} %)"
                  if m["episodes"] else ": no episodes")
        lowest = (f"in {m['hidden_lowest_steps']}/{m['critical_ahead_steps']} critical steps ahead "
                  f"({100 * m['hidden_lowest_share']:.0f} %, want >= 50 %)" if m["critical_ahead_steps"]
                  else f": no critical steps (no agent ahead came within TTC {CRITICAL_TTC_S:g} s)")
        lines.append(f"hazard ({method}, {protocol}): hidden agent within TTC {CRITICAL_TTC_S:g} s unseen or first "
                     f"seen under {UNSEEN_WINDOW_S:g} s before {unseen}; hidden agent lowest-TTC {lowest}")
    return "".join(line + "\n" for line in lines)
