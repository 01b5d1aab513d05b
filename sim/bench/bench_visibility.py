"""Benchmark of ``scenarios.visibility.cast_rays`` against a naive per-ray Python loop.

Runs 360 rays against 50 random boxes (and a variant with 4 occluder polygons), takes the median
over many repeats of the vectorised cast and over fewer repeats of the baseline (each baseline call
takes tens of ms), checks both give the same distances, and prints one JSON object.

    riskmap bench visibility
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable

import numpy as np

from scenarios.visibility import FovConfig, cast_rays, pack_polygons, visibility_from_pose

NUM_BOXES = 50
REPEATS = 500
BASELINE_REPEATS = 30
SEED = 0


def random_boxes(rng: np.random.Generator, num_boxes: int) -> np.ndarray:
    """(N, 5) car-sized boxes in a 70 m x 70 m square around the origin: all within the 50 m range."""
    return np.column_stack([rng.uniform(-35.0, 35.0, (num_boxes, 2)), rng.uniform(-math.pi, math.pi, num_boxes),
                            rng.uniform(4.0, 5.0, num_boxes), rng.uniform(1.8, 2.2, num_boxes)])


def random_polygons(rng: np.random.Generator, num_polygons: int) -> list[np.ndarray]:
    """Convex hexagons of radius 3-8 m, 15-45 m from the origin."""
    polygons = []
    for _ in range(num_polygons):
        bearing, distance = rng.uniform(-math.pi, math.pi), rng.uniform(15.0, 45.0)
        centre = distance * np.array([math.cos(bearing), math.sin(bearing)])
        corners = np.linspace(0.0, 2.0 * math.pi, 6, endpoint=False) + rng.uniform(0.0, 1.0)
        polygons.append(centre + rng.uniform(3.0, 8.0) * np.column_stack([np.cos(corners), np.sin(corners)]))
    return polygons


def naive_cast_rays(origin: np.ndarray, heading: float, boxes: np.ndarray, polygons: list[np.ndarray],
                    config: FovConfig) -> np.ndarray:
    """(R,) first-hit distances [m]: a Python loop over rays, then over boxes and polygon edges."""
    distances = []
    for offset in config.ray_offsets_rad():
        dx, dy = math.cos(heading + offset), math.sin(heading + offset)
        best = math.inf
        for cx, cy, yaw, length, width in boxes.tolist():
            c, s = math.cos(yaw), math.sin(yaw)
            rx, ry = origin[0] - cx, origin[1] - cy
            ox, oy = rx * c + ry * s, -rx * s + ry * c  # origin in the box frame
            lx, ly = dx * c + dy * s, -dx * s + dy * c  # direction in the box frame
            t_near, t_far = -math.inf, math.inf
            for o, d, half in ((ox, lx, 0.5 * length), (oy, ly, 0.5 * width)):
                if d == 0.0:
                    if abs(o) > half:
                        t_near = math.inf
                    continue
                a, b = (-half - o) / d, (half - o) / d
                t_near, t_far = max(t_near, min(a, b)), min(t_far, max(a, b))
            if 0.0 <= t_near <= t_far:
                best = min(best, t_near)
        for polygon in polygons:
            points = polygon.tolist()
            for (px, py), (qx, qy) in zip(points, points[1:] + points[:1], strict=True):
                ex, ey = qx - px, qy - py
                denom = dx * ey - dy * ex
                if denom == 0.0:
                    continue
                wx, wy = px - origin[0], py - origin[1]
                t, u = (wx * ey - wy * ex) / denom, (wx * dy - wy * dx) / denom
                if t >= 0.0 and 0.0 <= u <= 1.0:
                    best = min(best, t)
        distances.append(min(best, config.range_m))
    return np.array(distances)


def median_ms(call: Callable[[], object], repeats: int) -> float:
    call()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return float(np.median(times) * 1e3)


def compare(origin: np.ndarray, heading: float, boxes: np.ndarray, polygons: list[np.ndarray],
            config: FovConfig) -> dict[str, float]:
    packed = pack_polygons(polygons)
    vectorised = cast_rays(origin, heading, boxes, packed, config).distance_m
    naive = naive_cast_rays(origin, heading, boxes, polygons, config)
    np.testing.assert_allclose(vectorised, naive, rtol=1e-9, atol=1e-9)
    fast = median_ms(lambda: cast_rays(origin, heading, boxes, packed, config), REPEATS)
    slow = median_ms(lambda: naive_cast_rays(origin, heading, boxes, polygons, config), BASELINE_REPEATS)
    return {"median_ms": round(fast, 4), "baseline_median_ms": round(slow, 3), "ratio": round(slow / fast, 1),
            "rays_hit": int(np.count_nonzero(vectorised < config.range_m))}


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog="riskmap bench visibility", description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="(the output is always one JSON object)")
    parser.parse_args(argv)
    rng = np.random.default_rng(SEED)
    config = FovConfig()
    origin, heading = np.zeros(2), 0.3
    boxes = random_boxes(rng, NUM_BOXES)
    polygons = random_polygons(rng, 4)
    boxes_only = compare(origin, heading, boxes, [], config)
    with_polygons = compare(origin, heading, boxes, polygons, config)
    valid = np.ones(NUM_BOXES, bool)
    full_visibility = median_ms(lambda: visibility_from_pose(origin, heading, boxes, valid, (), config), REPEATS)
    print(json.dumps({
        "rays": config.num_rays, "boxes": NUM_BOXES, "repeats": REPEATS, "baseline_repeats": BASELINE_REPEATS,
        "baseline": "Python loop over rays, then over boxes (scalar slab test) and polygon edges",
        **boxes_only,
        "with_4_hexagon_occluders": with_polygons,
        "visibility_from_pose_median_ms": round(full_visibility, 4),
    }, indent=2))
    return 0


if __name__ == "__main__":
    main()
