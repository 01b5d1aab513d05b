"""The ego's fixed reference path: a polyline with arc length, poses along it, projections onto it."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from scenarios.geometry import arc_length_m, polyline_segments, project_on_vertex_segments, thin_polyline


@dataclass(frozen=True, eq=False)
class ReferencePath:
    """A polyline the ego follows; the planner only chooses the speed along it.

    Attributes:
        xy_m: (M, 2) float64 [m], points at least ``min_spacing_m`` apart (M >= 2).
        s_m: (M,) float64 [m], arc length of each point, s_m[0] = 0.
    """

    xy_m: np.ndarray
    s_m: np.ndarray

    def __post_init__(self) -> None:
        xy = np.asarray(self.xy_m, np.float64)
        s = np.asarray(self.s_m, np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 2:
            raise ValueError(f"ReferencePath.xy_m: expected shape (M>=2, 2), got {xy.shape}")
        if s.shape != (xy.shape[0],) or np.any(np.diff(s) <= 0):
            raise ValueError("ReferencePath.s_m: must be (M,) and strictly increasing")
        object.__setattr__(self, "xy_m", xy)
        object.__setattr__(self, "s_m", s)

    @staticmethod
    def from_points(xy_m: np.ndarray, min_spacing_m: float = 0.5, extend_m: float = 0.0) -> ReferencePath:
        """A path through ``xy_m`` (N, 2), dropping points closer than ``min_spacing_m`` to the last kept.

        ``extend_m`` extends the path straight past its last point (so a planner can keep driving
        after the logged ego stopped).
        """
        points = np.asarray(xy_m, np.float64)
        if points.ndim != 2 or points.shape[1] != 2 or not np.all(np.isfinite(points)):
            raise ValueError(f"reference path points: expected finite (N, 2), got shape {points.shape}")
        xy = thin_polyline(points, min_spacing_m, extend_m)
        if xy.shape[0] < 2:
            raise ValueError(f"reference path: the points span less than {min_spacing_m} m")
        s = arc_length_m(xy)
        return ReferencePath(xy, s)

    @property
    def length_m(self) -> float:
        return float(self.s_m[-1])

    def pose_at(self, s_m: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Position (..., 2) [m] and heading (...) [rad, CCW from +x] at arc length ``s_m`` (clipped)."""
        s = np.clip(np.asarray(s_m, np.float64), 0.0, self.length_m)
        segment = np.clip(np.searchsorted(self.s_m, s, side="right") - 1, 0, len(self.s_m) - 2)
        start, end = self.xy_m[segment], self.xy_m[segment + 1]
        fraction = ((s - self.s_m[segment]) / (self.s_m[segment + 1] - self.s_m[segment]))[..., None]
        delta = end - start
        return start + fraction * delta, np.arctan2(delta[..., 1], delta[..., 0])

    @cached_property
    def segment_bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounding boxes of the path's segments: lower and upper corners, (M - 1, 2) float64 [m] each."""
        start, end = self.xy_m[:-1], self.xy_m[1:]
        return np.minimum(start, end), np.maximum(start, end)

    @cached_property
    def _segments(self) -> tuple[np.ndarray, ...]:
        return polyline_segments(self.xy_m)

    @cached_property
    def _vertex_tree(self) -> Any:
        from scipy.spatial import cKDTree

        return cKDTree(self.xy_m)

    def project(self, points_xy_m: np.ndarray, s_window_m: tuple[float, float] | None = None,
                neighbours: int = 12) -> tuple[np.ndarray, np.ndarray]:
        """Arc length (N,) [m] and signed lateral offset (N,) [m, left positive] of each point.

        Each point is projected onto the segments around its ``neighbours`` nearest path vertices
        (a KD-tree query), keeping the closest foot. ``s_window_m`` keeps only vertices in that
        arc-length window (so a path that loops back is not matched on its far part); a point none of
        whose nearest vertices lies in the window is far from it: s NaN, lateral inf.
        """
        points = np.asarray(points_xy_m, np.float64).reshape(-1, 2)
        if points.shape[0] == 0:
            return np.zeros(0), np.zeros(0)
        return project_on_vertex_segments(points, self.s_m, self._segments, self.nearest_vertices(points, neighbours),
                                          s_window_m)

    def nearest_vertices(self, points_xy_m: np.ndarray, neighbours: int = 12) -> np.ndarray:
        """(N, k) int64: the ``k = min(neighbours, P)`` path vertices nearest to each of ``points_xy_m`` (N, 2) [m],
        nearest first (a KD-tree query; what ``project`` projects onto)."""
        k = min(neighbours, len(self.s_m))
        _, vertex = self._vertex_tree.query(points_xy_m, k=k)  # (N, k)
        return vertex.reshape(points_xy_m.shape[0], k)

    @cached_property
    def vertex_x_order(self) -> np.ndarray:
        """(P,) int64: the vertices sorted by x (what ``scenarios.kernels.nearest_vertices`` sweeps)."""
        return np.argsort(self.xy_m[:, 0], kind="stable").astype(np.int64)

    @property
    def vertex_segments(self) -> tuple[np.ndarray, ...]:
        """``geometry.polyline_segments`` of the path (cached): what ``project`` reads."""
        return self._segments
