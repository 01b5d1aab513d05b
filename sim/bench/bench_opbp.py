"""OPBP decision latency: Scene-Informer prediction + the shared optimizer per plan, one torch thread, beside NOAP.

Runs open-loop episodes of ``opbp`` on the first scenes of the built-in corpus (built and cached on
first use) and times, per planning step, ``OpbpPlanner.predict`` (track memory, anchors in the shadows,
the network, predicted boxes on the path and their weights) and the whole ``plan`` (prediction plus the
optimizer); NOAP's ``plan`` on the same scenes is the baseline. torch runs on one thread.

    riskmap bench opbp [--json] [--scenes 8]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sim.bench import print_report


def main(argv: list[str] | None = None) -> int:
    import torch

    from scenarios.womd import iter_scenes_with_refs
    from sim.corpora import default_corpus
    from sim.planning.methods import make_planner
    from sim.planning.methods.opbp import OpbpPlanner
    from sim.protocols.open_loop import run_open_loop

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--scenes", type=int, default=8, help="corpus scenes to drive")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    predict_s: list[float] = []
    anchors: list[int] = []
    obstacles: list[int] = []

    class Timed(OpbpPlanner):
        def predict(self, planner_input):  # type: ignore[no-untyped-def]
            start = time.perf_counter()
            prediction = super().predict(planner_input)
            predict_s.append(time.perf_counter() - start)
            anchors.append(int(prediction.anchor_xy_m.shape[0]))
            obstacles.append(int(prediction.obstacle_s_m.shape[0]))
            return prediction

    opbp, noap = Timed(), make_planner("noap")
    opbp.predictor  # noqa: B018 load the checkpoint before timing
    plan_s: dict[str, list[float]] = {"opbp": [], "noap": []}
    scenes = 0
    for _, scenario in iter_scenes_with_refs([str(default_corpus(progress=False))]):
        if scenes >= args.scenes:
            break
        scenes += 1
        for name, planner in (("opbp", opbp), ("noap", noap)):
            log, _ = run_open_loop(scenario, planner)
            plan_s[name] += list(log.solve_time_s[np.isfinite(log.solve_time_s)])
    report = {
        "plan_median_ms": 1e3 * float(np.median(plan_s["opbp"])),
        "plan_p90_ms": 1e3 * float(np.percentile(plan_s["opbp"], 90)),
        "predict_median_ms": 1e3 * float(np.median(predict_s)),
        "predict_p90_ms": 1e3 * float(np.percentile(predict_s, 90)),
        "baseline_noap_plan_median_ms": 1e3 * float(np.median(plan_s["noap"])),
        "anchors_median": float(np.median(anchors)),
        "decisions_with_predicted_obstacles_fraction": float(np.mean(np.array(obstacles) > 0)),
        "predicted_obstacles_median_when_any": float(np.median([o for o in obstacles if o] or [0])),
        "decisions": len(predict_s),
        "scenes": scenes,
        "torch_threads": torch.get_num_threads(),
        "checkpoint_sha256": opbp.predictor.sha256[:16],
    }
    print_report(report, args.json, width=45)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
