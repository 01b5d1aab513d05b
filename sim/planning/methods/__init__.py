"""The planning methods, one module each, behind one registry.

Importing this package (or anything in it) registers every built-in method. To add a method, write
a module here with a ``Planner`` subclass decorated ``@register_planner("name")`` and add the module
to ``BUILTIN_METHODS``; no protocol, loop or other method changes. A method defined elsewhere (a
notebook, a test) registers the same way and runs through the runner and the CLI.
"""

from __future__ import annotations

import importlib

from sim.planning.methods.base import (
    PLANNERS,
    EgoFrameMap,
    FieldOfView,
    Planner,
    PlannerInput,
    PredictedAgents,
    SpeedPlan,
    VisibleAgents,
    make_planner,
    path_occupancy_s,
    register_planner,
    unregister_planner,
)

# modules of sim.planning.methods: the paper's order, the worst-case phantom, the diagnostic oracles, the full-obs bound
BUILTIN_METHODS = ("noap", "orisk", "srqp", "opbp", "ours", "wc_phantom", "oracle", "full_obs")

PAPER_METHODS = ("noap", "o-risk", "srq-p", "opbp", "ours")  # the five methods of the paper's Table I
TABLE_METHODS = (*PAPER_METHODS, "full-obs")  # riskmap run's default: the five and the full-observability bound

for _module in BUILTIN_METHODS:
    importlib.import_module(f"sim.planning.methods.{_module}")

__all__ = [
    "BUILTIN_METHODS",
    "PAPER_METHODS",
    "PLANNERS",
    "TABLE_METHODS",
    "EgoFrameMap",
    "FieldOfView",
    "Planner",
    "PlannerInput",
    "PredictedAgents",
    "SpeedPlan",
    "VisibleAgents",
    "make_planner",
    "path_occupancy_s",
    "register_planner",
    "unregister_planner",
]
