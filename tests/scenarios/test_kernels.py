"""The compiled kernels (scenarios.kernels) give the numpy reference's numbers bit for bit.

Each case runs the public function twice, with the kernels off (the numpy code) and on, and compares every
output array's bytes: rays against boxes and occluder edges (full circle and a sector), sight lines, and the
polyline projection, on a synthetic map's occluders and on hand-made edge cases.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest

from scenarios import geometry
from scenarios.synthetic import build_map
from scenarios.visibility import FovConfig, cast_rays, visibility_from_pose
from sim.planning.path import ReferencePath

pytest.importorskip("numba")


@pytest.fixture
def both_paths():
    """Call ``fn(*args, **kwargs)`` with the kernels off, then on: the two results (the setting restored)."""
    was = geometry.compiled_kernels() is not None

    def run(fn, *args, **kwargs):
        geometry.use_kernels(False)
        reference = fn(*args, **kwargs)
        assert geometry.use_kernels(True) is not None
        return reference, fn(*args, **kwargs)

    yield run
    geometry.use_kernels(was)


def assert_bitwise(reference, compiled) -> None:
    for name in vars(reference) if hasattr(reference, "__dict__") else range(len(reference)):
        a = getattr(reference, name) if isinstance(name, str) else reference[name]
        b = getattr(compiled, name) if isinstance(name, str) else compiled[name]
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape, name
            assert a.tobytes() == b.tobytes(), f"{name} differs: {a} vs {b}"
        else:
            assert a == b, name


def random_boxes(rng: np.random.Generator, n: int, spread_m: float) -> np.ndarray:
    return np.column_stack([rng.uniform(-spread_m, spread_m, (n, 2)), rng.uniform(-math.pi, math.pi, n),
                            rng.uniform(2.0, 6.0, n), rng.uniform(1.0, 3.0, n)])


@pytest.mark.parametrize("fov_rad", [2.0 * math.pi, math.radians(120.0)])
@pytest.mark.parametrize("family", ["t_junction", "narrow_road"])
def test_visibility_on_a_synthetic_map(both_paths, family: str, fov_rad: float) -> None:
    occluders = build_map(family, 0, 1).road_map.occluders
    assert occluders, "the scene needs occluders to test the edge crossings"
    corners = np.concatenate([o.polygon_m for o in occluders])
    centre = corners.mean(axis=0)
    rng = np.random.default_rng(0)
    config = FovConfig(num_rays=360, range_m=40.0, fov_rad=fov_rad)
    seen = occluded = edge_hits = box_hits = 0
    for trial in range(12):
        boxes = random_boxes(rng, 25, 45.0)
        boxes[:, :2] += centre
        valid = rng.random(25) < 0.9
        origin = centre + rng.uniform(-20.0, 20.0, 2)
        heading = float(rng.uniform(-math.pi, math.pi))
        ego = int(rng.integers(25)) if trial % 2 else None
        reference, compiled = both_paths(visibility_from_pose, origin, heading, boxes, valid, occluders,
                                         config, ego_index=ego)
        assert_bitwise(reference, compiled)
        seen, occluded = seen + reference.visible.sum(), occluded + reference.occluded.sum()
        edge_hits, box_hits = edge_hits + (reference.ray_hit >= 25).sum(), box_hits + (
            (reference.ray_hit >= 0) & (reference.ray_hit < 25)).sum()
    assert min(seen, occluded, edge_hits, box_hits) > 0, "every kind of answer is compared"


def test_edge_cases(both_paths) -> None:
    # Rays exactly along an occluder edge and a box face: ray 0 of 4 points along +x (cos 1, sin 0).
    config = FovConfig(num_rays=4, range_m=30.0)
    heading = 0.75 * math.pi  # angles heading - pi + pi/4 (2 i + 1): ray 0 at exactly 0 rad
    along_edge = np.array([[2.0, 0.0], [2.0, -2.0], [6.0, -2.0], [6.0, 0.0]])  # CCW, closing edge on y = 0
    box_on_ray = np.array([[10.0, 1.0, 0.0, 4.0, 2.0]])  # lower face on y = 0
    from scenarios.model import Occluder
    occluder = (Occluder(id=1, polygon_m=along_edge, height_m=3.0),)
    cases = [
        (np.zeros((0, 5)), ()),  # nothing at all
        (box_on_ray, ()),  # boxes only
        (np.zeros((0, 5)), occluder),  # occluders only
        (box_on_ray, occluder),
        (np.array([[0.0, 0.0, 0.3, 4.0, 2.0], [5.0, 0.5, 0.0, 2.0, 2.0]]), occluder),  # the origin in a box
        (np.array([[100.0, 0.0, 0.0, 4.0, 2.0], [31.0, 0.0, 0.0, 2.0, 1.0]]), ()),  # beyond and at range
    ]
    for boxes, occ in cases:
        valid = np.ones(boxes.shape[0], bool)
        for fov in (config, FovConfig(num_rays=4, range_m=30.0, fov_rad=math.pi)):
            reference, compiled = both_paths(visibility_from_pose, np.zeros(2), heading, boxes, valid, occ, fov)
            assert_bitwise(reference, compiled)
            reference, compiled = both_paths(cast_rays, np.zeros(2), heading, boxes, [along_edge], fov)
            assert_bitwise(reference, compiled)
    # The along-the-edge ray really is a tie-breaking case: ray 0 grazes the box face and the edge.
    rays = cast_rays(np.zeros(2), heading, box_on_ray, [along_edge], config)
    assert rays.angles_rad[0] == 0.0 and np.sin(rays.angles_rad[0]) == 0.0


def test_projection(both_paths) -> None:
    rng = np.random.default_rng(1)
    s = np.linspace(0.0, 1.5 * math.pi, 60)
    loop = ReferencePath.from_points(np.column_stack([20.0 * np.cos(s), 20.0 * np.sin(s)]))  # bends back
    straight = ReferencePath.from_points(np.column_stack([np.linspace(0.0, 50.0, 30), np.zeros(30)]))
    for path in (loop, straight):
        points = np.concatenate([rng.uniform(-30.0, 30.0, (200, 2)),
                                 path.xy_m + rng.normal(0.0, 0.5, path.xy_m.shape),
                                 path.xy_m[:5],  # on vertices: ties between the two segments at a vertex
                                 [[1e4, 1e4], [-1e4, 3.0]]])  # far beyond the path
        for window in (None, (0.0, path.length_m), (5.0, 12.0), (-50.0, -10.0)):  # the last holds no vertex
            reference, compiled = both_paths(path.project, points, window)
            assert_bitwise(reference, compiled)
        assert np.isnan(path.project(points, (-50.0, -10.0))[0]).all()


def test_reference_path_is_forced_by_the_environment() -> None:
    code = "from scenarios import geometry; print(geometry.compiled_kernels() is None)"
    env = {**os.environ, geometry.KERNELS_ENV: "numpy"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"


def test_path_occupancy(both_paths) -> None:
    from sim.planning.methods.base import PredictedAgents, path_occupancy_s

    rng = np.random.default_rng(2)
    s = np.linspace(0.0, 0.8 * math.pi, 80)
    path = ReferencePath.from_points(np.column_stack([40.0 * np.sin(s), 40.0 * (1.0 - np.cos(s))]))
    o = 30
    on_path = path.xy_m[rng.integers(0, path.xy_m.shape[0], o)] + rng.normal(0.0, 1.5, (o, 2))
    xy = np.where(rng.random((o, 1)) < 0.7, on_path, rng.uniform(-60.0, 60.0, (o, 2)))
    vel = rng.normal(0.0, 5.0, (o, 2)) * (rng.random((o, 1)) < 0.7)  # some stationary
    yaw = rng.uniform(-math.pi, math.pi, o)
    agents = PredictedAgents.constant_velocity(np.arange(o), xy, yaw, vel, rng.uniform(3.0, 6.0, o),
                                               rng.uniform(1.5, 2.5, o), 40, 0.1)
    occupied = 0
    for s_now in (0.0, 10.0, 35.0, path.length_m - 1.0, path.length_m + 100.0):  # the last: no vertex in the window
        reference, compiled = both_paths(path_occupancy_s, path, agents, s_now, 4.5, 1.8)
        assert_bitwise([reference], [compiled])
        occupied += np.isfinite(reference).sum()
    assert occupied > 0
    empty = PredictedAgents.empty(40)
    assert_bitwise(*[[x] for x in both_paths(path_occupancy_s, path, empty, 0.0, 4.5, 1.8)])


def test_nearest_vertices_are_the_kd_tree_s_or_say_there_is_a_tie() -> None:
    from scipy.spatial import cKDTree

    from scenarios import kernels

    rng = np.random.default_rng(3)
    s = np.linspace(0.0, 2.0 * math.pi, 90)
    curve = np.column_stack([30.0 * np.cos(s) + s, 20.0 * np.sin(2.0 * s)])  # loops: far parts of the path come near
    grid = np.column_stack([np.arange(40.0), np.zeros(40)])  # integer vertices: half-integer points tie
    for vertices in (curve, grid, curve[:5]):
        order = np.argsort(vertices[:, 0], kind="stable").astype(np.int64)
        k = min(12, vertices.shape[0])
        tree = cKDTree(vertices)
        points = rng.uniform(vertices.min(axis=0) - 5.0, vertices.max(axis=0) + 5.0, (300, 2))
        for batch in (points, np.column_stack([np.arange(0.5, 30.0), np.full(30, 2.0)])):
            found, unique = kernels.nearest_vertices(batch, vertices, order, k)
            distance, expected = tree.query(batch, k=min(k + 1, vertices.shape[0]))
            distance = distance.reshape(batch.shape[0], -1)
            assert unique or (np.diff(distance, axis=1) == 0).any()  # it gives up only where there is a tie
            if unique:
                np.testing.assert_array_equal(found, expected.reshape(batch.shape[0], -1)[:, :k])
    assert not kernels.nearest_vertices(np.array([[0.5, 2.0]]), grid, np.arange(40), 12)[1]  # a tie is seen


def test_path_occupancy_where_vertices_tie(both_paths) -> None:
    from sim.planning.methods.base import PredictedAgents, path_occupancy_s

    path = ReferencePath.from_points(np.column_stack([np.arange(0.0, 60.0), np.zeros(60)]))  # 1 m apart
    xy = np.array([[10.5, 0.0], [20.0, 1.5], [30.5, -0.5]])  # centres between two vertices: tied distances
    agents = PredictedAgents.constant_velocity(np.arange(3), xy, np.zeros(3), np.array([[1.0, 0.0], [0.0, 0.0],
                                                                                        [-1.0, 0.0]]),
                                               np.full(3, 4.0), np.full(3, 2.0), 20, 0.1)
    reference, compiled = both_paths(path_occupancy_s, path, agents, 2.0, 4.5, 1.8)
    assert_bitwise([reference], [compiled])
    assert np.isfinite(reference).any()
