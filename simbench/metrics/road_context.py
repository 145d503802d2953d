"""The ground-truth road as the closed-loop scores see it: the drivable area, prepared for
point queries, and a heading-aware nearest-lane index (`RoadContext.match` → `LaneMatch`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from scipy.spatial import cKDTree

from simbench.errors import ConfigError
from simbench.metrics.boxes import box_corners
from simbench.roads.types import RoadMap

OFFROAD_TOLERANCE_M = 0.3
_PIECE_M = 5.0  # centerlines are cut into pieces at most this long for the nearest-lane index


@dataclass(frozen=True)
class LaneMatch:
    """The ground-truth lane under a pose.

    lane: index into the road map's lanes; s: arclength along it (m); offset: signed lateral
    offset, left > 0 (m); distance: |offset| (m); heading: lane heading there (rad);
    speed_limit: m/s; remaining: metres to the lane's end; dead_end: the lane has no successor.
    """

    lane: int
    s: float
    offset: float
    distance: float
    heading: float
    speed_limit: float
    remaining: float
    dead_end: bool


class RoadContext:
    """Ground-truth road geometry for scoring: the drivable area (prepared for fast point
    queries) and a nearest-lane index over centerline pieces (a KD-tree of piece midpoints)."""

    def __init__(
        self,
        road_map: RoadMap,
        offroad_tolerance: float = OFFROAD_TOLERANCE_M,
        turnarounds: frozenset[tuple[str, str]] = frozenset(),
    ) -> None:
        """turnarounds: (lane id, successor id) links that are U-turns; a lane whose every
        successor is one is a dead end (the ego cannot make the turn)."""
        lanes = road_map.lane_graph.lanes
        if not lanes:
            raise ConfigError("the road map has no lanes; closed-loop scoring needs a lane graph")
        self.road_map = road_map
        self.lane_ids = [ln.id for ln in lanes]
        self.area = road_map.drivable_area
        self._area_tol = self.area.buffer(offroad_tolerance)
        shapely.prepare(self.area)
        shapely.prepare(self._area_tol)
        starts, ends, owner, s0 = [], [], [], []
        for i, lane in enumerate(lanes):
            pts = lane.centerline
            seg = np.diff(pts, axis=0)
            length = np.linalg.norm(seg, axis=1)
            knots = np.concatenate([[0.0], np.cumsum(length)])[:-1]
            pieces = np.maximum(1, np.ceil(length / _PIECE_M).astype(np.int64))
            j = np.repeat(np.arange(len(seg)), pieces)
            k = np.arange(len(j)) - np.repeat(np.cumsum(pieces) - pieces, pieces)
            f0 = (k / pieces[j])[:, None]
            f1 = ((k + 1) / pieces[j])[:, None]
            starts.append(pts[j] + f0 * seg[j])
            ends.append(pts[j] + f1 * seg[j])
            s0.append(knots[j] + f0[:, 0] * length[j])
            owner.append(np.full(len(j), i))
        self._a = np.concatenate(starts)
        self._b = np.concatenate(ends)
        self._owner = np.concatenate(owner)
        self._s0 = np.concatenate(s0)
        d = self._b - self._a
        self._len = np.linalg.norm(d, axis=1)
        self._heading = np.arctan2(d[:, 1], d[:, 0])
        self._tree = cKDTree(0.5 * (self._a + self._b))
        self._lane_len = np.array([ln.length for ln in lanes])
        self._limit = np.array([ln.speed_limit for ln in lanes])
        self._dead_end = np.array(
            [all((ln.id, s) in turnarounds for s in ln.successors) for ln in lanes]
        )

    def match(self, xy: np.ndarray, heading: float) -> LaneMatch:
        """The lane minimising distance + 2 m/rad · |heading error| among the pieces near `xy`
        (2,) (the 16 nearest pieces when none lies within 10 m)."""
        xy = np.asarray(xy, np.float64)
        cand = np.asarray(self._tree.query_ball_point(xy, 10.0), np.int64)
        if len(cand) == 0:
            _, cand = self._tree.query(xy, k=min(16, len(self._a)))
            cand = np.atleast_1d(cand)
        a, d, length = self._a[cand], self._b[cand] - self._a[cand], self._len[cand]
        rel = xy - a
        t = np.clip((rel * d).sum(1) / np.maximum(length**2, 1e-12), 0.0, 1.0)
        off = rel - t[:, None] * d
        dist = np.linalg.norm(off, axis=1)
        err = np.abs((heading - self._heading[cand] + np.pi) % (2 * np.pi) - np.pi)
        best = int(np.argmin(dist + 2.0 * err))
        i = int(cand[best])
        lane = int(self._owner[i])
        cross = d[best, 0] * rel[best, 1] - d[best, 1] * rel[best, 0]
        s = float(self._s0[i] + t[best] * length[best])
        return LaneMatch(
            lane=lane,
            s=s,
            offset=float(np.copysign(dist[best], cross)),
            distance=float(dist[best]),
            heading=float(self._heading[i]),
            speed_limit=float(self._limit[lane]),
            remaining=float(self._lane_len[lane] - s),
            dead_end=bool(self._dead_end[lane]),
        )

    def outside(self, boxes: np.ndarray) -> np.ndarray:
        """Whether each box (..., 5) has a corner outside the drivable area beyond the
        tolerance: (...) bool."""
        corners = box_corners(boxes)
        inside = shapely.contains_xy(self._area_tol, corners[..., 0], corners[..., 1])
        return ~inside.all(-1)

    def on_road(self, xy: np.ndarray) -> np.ndarray:
        """Whether points (..., 2) lie on the drivable area (no tolerance)."""
        xy = np.asarray(xy, np.float64)
        return shapely.contains_xy(self.area, xy[..., 0], xy[..., 1])


__all__ = ["OFFROAD_TOLERANCE_M", "LaneMatch", "RoadContext"]
