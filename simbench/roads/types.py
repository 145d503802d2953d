"""Ground-truth road map value objects: map elements, lanes and the lane graph, the road map."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from simbench.errors import ConfigError
from simbench.geometry import polyline_length, project_on_polyline


class MapClass(IntEnum):
    """MapTR element classes, in the fixed order used everywhere."""

    DIVIDER = 0
    PED_CROSSING = 1
    BOUNDARY = 2
    CENTERLINE = 3


CLASS_NAMES: tuple[str, ...] = ("divider", "ped_crossing", "boundary", "centerline")


@dataclass(frozen=True, eq=False)
class MapElement:
    """One ground-truth polyline.

    cls: its `MapClass`.
    points: (P, 2) float64, metres, world frame, P >= 2; a closed element repeats its first
        point at the end (the constructor appends it when missing).
    closed: whether the polyline is a ring (pedestrian crossings, closed boundaries).
    id: a stable identifier from the source (e.g. the SUMO lane id), for debugging and joins.
    """

    cls: MapClass
    points: np.ndarray
    closed: bool = False
    id: str = ""

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ConfigError(f"map element {self.id!r}: points must be (P>=2, 2), got {pts.shape}")
        if not np.isfinite(pts).all():
            raise ConfigError(f"map element {self.id!r}: points must be finite")
        if self.closed and not np.array_equal(pts[0], pts[-1]):
            pts = np.vstack([pts, pts[:1]])
        pts.setflags(write=False)
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "cls", MapClass(self.cls))

    @property
    def length(self) -> float:
        """Arclength, metres."""
        return polyline_length(self.points)


@dataclass(frozen=True, eq=False)
class Lane:
    """A drivable lane with lane coordinates, in the manner of highway-env's lanes.

    centerline: (P, 2) float64, metres, world frame, in the driving direction.
    width: metres.
    successors / predecessors: ids of connected lanes (the lane graph).
    internal: True for lanes inside junctions (SUMO internal lanes, nuScenes connectors).
    """

    id: str
    centerline: np.ndarray
    width: float
    successors: tuple[str, ...] = ()
    predecessors: tuple[str, ...] = ()
    internal: bool = False
    speed_limit: float = 13.89

    def __post_init__(self) -> None:
        pts = np.asarray(self.centerline, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ConfigError(f"lane {self.id!r}: centerline must be (P>=2, 2), got {pts.shape}")
        pts.setflags(write=False)
        object.__setattr__(self, "centerline", pts)
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        s.setflags(write=False)
        object.__setattr__(self, "_s", s)

    @property
    def length(self) -> float:
        return float(self._s[-1])  # type: ignore[attr-defined]

    def position(self, s: np.ndarray, r: np.ndarray | float = 0.0) -> np.ndarray:
        """World points (..., 2) at arclength `s` and signed lateral offset `r` (left > 0)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        knots = self._s  # type: ignore[attr-defined]
        i = np.clip(np.searchsorted(knots, s, side="right") - 1, 0, len(knots) - 2)
        seg = self.centerline[i + 1] - self.centerline[i]
        seg_len = np.maximum(knots[i + 1] - knots[i], 1e-12)
        t = ((s - knots[i]) / seg_len)[..., None]
        tangent = seg / seg_len[..., None]
        normal = np.stack([-tangent[..., 1], tangent[..., 0]], axis=-1)
        return self.centerline[i] + t * seg + np.asarray(r)[..., None] * normal

    def heading_at(self, s: np.ndarray) -> np.ndarray:
        """Heading (radians) of the lane at arclength `s`."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        knots = self._s  # type: ignore[attr-defined]
        i = np.clip(np.searchsorted(knots, s, side="right") - 1, 0, len(knots) - 2)
        seg = self.centerline[i + 1] - self.centerline[i]
        return np.arctan2(seg[..., 1], seg[..., 0])

    def local_coordinates(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lane coordinates (s, r) of world points `xy` (..., 2): projection on the nearest
        centerline segment; r > 0 left of the driving direction."""
        proj = project_on_polyline(self.centerline, xy, self._s)  # type: ignore[attr-defined]
        return proj.s, np.sign(proj.cross) * proj.distance


@dataclass(frozen=True, eq=False)
class LaneGraph:
    """Lanes by id; successors/predecessors are stored on each lane and validated here."""

    lanes: tuple[Lane, ...] = ()

    def __post_init__(self) -> None:
        index = {lane.id: lane for lane in self.lanes}
        if len(index) != len(self.lanes):
            raise ConfigError("lane graph: duplicate lane ids")
        for lane in self.lanes:
            for other in (*lane.successors, *lane.predecessors):
                if other not in index:
                    raise ConfigError(f"lane graph: lane {lane.id!r} links to unknown {other!r}")
        object.__setattr__(self, "_index", index)

    def __getitem__(self, lane_id: str) -> Lane:
        return self._index[lane_id]  # type: ignore[attr-defined]

    def __contains__(self, lane_id: object) -> bool:
        return lane_id in self._index  # type: ignore[attr-defined]

    def __len__(self) -> int:
        return len(self.lanes)

    def nearest_lane(self, xy: np.ndarray, heading: float | None = None) -> Lane:
        """The lane whose centerline is closest to `xy` (2,), preferring aligned headings."""
        best, best_cost = None, np.inf
        for lane in self.lanes:
            s, r = lane.local_coordinates(xy)
            cost = abs(float(r))
            if heading is not None:
                diff = np.angle(np.exp(1j * (heading - float(lane.heading_at(s)))))
                cost += 5.0 * abs(diff)
            if cost < best_cost:
                best, best_cost = lane, cost
        if best is None:
            raise ConfigError("lane graph is empty")
        return best


@dataclass(frozen=True, eq=False)
class RoadMap:
    """A ground-truth road map in the world frame.

    elements: the map elements of all classes.
    lane_graph: drivable lanes with connectivity.
    drivable_area: shapely (Multi)Polygon, metres, world frame: lanes ∪ junctions.
    source: the road source name; metadata: JSON-compatible provenance (seed, options).
    """

    elements: tuple[MapElement, ...]
    lane_graph: LaneGraph
    drivable_area: BaseGeometry
    source: str = ""
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "elements", tuple(self.elements))

    def by_class(self, cls: MapClass) -> list[MapElement]:
        return [e for e in self.elements if e.cls == cls]

    def stats(self) -> dict[str, dict[str, float | int]]:
        """Counts and total length per class: {name: {"count": int, "length_m": float}}."""
        out: dict[str, dict[str, float | int]] = {}
        for cls, name in zip(MapClass, CLASS_NAMES):
            els = self.by_class(cls)
            out[name] = {"count": len(els), "length_m": round(sum(e.length for e in els), 3)}
        return out

    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) of all elements, metres."""
        pts = np.concatenate([e.points for e in self.elements])
        return (*pts.min(0).tolist(), *pts.max(0).tolist())  # type: ignore[return-value]

    # --- persistence (npz arrays + JSON, no pickle) ---------------------------------------
    def to_arrays(self, prefix: str = "map/") -> dict[str, np.ndarray]:
        el = self.elements
        lanes = self.lane_graph.lanes
        meta = {
            "source": self.source,
            "metadata": self.metadata,
            "element_ids": [e.id for e in el],
            "lanes": [
                {
                    "id": ln.id,
                    "width": ln.width,
                    "successors": list(ln.successors),
                    "predecessors": list(ln.predecessors),
                    "internal": ln.internal,
                    "speed_limit": ln.speed_limit,
                }
                for ln in lanes
            ],
        }
        return {
            f"{prefix}meta": np.frombuffer(json.dumps(meta, sort_keys=True).encode(), np.uint8),
            f"{prefix}el_cls": np.array([int(e.cls) for e in el], np.int8),
            f"{prefix}el_closed": np.array([e.closed for e in el], bool),
            f"{prefix}el_offsets": np.cumsum([0] + [len(e.points) for e in el]).astype(np.int64),
            f"{prefix}el_points": _concat([e.points for e in el]),
            f"{prefix}lane_offsets": np.cumsum([0] + [len(ln.centerline) for ln in lanes]).astype(
                np.int64
            ),
            f"{prefix}lane_points": _concat([ln.centerline for ln in lanes]),
            f"{prefix}drivable_wkb": np.frombuffer(shapely.to_wkb(self.drivable_area), np.uint8),
        }

    @classmethod
    def from_arrays(cls, arrays: Any, prefix: str = "map/") -> RoadMap:
        meta = json.loads(bytes(arrays[f"{prefix}meta"]).decode())
        off = arrays[f"{prefix}el_offsets"]
        pts = arrays[f"{prefix}el_points"]
        elements = tuple(
            MapElement(MapClass(int(c)), pts[off[i] : off[i + 1]], bool(closed), eid)
            for i, (c, closed, eid) in enumerate(
                zip(arrays[f"{prefix}el_cls"], arrays[f"{prefix}el_closed"], meta["element_ids"])
            )
        )
        loff = arrays[f"{prefix}lane_offsets"]
        lpts = arrays[f"{prefix}lane_points"]
        lanes = tuple(
            Lane(
                d["id"],
                lpts[loff[i] : loff[i + 1]],
                d["width"],
                tuple(d["successors"]),
                tuple(d["predecessors"]),
                d["internal"],
                d["speed_limit"],
            )
            for i, d in enumerate(meta["lanes"])
        )
        area = shapely.from_wkb(bytes(arrays[f"{prefix}drivable_wkb"]))
        return cls(elements, LaneGraph(lanes), area, meta["source"], meta["metadata"])

    def save(self, path: str | Path) -> None:
        from simbench.io import atomic_savez

        atomic_savez(path, self.to_arrays())

    @classmethod
    def load(cls, path: str | Path) -> RoadMap:
        from simbench.io import load_npz

        return cls.from_arrays(load_npz(path))

    def replace(self, **changes: Any) -> RoadMap:
        return dataclasses.replace(self, **changes)


def _concat(arrays: list[np.ndarray]) -> np.ndarray:
    if not arrays:
        return np.zeros((0, 2), np.float64)
    return np.concatenate(arrays).astype(np.float64)
