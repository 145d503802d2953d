"""Map patches: ground-truth elements in the ego frame, clipped to the BEV range, resampled."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LinearRing, LineString, Polygon, box
from shapely.strtree import STRtree

from simbench.config import check_range
from simbench.errors import ConfigError
from simbench.geometry import rotation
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
    O(elements near the ego), vectorised over them.

    Closed pedestrian crossings are areas: clipped as polygons, each piece closed along the
    patch edge. Other closed elements (boundary rings) are contours: clipped as lines, as in
    MapTR, and stay closed only when the whole ring lies inside the patch.
    """

    def __init__(self, road_map: RoadMap, bev: BevRange | None = None, num_points: int = 20):
        if num_points < 2:
            raise ConfigError(f"num_points must be >= 2, got {num_points}")
        self.road_map = road_map
        self.bev = bev or BevRange()
        self.num_points = num_points
        els = road_map.elements
        self._area = np.array(
            [e.closed and e.cls == MapClass.PED_CROSSING and len(e.points) >= 4 for e in els],
            bool,
        )
        self._ring = np.array([e.closed and len(e.points) >= 4 for e in els], bool) & ~self._area
        self._geoms = np.array(
            [
                Polygon(e.points)
                if area
                else LinearRing(e.points)
                if ring
                else LineString(e.points)
                for e, area, ring in zip(els, self._area, self._ring)
            ],
            dtype=object,
        )
        self._tree = STRtree(self._geoms)
        self._classes = np.array([int(e.cls) for e in els], np.int64)

    def extract(self, ego_pose: np.ndarray) -> MapPatch:
        """The patch at `ego_pose` = (x, y, yaw), world frame."""
        pose = np.asarray(ego_pose, dtype=np.float64)
        n = self.num_points
        # World-frame query box: the rotated patch's circumscribing circle is cheap and safe.
        r = self.bev.radius
        cand = np.sort(self._tree.query(box(pose[0] - r, pose[1] - r, pose[0] + r, pose[1] + r)))
        rot = rotation(float(pose[2]))
        local = shapely.transform(self._geoms[cand], lambda c: (c - pose[:2]) @ rot)
        b = self.bev
        # Rectangle clipping is exact for lines and for the convex crossing polygons, and an
        # order of magnitude faster than a general overlay.
        clipped = shapely.clip_by_rect(local, b.x_min, b.y_min, b.x_max, b.y_max)
        ring = self._ring[cand]
        if ring.any():
            # A ring clipped across its start point comes back as two lines: join them.
            clipped[ring] = shapely.line_merge(clipped[ring], directed=True)
        parts, owner = _flat_parts(clipped)
        src = cand[owner]
        kind = shapely.get_type_id(parts)
        is_poly = kind == shapely.GeometryType.POLYGON
        is_line = (kind == shapely.GeometryType.LINESTRING) | (
            kind == shapely.GeometryType.LINEARRING
        )
        keep = np.where(self._area[src], is_poly & (shapely.area(parts) > 1e-6), is_line & ~is_poly)
        keep &= shapely.length(parts) > 1e-6
        parts, src, is_poly = parts[keep], src[keep], is_poly[keep]
        lines = np.where(is_poly, shapely.get_exterior_ring(parts), parts)
        closed = is_poly | (self._ring[src] & shapely.is_closed(lines))
        return MapPatch(
            classes=self._classes[src],
            points=_resample_many(lines, n),
            closed=closed,
            source_index=src.astype(np.int64),
            ego_pose=pose,
            bev=self.bev,
        )


def _flat_parts(geoms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Single-part geometries of `geoms` (multi-parts and collections exploded, two levels
    deep) and the index of the geometry each came from, in order."""
    parts, owner = shapely.get_parts(geoms, return_index=True)
    inner, inner_owner = shapely.get_parts(parts, return_index=True)
    return inner, owner[inner_owner]


def _resample_many(lines: np.ndarray, n: int) -> np.ndarray:
    """`resample_polyline` of every line in `lines` (K,) at once: (K, n, 2) float64.

    All vertices go on one cumulative-arclength axis, the lines one unit apart, so a single
    interpolation resamples them all.
    """
    if len(lines) == 0:
        return np.zeros((0, n, 2), np.float64)
    coords, idx = shapely.get_coordinates(lines, return_index=True)
    seg = np.linalg.norm(np.diff(coords, axis=0), axis=1)
    same = idx[1:] == idx[:-1]
    keep = np.concatenate([[True], ~same | (seg > 1e-9)])  # drop repeated vertices
    coords, idx = coords[keep], idx[keep]
    seg = np.where(idx[1:] == idx[:-1], np.linalg.norm(np.diff(coords, axis=0), axis=1), 1.0)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    first = np.searchsorted(idx, np.arange(len(lines)))
    last = np.concatenate([first[1:], [len(idx)]]) - 1
    s0, s1 = cum[first], cum[last]
    targets = s0[:, None] + (s1 - s0)[:, None] * np.linspace(0.0, 1.0, n)
    out = np.stack(
        [np.interp(targets, cum, coords[:, 0]), np.interp(targets, cum, coords[:, 1])], -1
    )
    out[:, 0], out[:, -1] = coords[first], coords[last]
    return out


__all__ = ["BevRange", "MapClass", "MapPatch", "PatchExtractor", "equivalent_orderings"]
