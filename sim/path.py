"""The ego's fixed reference path: a polyline with arc length, poses along it, projections onto it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
    def from_points(xy_m: np.ndarray, min_spacing_m: float = 0.2, extend_m: float = 0.0) -> ReferencePath:
        """A path through ``xy_m`` (N, 2), dropping points closer than ``min_spacing_m`` to the last kept.

        ``extend_m`` extends the path straight past its last point (so a planner can keep driving
        after the logged ego stopped).
        """
        points = np.asarray(xy_m, np.float64)
        if points.ndim != 2 or points.shape[1] != 2 or not np.all(np.isfinite(points)):
            raise ValueError(f"reference path points: expected finite (N, 2), got shape {points.shape}")
        kept = [points[0]]
        for p in points[1:]:
            if np.hypot(*(p - kept[-1])) >= min_spacing_m:
                kept.append(p)
        if len(kept) < 2:
            raise ValueError(f"reference path: the points span less than {min_spacing_m} m")
        xy = np.array(kept)
        if extend_m > 0:
            direction = xy[-1] - xy[-2]
            xy = np.vstack([xy, xy[-1] + direction / np.linalg.norm(direction) * extend_m])
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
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

    def project(self, points_xy_m: np.ndarray, s_window_m: tuple[float, float] | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
        """Arc length (N,) [m] and signed lateral offset (N,) [m, left positive] of each point.

        ``s_window_m`` restricts the search to segments overlapping that arc-length window (faster,
        and avoids matching a far part of a path that loops back).
        """
        points = np.asarray(points_xy_m, np.float64).reshape(-1, 2)
        first, last = 0, len(self.s_m) - 1
        if s_window_m is not None:
            first = max(int(np.searchsorted(self.s_m, s_window_m[0], side="right")) - 1, 0)
            last = min(int(np.searchsorted(self.s_m, s_window_m[1], side="left")) + 1, len(self.s_m) - 1)
            last = max(last, first + 1)
        start = self.xy_m[first:last]  # (G, 2)
        delta = self.xy_m[first + 1:last + 1] - start  # (G, 2)
        length2 = np.einsum("gd,gd->g", delta, delta)  # (G,)
        rel = points[:, None, :] - start[None, :, :]  # (N, G, 2)
        t = np.clip(np.einsum("ngd,gd->ng", rel, delta) / length2, 0.0, 1.0)  # (N, G)
        foot = start[None] + t[..., None] * delta[None]  # (N, G, 2)
        distance2 = np.sum((points[:, None, :] - foot) ** 2, axis=-1)  # (N, G)
        best = np.argmin(distance2, axis=1)  # (N,)
        rows = np.arange(points.shape[0])
        seg = best + first
        s = self.s_m[seg] + t[rows, best] * np.sqrt(length2[best])
        d = delta[best]
        cross = d[:, 0] * rel[rows, best, 1] - d[:, 1] * rel[rows, best, 0]
        lateral = np.sign(cross) * np.sqrt(distance2[rows, best])
        return s, lateral
