"""Map patches: ground-truth elements in the ego frame, clipped to the BEV range, resampled."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString, MultiLineString, Polygon, box
from shapely.strtree import STRtree

from simbench.config import check_range
from simbench.errors import ConfigError
from simbench.geometry import resample_polyline, world_to_ego
from simbench.roads.types import MapClass, RoadMap


@dataclass(frozen=True)
class BevRange:
    """The bird's-eye-view patch in the ego frame, metres (x forward, y left)."""

    x_min: float = -30.0
    x_max: float = 30.0
    y_min: float = -15.0
    y_max: float = 15.0

    def __post_init__(self) -> None:
        if not (self.x_max > self.x_min and self.y_max > self.y_min):
            raise ConfigError(f"bev range must have x_max > x_min and y_max > y_min, got {self}")
        for name in ("x_min", "x_max", "y_min", "y_max"):
            check_range(f"bev.{name}", getattr(self, name), -500.0, 500.0)

    @property
    def size(self) -> tuple[float, float]:
        """(length along x, width along y), metres."""
        return self.x_max - self.x_min, self.y_max - self.y_min

    def polygon(self) -> Polygon:
        return box(self.x_min, self.y_min, self.x_max, self.y_max)

    @property
    def radius(self) -> float:
        """Distance from the ego to the farthest patch corner, metres."""
        return float(np.hypot(max(-self.x_min, self.x_max), max(-self.y_min, self.y_max)))


@dataclass(frozen=True, eq=False)
class MapPatch:
    """Ground-truth elements of one ego pose.

    classes: (K,) int64, `MapClass` values.
    points: (K, N, 2) float64, metres, ego frame, each resampled to N points equally spaced in
        arclength; closed elements repeat their first point at index N-1.
    closed: (K,) bool.
    source_index: (K,) int64, index of the `RoadMap` element each piece was clipped from.
    ego_pose: (3,) float64, (x, y, yaw) of the ego in the world frame (metres, radians).
    """

    classes: np.ndarray
    points: np.ndarray
    closed: np.ndarray
    source_index: np.ndarray
    ego_pose: np.ndarray
    bev: BevRange

    def __len__(self) -> int:
        return len(self.classes)

    @property
    def num_points(self) -> int:
        return self.points.shape[1]

    def orderings(self, k: int) -> np.ndarray:
        """All equivalent orderings of element `k`: (M, N, 2).

        Open lines: forward and reverse (M = 2). Closed lines: every cyclic shift of the N-1
        distinct points in both directions (M = 2(N-1)), each re-closed at the end.
        """
        return equivalent_orderings(self.points[k], bool(self.closed[k]))


def equivalent_orderings(points: np.ndarray, closed: bool) -> np.ndarray:
    """Orderings of one polyline `points` (N, 2) that describe the same geometry: (M, N, 2)."""
    if not closed:
        return np.stack([points, points[::-1]])
    ring = points[:-1]
    m = len(ring)
    idx = (np.arange(m)[:, None] + np.arange(m)[None, :]) % m  # (m shifts, m points)
    fwd = ring[idx]
    rev = ring[::-1][idx]
    both = np.concatenate([fwd, rev])
    return np.concatenate([both, both[:, :1]], axis=1)


class PatchExtractor:
    """Cuts map patches out of a `RoadMap` around ego poses.

    Build once per map (it indexes the elements in an STRtree); `extract` is then
    O(elements near the ego).
    """

    def __init__(self, road_map: RoadMap, bev: BevRange | None = None, num_points: int = 20):
        if num_points < 2:
            raise ConfigError(f"num_points must be >= 2, got {num_points}")
        self.road_map = road_map
        self.bev = bev or BevRange()
        self.num_points = num_points
        self._geoms = [
            Polygon(e.points) if e.closed and len(e.points) >= 4 else LineString(e.points)
            for e in road_map.elements
        ]
        self._tree = STRtree(self._geoms)
        self._classes = np.array([int(e.cls) for e in road_map.elements], np.int64)
        self._closed = np.array([e.closed for e in road_map.elements], bool)

    def extract(self, ego_pose: np.ndarray) -> MapPatch:
        """The patch at `ego_pose` = (x, y, yaw), world frame."""
        pose = np.asarray(ego_pose, dtype=np.float64)
        n = self.num_points
        # World-frame query box: the rotated patch's circumscribing circle is cheap and safe.
        r = self.bev.radius
        cand = self._tree.query(box(pose[0] - r, pose[1] - r, pose[0] + r, pose[1] + r))
        cand = np.sort(cand)
        patch_poly = self.bev.polygon()
        classes, points, closed, src = [], [], [], []
        if len(cand):
            local = []
            for i in cand:
                g = self._geoms[i]
                coords = np.asarray(
                    g.exterior.coords if isinstance(g, Polygon) else g.coords, np.float64
                )
                local.append(world_to_ego(coords, pose))
            geoms = [
                Polygon(c)
                if self._closed[i] and isinstance(self._geoms[i], Polygon)
                else LineString(c)
                for i, c in zip(cand, local)
            ]
            clipped = shapely.intersection(np.array(geoms, dtype=object), patch_poly)
            for i, g in zip(cand, clipped):
                for piece, is_closed in _pieces(g):
                    pts = resample_polyline(piece, n)
                    classes.append(self._classes[i])
                    points.append(pts)
                    closed.append(is_closed)
                    src.append(i)
        return MapPatch(
            classes=np.array(classes, np.int64),
            points=np.array(points, np.float64).reshape(-1, n, 2),
            closed=np.array(closed, bool),
            source_index=np.array(src, np.int64),
            ego_pose=pose,
            bev=self.bev,
        )


def _pieces(geom) -> list[tuple[np.ndarray, bool]]:
    """Polylines of a clipped geometry: lines stay open, polygons give closed exteriors."""
    if geom.is_empty:
        return []
    if isinstance(geom, LineString):
        c = np.asarray(geom.coords)
        return [(c, False)] if len(c) >= 2 and geom.length > 1e-6 else []
    if isinstance(geom, Polygon):
        c = np.asarray(geom.exterior.coords)
        return [(c, True)] if geom.area > 1e-6 else []
    if isinstance(geom, (MultiLineString,)) or hasattr(geom, "geoms"):
        out: list[tuple[np.ndarray, bool]] = []
        for g in geom.geoms:
            out.extend(_pieces(g))
        return out
    return []


__all__ = ["BevRange", "MapClass", "MapPatch", "PatchExtractor", "equivalent_orderings"]
