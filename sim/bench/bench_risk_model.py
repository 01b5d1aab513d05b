"""Risk-model latency: one planning step of the learned risk model, batch 1, one CPU thread.

Timed per step (``full``): the predictor's inputs from the perception (FOV ray features, the map
chunks near the ego in its frame, the anchors), the network's forward pass (FOV encoding, map
encoding, fusion, decoder) in inference mode, and the interpolation and Gaussian filtering into
``R(s, t)``. The ray casting itself is the perception step every method shares; it is timed apart
(``ray_casting_median_ms``). The queries are real: the open loop's perception at every 4th step of the
first scenes of the built-in corpus (or ``--scenes``).

The network runs as a frozen TorchScript trace (``risk.learned.LearnedConfig.trace``); the same
checkpoint run eager (``trace=False``) is timed in the same process, interleaved, as the baseline
(``eager_median_ms``, ``speedup_vs_eager``).

A paper-sized network (``risk.predictor.PREDICTOR_PRESETS['paper']``) is timed the same way, with
its validation MSE: by default the shipped ``risk/checkpoints/paper-sized-<data kind>.pt``, trained
with the default recipe on the same data as the timed model (``riskmap train risk --model paper``);
``--paper-checkpoint`` names another. The 5 % comparison is made only where both checkpoints hold the
same data hash (``paper_sized.same_data``). The paper reports 6.67 ms per inference on an RTX 4090.

    riskmap bench risk-model [--json] [--model learned-augmented] [--repeats 3] [--paper-checkpoint PT]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np


def _queries(scene_paths: list[str] | None, num_scenes: int) -> tuple[list, list[float]]:  # type: ignore[type-arg]
    """Risk queries of the open loop's perception and the ray-casting time of each [ms]."""
    from scenarios.visibility import FovConfig, agent_boxes
    from scenarios.womd import read_scenarios
    from sim import corpora
    from sim.config import OpenLoopConfig
    from sim.planning.perception import EgoState, EgoTask, WorldState, perceive
    from sim.protocols.episode import setup_ego

    paths = scene_paths or [str(corpora.default_corpus(progress=False))]
    queries, ray_ms = [], []
    horizon_t_s = 0.1 * np.arange(1, 41)
    for scenario in read_scenarios(paths)[:num_scenes]:
        ego = setup_ego(scenario, OpenLoopConfig())
        tracks = scenario.tracks
        others = np.array([a for a in range(tracks.num_agents) if a != ego.ego_index], np.int64)
        task = EgoTask(scenario.scenario_id, ego.path, ego.desired_speed_mps, ego.path.length_m, scenario.road_map)
        size = tracks.box_size_m(0)[ego.ego_index]
        for step in range(0, 80, 4):
            s_m = float(np.clip(ego.path.project(tracks.xy_m[ego.ego_index, step][None])[0][0], 0, ego.path.length_m))
            xy, yaw = ego.path.pose_at(s_m)
            world = WorldState(step, float(scenario.timestamps_s[step]), tracks.ids[others],
                               agent_boxes(scenario, step)[others], tracks.vel_mps[others, step],
                               tracks.valid[others, step])
            state = EgoState(xy, float(yaw), s_m, float(tracks.speed_mps[ego.ego_index, step]), float(size[0]),
                             float(size[1]))
            start = time.perf_counter()
            planner_input, _ = perceive(world, state, task, FovConfig(), 40, 0.1)
            ray_ms.append(1e3 * (time.perf_counter() - start))
            queries.append(planner_input.risk_query(horizon_t_s))
    return queries, ray_ms


def _time_model(model, queries: list, repeats: int) -> dict[str, float]:  # type: ignore[no-untyped-def,type-arg]
    """Median [ms] of the full step and of the network alone over ``repeats`` rounds of every query."""
    import torch

    from risk.features import step_features

    full, network = [], []
    for query in queries[:3]:  # warm-up
        model.predict(query)
    for _ in range(repeats):
        for query in queries:
            start = time.perf_counter()
            model.predict(query)
            full.append(1e3 * (time.perf_counter() - start))
            sample = step_features(model._map_chunks(query.road_map), query.fov_distance_m, query.path_xy_m,
                                   query.path_s_m, query.s_now_m, query.speed_mps, query.ego_xy_m,
                                   query.ego_yaw_rad, model.features)
            tensors = [torch.from_numpy(a)[None] for a in (sample.fov, sample.polylines, sample.polyline_kind,
                                                           sample.polyline_mask, sample.anchors)]
            start = time.perf_counter()
            with torch.inference_mode():
                model._forward(tuple(tensors))
            network.append(1e3 * (time.perf_counter() - start))
    return {"median_ms": statistics.median(full), "p90_ms": float(np.percentile(full, 90)),
            "network_median_ms": statistics.median(network), "samples": len(full)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="riskmap bench risk-model", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--model", default="learned-augmented", help="learned-raw or learned-augmented")
    parser.add_argument("--scenes", nargs="+", help="WOMD shards for the queries (default: the built-in corpus)")
    parser.add_argument("--num-scenes", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--paper-checkpoint", help="a paper-sized checkpoint trained on the same data (val MSE)")
    args = parser.parse_args(argv)

    import torch

    from risk.learned import CHECKPOINT_DIR, LearnedRiskModel
    from risk.models import make_risk_model
    from risk.predictor import PREDICTOR_PRESETS, RiskPredictor

    torch.set_num_threads(1)
    model = make_risk_model(args.model)
    if not isinstance(model, LearnedRiskModel):
        raise ValueError(f"risk model {args.model!r} is not a learned model")
    queries, ray_ms = _queries(args.scenes, args.num_scenes)
    import dataclasses

    eager = LearnedRiskModel.from_predictor(model.model, model.meta,
                                            config=dataclasses.replace(model.config, trace=False))
    ours = _time_model(model, queries, args.repeats)
    eager_times = _time_model(eager, queries, args.repeats)
    paper_val, paper_hash, paper_path = None, None, args.paper_checkpoint
    shipped = CHECKPOINT_DIR / f"paper-sized-{model.meta.get('data_kind', '')}.pt"
    if paper_path is None and shipped.is_file():
        paper_path = str(shipped)
    if paper_path:
        paper_model = LearnedRiskModel(paper_path)
        paper_val, paper_hash = float(paper_model.meta["val_mse"]), paper_model.meta.get("data_hash")
    else:
        paper_model = LearnedRiskModel.from_predictor(RiskPredictor(PREDICTOR_PRESETS["paper"], model.features),
                                                      config=model.config)
    paper = _time_model(paper_model, queries, 1)
    val = float(model.meta["val_mse"])
    same_data = paper_val is not None and paper_hash == model.meta.get("data_hash")
    result = {
        "median_ms": ours["median_ms"], "threads": 1, "val_mse": val, "model": args.model,
        "p90_ms": ours["p90_ms"], "network_median_ms": ours["network_median_ms"],
        "traced": type(model._network).__name__ != type(model.model).__name__,
        "eager_median_ms": eager_times["median_ms"],
        "speedup_vs_eager": eager_times["median_ms"] / ours["median_ms"],
        "ray_casting_median_ms": statistics.median(ray_ms), "samples": ours["samples"],
        "target_ms": 6.67, "meets_latency_target": ours["median_ms"] <= 6.67,
        "model_config": model.model.config.to_dict(), "checkpoint": str(model.checkpoint),
        "paper_sized": {"median_ms": paper["median_ms"], "network_median_ms": paper["network_median_ms"],
                        "val_mse": paper_val, "checkpoint": paper_path, "data_hash": paper_hash,
                        "same_data": same_data, "model_config": paper_model.model.config.to_dict()},
        "val_mse_ratio_to_paper_sized": None if not same_data else val / paper_val,
        "val_mse_within_5pct_of_paper_sized": None if not same_data else val <= 1.05 * paper_val,
        "data_hash": model.meta.get("data_hash"),
        "torch": torch.__version__,
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"{args.model}: median {ours['median_ms']:.2f} ms (network {ours['network_median_ms']:.2f} ms, eager "
              f"{eager_times['median_ms']:.2f} ms), "
              f"1 thread, val MSE {val:.5f}; ray casting {result['ray_casting_median_ms']:.2f} ms")
        trained = "not trained" if paper_val is None else f"{paper_val:.5f}" + (
            f" (ratio {val / paper_val:.3f}, same data)" if same_data else " (other data: not compared)")
        print(f"paper-sized: median {paper['median_ms']:.2f} ms, val MSE {trained}")
    return 0
