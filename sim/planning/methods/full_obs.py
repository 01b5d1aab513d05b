"""The full-observability reference: NOAP's planner, handed every agent, hidden ones included.

Not a method of the paper: the upper reference of Table I (DESIGN.md section 5). It plans exactly as
NOAP does (the shared optimizer, no risk term, the visible-obstacle collision term under constant
velocity), but the protocols give it every agent that exists at the step, whether the ego's sensor
sees it or not (``Planner.sees_all_agents``, ``sim.planning.perception.perceive``). Occlusion is the only
thing between it and NOAP, so the gap between the two is what any occlusion-aware method could gain;
a method's share of that gap says how much it takes (``results.tables.gap_closed``). It runs under
both protocols: in the closed loop a hidden agent exists from its insertion on, so it is seen from then.
"""

from __future__ import annotations

from sim.planning.methods.base import register_planner
from sim.planning.methods.noap import NoapPlanner


@register_planner("full-obs")
class FullObservabilityPlanner(NoapPlanner):
    """NOAP with no occlusion: the collision term holds every agent, seen or hidden (a reference, not a method)."""

    sees_all_agents = True
