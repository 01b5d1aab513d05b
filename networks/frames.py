"""WOMD <-> SUMO coordinate conventions, all in one place (pure numpy; no sumolib, no libsumo).

WOMD (and every ``scenarios`` type): positions are box centres in metres in the scenario frame,
yaw is radians counter-clockwise from +x.

SUMO: network coordinates are WOMD coordinates plus the network offset that netconvert wrote
into the ``<location netOffset="dx,dy">`` element of the ``.net.xml`` (``sumo = womd + offset``);
a vehicle's position is the centre of its FRONT BUMPER; angles are compass degrees, clockwise
from north (+y), in [0, 360).

Every conversion between the two lives here, so ``sim/`` and ``scenarios`` code never re-derives
one. Array arguments broadcast; shapes below use ``...`` for any leading batch shape.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np


def _vector2(value: object, where: str) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.shape != (2,) or not np.all(np.isfinite(array)):
        raise ValueError(f"{where}: expected 2 finite numbers, got {value!r}")
    array = array.copy()
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class NetFrame:
    """The translation between a scenario frame and its SUMO network frame.

    Attributes:
        offset_xy_m: (2,) float64 [m], added to WOMD coordinates to get SUMO coordinates
            (netconvert's ``netOffset``).
    """

    offset_xy_m: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "offset_xy_m", _vector2(self.offset_xy_m, "NetFrame.offset_xy_m"))

    @staticmethod
    def identity() -> NetFrame:
        return NetFrame(np.zeros(2))

    @staticmethod
    def from_net_file(net_path: str | os.PathLike[str]) -> NetFrame:
        """The frame of a ``.net.xml`` (reads its ``location`` element)."""
        return NetFrame(read_net_offset(net_path))

    def womd_to_sumo_xy(self, xy_m: np.ndarray) -> np.ndarray:
        """(..., 2) WOMD [m] -> (..., 2) SUMO network coordinates [m]."""
        return np.asarray(xy_m, dtype=np.float64) + self.offset_xy_m

    def sumo_to_womd_xy(self, xy_m: np.ndarray) -> np.ndarray:
        """(..., 2) SUMO network coordinates [m] -> (..., 2) WOMD [m]."""
        return np.asarray(xy_m, dtype=np.float64) - self.offset_xy_m

    def womd_box_to_sumo_pose(self, centre_xy_m: np.ndarray, yaw_rad: np.ndarray,
                              length_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """WOMD box (centre, CCW yaw, length) -> SUMO (front bumper xy (..., 2) [m], angle (...) [deg])."""
        front = centre_to_front_bumper(centre_xy_m, yaw_rad, length_m)
        return self.womd_to_sumo_xy(front), womd_yaw_to_sumo_angle_deg(yaw_rad)

    def sumo_pose_to_womd_box(self, front_xy_m: np.ndarray, angle_deg: np.ndarray,
                              length_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """SUMO (front bumper xy, compass angle, length) -> WOMD (box centre (..., 2) [m], yaw (...) [rad])."""
        yaw = sumo_angle_deg_to_womd_yaw(angle_deg)
        centre = front_bumper_to_centre(self.sumo_to_womd_xy(front_xy_m), yaw, length_m)
        return centre, yaw


def read_net_offset(net_path: str | os.PathLike[str]) -> np.ndarray:
    """(2,) float64 [m], the ``netOffset`` of a ``.net.xml`` (SUMO = WOMD + offset).

    Raises:
        ValueError: the file has no ``location`` element or an unreadable offset.
    """
    try:
        for _, element in ET.iterparse(os.fspath(net_path), events=("start",)):
            if element.tag == "location":
                text = element.get("netOffset", "0,0")
                try:
                    return _vector2([float(v) for v in text.split(",")], f"{net_path}: netOffset")
                except ValueError:
                    raise ValueError(f"{net_path}: unreadable netOffset {text!r}") from None
            if element.tag in ("edge", "junction"):
                break
    except ET.ParseError as error:
        raise ValueError(f"{net_path}: not readable XML: {error}") from None
    raise ValueError(f"{net_path}: no <location> element before the first edge")


def wrap_angle_rad(angle_rad: np.ndarray) -> np.ndarray:
    """(...) [rad] -> (...) [rad] in [-pi, pi)."""
    return (np.asarray(angle_rad, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def womd_yaw_to_sumo_angle_deg(yaw_rad: np.ndarray) -> np.ndarray:
    """(...) CCW radians from +x -> (...) clockwise compass degrees from north, in [0, 360)."""
    return (90.0 - np.degrees(np.asarray(yaw_rad, dtype=np.float64))) % 360.0


def sumo_angle_deg_to_womd_yaw(angle_deg: np.ndarray) -> np.ndarray:
    """(...) clockwise compass degrees from north -> (...) CCW radians from +x, in [-pi, pi)."""
    return wrap_angle_rad(np.radians(90.0 - np.asarray(angle_deg, dtype=np.float64)))


def heading_unit(yaw_rad: np.ndarray) -> np.ndarray:
    """(...) [rad] -> (..., 2) unit vectors."""
    yaw = np.asarray(yaw_rad, dtype=np.float64)
    return np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)


def centre_to_front_bumper(centre_xy_m: np.ndarray, yaw_rad: np.ndarray,
                           length_m: np.ndarray) -> np.ndarray:
    """(..., 2) box centre -> (..., 2) front bumper centre, half a length ahead along the yaw."""
    half = 0.5 * np.asarray(length_m, dtype=np.float64)[..., None]
    return np.asarray(centre_xy_m, dtype=np.float64) + half * heading_unit(yaw_rad)


def front_bumper_to_centre(front_xy_m: np.ndarray, yaw_rad: np.ndarray,
                           length_m: np.ndarray) -> np.ndarray:
    """(..., 2) front bumper centre -> (..., 2) box centre."""
    half = 0.5 * np.asarray(length_m, dtype=np.float64)[..., None]
    return np.asarray(front_xy_m, dtype=np.float64) - half * heading_unit(yaw_rad)


def sumo_velocity_to_womd(speed_mps: np.ndarray, angle_deg: np.ndarray) -> np.ndarray:
    """(...) speed along the SUMO heading -> (..., 2) [m/s] velocity vector in the WOMD frame.

    The velocity is a vector, so it needs no offset; only the angle convention changes.
    """
    return np.asarray(speed_mps, dtype=np.float64)[..., None] * heading_unit(
        sumo_angle_deg_to_womd_yaw(angle_deg))
