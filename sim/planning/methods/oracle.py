"""Diagnostic oracles: NOAP's optimizer plus the learned models' training labels, perfectly predicted.

Not methods of the paper and not in its tables: they answer whether O-Risk and Ours fall short of the
paper's ordering because of the network's error (the oracle then does better) or because of the
labels, the optimizer's weights or the scenes (the oracle does no better). They see future tracks and
hidden agents (``risk.oracle``), so they run under the open loop only.
"""

from __future__ import annotations

from sim.planning.methods.base import register_planner
from sim.planning.methods.noap import NoapPlanner


@register_planner("oracle-raw")
class OracleRawPlanner(NoapPlanner):
    """Diagnostic, open loop only: O-Risk with a perfect predictor (R(s, t) from its raw training labels)."""

    risk_model_name = "oracle-raw"
    protocols = ("open_loop",)


@register_planner("oracle-augmented")
class OracleAugmentedPlanner(NoapPlanner):
    """Diagnostic, open loop only: Ours with a perfect predictor (R(s, t) from its augmented training labels)."""

    risk_model_name = "oracle-augmented"
    protocols = ("open_loop",)
