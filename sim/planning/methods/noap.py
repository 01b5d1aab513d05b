"""NOAP: Non-Occlusion-Aware Planning, the paper's ablation without any occlusion reasoning."""

from __future__ import annotations

from sim.planning.methods.base import Planner, PlannerInput, SpeedPlan, register_planner


@register_planner("noap")
class NoapPlanner(Planner):
    """Non-Occlusion-Aware Planning: the shared optimizer with visible agents only, no risk term."""

    def _plan(self, planner_input: PlannerInput) -> SpeedPlan:
        return self.optimizer.solve(self.base_problem(planner_input))
