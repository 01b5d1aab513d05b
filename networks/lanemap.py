"""WOMD lane id <-> SUMO lane (edge id, lane index, offset along the SUMO lane), both ways."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class LaneRef:
    """Where a WOMD lane lies in SUMO.

    Attributes:
        edge_id: SUMO edge id (internal edges start with ':').
        lane_index: index within the edge (0 = rightmost).
        offset_m: [m] SUMO lane position where the WOMD lane starts.
    """

    edge_id: str
    lane_index: int
    offset_m: float

    @property
    def lane_id(self) -> str:
        return f"{self.edge_id}_{self.lane_index}"


@dataclass(frozen=True, eq=False)
class LaneMap:
    """Both directions of the WOMD <-> SUMO lane correspondence.

    Attributes:
        womd_to_sumo: WOMD lane id -> its SUMO lanes, primary first (an ordinary lane has one; a
            connector has one internal lane per connection through it, more where SUMO splits one).
    """

    womd_to_sumo: Mapping[int, tuple[LaneRef, ...]]

    def __post_init__(self) -> None:
        for womd_id, refs in self.womd_to_sumo.items():
            if not refs:
                raise ValueError(f"lane map: WOMD lane {womd_id} has no SUMO lane")
        reverse: dict[str, list[tuple[int, float]]] = {}
        for womd_id, refs in self.womd_to_sumo.items():
            for ref in refs:
                reverse.setdefault(ref.lane_id, []).append((womd_id, ref.offset_m))
        object.__setattr__(self, "_reverse", {k: tuple(sorted(v, key=lambda p: p[1])) for k, v in reverse.items()})

    def __contains__(self, womd_id: object) -> bool:
        return womd_id in self.womd_to_sumo

    def __len__(self) -> int:
        return len(self.womd_to_sumo)

    def to_sumo(self, womd_id: int) -> LaneRef:
        """The primary SUMO lane of a WOMD lane (KeyError naming the lane when it was not converted)."""
        try:
            return self.womd_to_sumo[int(womd_id)][0]
        except KeyError:
            raise KeyError(f"WOMD lane {womd_id} is not in the SUMO network (see report.lanes_dropped)") from None

    def refs(self, womd_id: int) -> tuple[LaneRef, ...]:
        return self.womd_to_sumo.get(int(womd_id), ())

    def to_womd(self, sumo_lane_id: str) -> tuple[tuple[int, float], ...]:
        """(WOMD lane id, offset [m] along the SUMO lane where it starts) for a SUMO lane id."""
        return self._reverse.get(sumo_lane_id, ())  # type: ignore[attr-defined]

    def to_dict(self) -> dict[str, list[dict[str, object]]]:
        return {str(k): [{"edge": r.edge_id, "index": r.lane_index, "offset_m": r.offset_m} for r in refs]
                for k, refs in sorted(self.womd_to_sumo.items())}

    @staticmethod
    def from_dict(data: Mapping[str, list[Mapping[str, object]]]) -> LaneMap:
        try:
            return LaneMap({int(k): tuple(LaneRef(str(r["edge"]), int(r["index"]), float(r["offset_m"]))
                                          for r in refs) for k, refs in data.items()})
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"lane map: malformed entry: {error}") from None

    def write(self, path: str | os.PathLike[str]) -> None:
        from scenarios.provenance import write_text_atomic

        write_text_atomic(Path(path), json.dumps(self.to_dict(), indent=1))

    @staticmethod
    def read(path: str | os.PathLike[str]) -> LaneMap:
        return LaneMap.from_dict(json.loads(Path(path).read_text()))
