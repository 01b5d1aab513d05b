"""Ours: the paper's method, the risk predictor trained with generated hidden agents and several futures."""

from __future__ import annotations

from sim.planning.methods.base import register_planner
from sim.planning.methods.noap import NoapPlanner


@register_planner("ours")
class OursPlanner(NoapPlanner):
    """The paper's method: NOAP's optimizer plus R(s, t) from the predictor trained on augmented data."""

    risk_model_name = "learned-augmented"
