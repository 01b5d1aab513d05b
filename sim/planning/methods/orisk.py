"""O-Risk: the paper's ablation, the risk predictor trained on raw logs only (no generated hidden agents)."""

from __future__ import annotations

from sim.planning.methods.base import register_planner
from sim.planning.methods.noap import NoapPlanner


@register_planner("o-risk")
class OriskPlanner(NoapPlanner):
    """Original-Risk: NOAP's optimizer plus R(s, t) from the predictor trained on raw logs only."""

    risk_model_name = "learned-raw"
