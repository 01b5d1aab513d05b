"""Seeded traffic demand of a recorded scene: vehicle types and Poisson departures on SUMO routes.

Every draw comes from the scene's traffic generator (``numpy.random.Generator``), so a traffic seed
gives the same vehicles, the same departures and the same SUMO seed on any machine.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np


def _check_range(name: str, value: tuple[float, float], lo: float, hi: float = math.inf) -> None:
    if (len(value) != 2 or not all(math.isfinite(v) for v in value) or not lo <= value[0] <= value[1] <= hi):
        raise ValueError(f"{name} must be a (low, high) pair with {lo} <= low <= high <= {hi}, got {value}")


@dataclass(frozen=True)
class DemandConfig:
    """Seeded traffic demand of one scene (ranges are sampled per scene from its traffic seed).

    Attributes:
        flow_vph_per_lane: [veh/h] per lane of a source edge, (low, high), sampled per source edge.
        turn_weights: relative weights of (left, straight, right) movements at each junction passed;
            a route's weight is the product over its turns, normalised per source edge.
        num_vehicle_types: vehicle types per scene (sizes and drivers sampled per type).
        sigma: Krauss driver imperfection, (low, high) per type.
        speed_factor: mean factor on the speed limit, (low, high) per type.
        speed_dev: spread (standard deviation) of the per-vehicle speed factor.
        impatience: (low, high) per type, willingness to force right of way after waiting.
        tau_s: [s] desired headway, (low, high) per type.
        length_m, width_m, height_m: [m] body size ranges per type.
        max_depart_delay_s: [s] a vehicle SUMO could not insert for this long is dropped.
    """

    flow_vph_per_lane: tuple[float, float] = (500.0, 1000.0)
    turn_weights: tuple[float, float, float] = (0.4, 0.35, 0.25)
    num_vehicle_types: int = 4
    sigma: tuple[float, float] = (0.2, 0.8)
    speed_factor: tuple[float, float] = (0.9, 1.1)
    speed_dev: float = 0.1
    impatience: tuple[float, float] = (0.0, 0.5)
    tau_s: tuple[float, float] = (0.8, 1.4)
    length_m: tuple[float, float] = (4.2, 5.4)
    width_m: tuple[float, float] = (1.75, 2.0)
    height_m: tuple[float, float] = (1.4, 2.0)
    max_depart_delay_s: float = 20.0

    def __post_init__(self) -> None:
        _check_range("DemandConfig.flow_vph_per_lane", self.flow_vph_per_lane, 0.0, 3600.0)
        if (len(self.turn_weights) != 3 or not all(math.isfinite(w) and w >= 0 for w in self.turn_weights)
                or sum(self.turn_weights) <= 0):
            raise ValueError(f"DemandConfig.turn_weights must be 3 weights >= 0 with a positive sum, "
                             f"got {self.turn_weights}")
        if isinstance(self.num_vehicle_types, bool) or not 1 <= self.num_vehicle_types <= 64:
            raise ValueError(f"DemandConfig.num_vehicle_types must be in 1..64, got {self.num_vehicle_types}")
        _check_range("DemandConfig.sigma", self.sigma, 0.0, 1.0)
        _check_range("DemandConfig.impatience", self.impatience, 0.0, 1.0)
        for name in ("speed_factor", "tau_s", "length_m", "width_m", "height_m"):
            _check_range(f"DemandConfig.{name}", getattr(self, name), 1e-3)
        if not math.isfinite(self.speed_dev) or self.speed_dev < 0:
            raise ValueError(f"DemandConfig.speed_dev must be >= 0, got {self.speed_dev}")
        if not math.isfinite(self.max_depart_delay_s) or self.max_depart_delay_s <= 0:
            raise ValueError(f"DemandConfig.max_depart_delay_s must be > 0, got {self.max_depart_delay_s}")


def vehicle_types(demand: DemandConfig, rng: np.random.Generator) -> list[Any]:
    from sim.sumo import VehicleTypeSpec

    def pick(bounds: tuple[float, float], digits: int = 3) -> float:
        return round(float(rng.uniform(*bounds)), digits)

    return [VehicleTypeSpec(type_id=f"car{k}", length_m=pick(demand.length_m), width_m=pick(demand.width_m),
                            height_m=pick(demand.height_m), sigma=pick(demand.sigma),
                            speed_factor=pick(demand.speed_factor), speed_dev=demand.speed_dev,
                            impatience=pick(demand.impatience), tau_s=pick(demand.tau_s))
            for k in range(demand.num_vehicle_types)]


def schedule_departures(routes: tuple[Any, ...], lane_counts: dict[str, int], demand: DemandConfig, horizon_s: float,
              rng: np.random.Generator) -> tuple[list[tuple[float, int, int]], dict[str, float]]:
    """Poisson arrivals per source edge over [0, horizon_s): (depart [s], route index, type index) sorted.

    Returns the departures and the sampled flow [veh/h] per source edge.
    """
    weights_by_turn = dict(zip(("left", "straight", "right"), demand.turn_weights, strict=True))
    sources = list(dict.fromkeys(route.edges[0] for route in routes))
    departures: list[tuple[float, int, int]] = []
    flows: dict[str, float] = {}
    for source in sources:
        members = [k for k, route in enumerate(routes) if route.edges[0] == source]
        weights = np.array([math.prod(weights_by_turn[t] for t in routes[k].turns) for k in members])
        flow_vph = round(float(rng.uniform(*demand.flow_vph_per_lane)) * lane_counts[source], 1)
        flows[source] = flow_vph
        if weights.sum() <= 0 or flow_vph <= 0:
            continue
        weights = weights / weights.sum()
        t = 0.0
        rate = flow_vph / 3600.0  # [veh/s]
        while True:
            t += float(rng.exponential(1.0 / rate))
            if t >= horizon_s:
                break
            route = members[int(rng.choice(len(members), p=weights))]
            departures.append((round(t, 1), route, int(rng.integers(demand.num_vehicle_types))))
    departures.sort(key=lambda d: (d[0], d[1]))
    return departures, flows
