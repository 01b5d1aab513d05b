"""SRQ-P decision latency: the phantom-lane reachability and speed limit per plan, beside the whole plan and NOAP's.

Runs open-loop episodes of ``srq-p`` on the first scenes of the built-in corpus (built and cached on
first use) and times, per planning step, ``SrqpPlanner.assess`` (steps 2-4: field-of-view lookup of the
unseen intervals, closed-form reachable mass, speed limit) and the whole ``plan`` (with the shared
optimizer); NOAP's ``plan`` on the same scenes is the baseline. The one-off phantom-lane search (step 1,
once per path and map) is timed separately. Budget: 1 ms per decision (Park et al. claim under 5 ms).

    riskmap bench srq-p [--json] [--scenes 8]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sim.bench import print_report


def main(argv: list[str] | None = None) -> int:
    from scenarios.womd import iter_scenes_with_refs
    from sim.corpora import default_corpus
    from sim.planning.methods import make_planner
    from sim.planning.methods.srqp import SrqpPlanner, find_phantom_lanes
    from sim.protocols.open_loop import run_open_loop

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--scenes", type=int, default=8, help="corpus scenes to drive")
    args = parser.parse_args(argv)

    assess_s: list[float] = []
    lanes_s: list[float] = []
    num_lanes: list[int] = []
    limited = 0

    class Timed(SrqpPlanner):
        def assess(self, planner_input):  # type: ignore[no-untyped-def]
            nonlocal limited
            self.phantom_lanes(planner_input.path, planner_input.road_map)  # step 1 cached, not timed here
            start = time.perf_counter()
            state = super().assess(planner_input)
            assess_s.append(time.perf_counter() - start)
            limited += int(np.isfinite(state.speed_limit_mps))
            return state

    srqp, noap = Timed(), make_planner("noap")
    plan_s: dict[str, list[float]] = {"srq-p": [], "noap": []}
    scenes = 0
    for _, scenario in iter_scenes_with_refs([str(default_corpus(progress=False))]):
        if scenes >= args.scenes:
            break
        scenes += 1
        for name, planner in (("srq-p", srqp), ("noap", noap)):
            log, ego = run_open_loop(scenario, planner)
            plan_s[name] += list(log.solve_time_s[np.isfinite(log.solve_time_s)])
        start = time.perf_counter()
        num_lanes.append(len(find_phantom_lanes(ego.path, scenario.road_map, srqp.config)))
        lanes_s.append(time.perf_counter() - start)
    report = {
        "assess_median_us": 1e6 * float(np.median(assess_s)),
        "assess_p90_us": 1e6 * float(np.percentile(assess_s, 90)),
        "assess_max_us": 1e6 * float(np.max(assess_s)),
        "plan_median_us": 1e6 * float(np.median(plan_s["srq-p"])),
        "baseline_noap_plan_median_us": 1e6 * float(np.median(plan_s["noap"])),
        "phantom_lane_search_median_us": 1e6 * float(np.median(lanes_s)),
        "phantom_lanes_median": float(np.median(num_lanes)),
        "decisions": len(assess_s),
        "decisions_limited_fraction": limited / max(len(assess_s), 1),
        "scenes": scenes,
        "budget_us": 1000.0,
    }
    print_report(report, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
