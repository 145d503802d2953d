"""nuScenes road source: MapTR-style ground-truth map elements around a scene's ego trajectory.

Reads a nuScenes dataroot (v1.0 tables + the v1.3 map expansion) through `nuscenes-devkit`,
imported lazily. Elements follow MapTR's conversion of the map expansion layers:

- divider: ``road_divider`` and ``lane_divider`` lines;
- ped_crossing: the union of the ``ped_crossing`` polygons, exteriors counter-clockwise
  (closed);
- boundary: the outline of ``road_segment`` ∪ ``lane`` — exteriors clockwise, interiors
  counter-clockwise, as open polylines (a ring that lies wholly in the region starts and
  ends at the same point but stays ``closed=False``, so patch clipping never adds patch edges);
- centerline: ``lane`` and ``lane_connector`` arcline paths discretised by the devkit and
  joined along the lane graph (see `centerline_chains`).

A whole city map is too big for one `RoadMap`, so the map keeps what lies within `margin`
metres of the scene's ego keyframe trajectory, in the map (world) frame. Every element is
clipped to that region (a polygonal buffer, 16 chords per quarter circle); the cut ends are
at least `margin` from every ego pose, hence outside every BEV patch when `margin` >= the BEV
radius (33.5 m for the default 60 m x 30 m patch).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely import ops
from shapely.geometry import LinearRing, LineString, MultiPolygon, Point, Polygon
from shapely.geometry.base import BaseGeometry
from shapely.geometry.polygon import orient
from shapely.strtree import STRtree

from simbench.config import check_range
from simbench.errors import ConfigError, DataError
from simbench.geometry import dedupe_consecutive
from simbench.roads.nuscenes_tables import (
    check_dataroot,
    devkit,
    load_nuscenes,
    one_line,
    resolve_scene,
    scene_keyframes,
)
from simbench.roads.source import ROAD_SOURCES, RoadBuild, RoadSource
from simbench.roads.types import Lane, LaneGraph, MapClass, MapElement, RoadMap

_LINE_LAYERS = ("road_divider", "lane_divider")
_POLYGON_LAYERS = ("ped_crossing", "road_segment", "lane", "lane_connector", "drivable_area")
_MIN_AREA = 1e-6  # m²
_MAX_LANE_WIDTH = 8.0  # metres; connectors' polygons can be much wider than their lane


@dataclass(frozen=True, eq=False)
class MapIndex:
    """A loaded `NuScenesMap` (`nusc_map`) plus shapely geometries of the layers simbench
    reads, with one STRtree per layer.

    geoms[layer]: (R,) object array, map frame; tokens[layer]: the record token of each (a
    drivable_area record contributes one geometry per polygon).
    """

    nusc_map: Any
    tokens: dict[str, tuple[str, ...]]
    geoms: dict[str, np.ndarray]
    trees: dict[str, STRtree]

    def query(self, layer: str, region: BaseGeometry) -> np.ndarray:
        """Sorted indices of the layer's geometries that intersect `region`."""
        if not len(self.geoms[layer]):
            return np.zeros(0, np.int64)
        return np.sort(self.trees[layer].query(region, predicate="intersects"))


def _valid_polygon(poly: Polygon) -> BaseGeometry:
    # As MapTRv2: repair self-intersecting polygons instead of dropping them.
    return poly if poly.is_valid else poly.buffer(0)


@functools.lru_cache(maxsize=4)
def _load_map_index(root: str, location: str) -> MapIndex:
    _, NuScenesMap, locations = devkit()
    path = Path(root) / "maps" / "expansion" / f"{location}.json"
    if location not in locations:
        raise DataError(
            f"nuScenes map location {location!r} is not one the devkit knows "
            f"({', '.join(locations)})"
        )
    if not path.is_file():
        raise DataError(
            f"nuScenes map expansion not found: {path}; download the map expansion pack "
            f"(v1.3) and unzip it into {Path(root) / 'maps'}"
        )
    try:
        nusc_map = NuScenesMap(dataroot=root, map_name=location)
    except Exception as exc:  # outdated maps raise a bare Exception, broken files KeyError/...
        raise DataError(f"cannot load nuScenes map {path}: {one_line(exc)}") from None
    tokens: dict[str, tuple[str, ...]] = {}
    geoms: dict[str, np.ndarray] = {}
    for layer in _LINE_LAYERS:
        pairs = [
            (rec["token"], nusc_map.extract_line(rec["line_token"]))
            for rec in getattr(nusc_map, layer)
        ]
        pairs = [(t, g) for t, g in pairs if not g.is_empty]  # some real lines have no nodes
        tokens[layer] = tuple(t for t, _ in pairs)
        geoms[layer] = np.array([g for _, g in pairs], dtype=object)
    connectors = {rec["token"] for rec in nusc_map.lane_connector}
    for layer in _POLYGON_LAYERS:
        pairs = []
        for rec in getattr(nusc_map, layer):
            if layer == "drivable_area":
                polys = [nusc_map.extract_polygon(p) for p in rec["polygon_tokens"]]
            elif rec.get("polygon_token"):
                polys = [nusc_map.extract_polygon(rec["polygon_token"])]
            elif rec["token"] in connectors:  # a connector without polygon: use its path
                pts = _discretize(nusc_map, [rec["token"]], 0.5).get(rec["token"])
                polys = [LineString(pts)] if pts is not None else []
            else:
                polys = []
            pairs += [(rec["token"], _valid_polygon(p)) for p in polys if not p.is_empty]
        tokens[layer] = tuple(t for t, _ in pairs)
        geoms[layer] = np.array([g for _, g in pairs], dtype=object)
    trees = {layer: STRtree(g) for layer, g in geoms.items() if len(g)}
    return MapIndex(nusc_map, tokens, geoms, trees)


def load_map_index(dataroot: str | Path, location: str) -> MapIndex:
    """The devkit's `NuScenesMap` of `location` with spatial indexes, loaded once per process."""
    return _load_map_index(str(check_dataroot(dataroot)), location)


def trajectory_region(xy: np.ndarray, margin: float) -> BaseGeometry:
    """Everything within `margin` metres of the polyline through `xy` (S, 2)."""
    pts = dedupe_consecutive(np.asarray(xy, dtype=np.float64))
    geom = LineString(pts) if len(pts) >= 2 else Point(pts[0])
    return geom.buffer(margin)


# --- map elements -------------------------------------------------------------------------------
def _lines(geom: BaseGeometry) -> list[np.ndarray]:
    """The (P >= 2, 2) coordinate arrays of the line parts of `geom`."""
    if geom.is_empty:
        return []
    if isinstance(geom, LineString):
        pts = dedupe_consecutive(np.asarray(geom.coords, dtype=np.float64)[:, :2])
        return [pts] if len(pts) >= 2 else []
    if hasattr(geom, "geoms"):
        return [p for g in geom.geoms for p in _lines(g)]
    return []


def _clip_line(line: LineString, region: BaseGeometry) -> list[np.ndarray]:
    """`line` ∩ `region`, merged where the cut pieces touch (as MapTR's linemerge)."""
    clipped = line.intersection(region)
    if clipped.geom_type == "MultiLineString":
        clipped = ops.linemerge(clipped)
    return _lines(clipped)


def _polygons(geom: BaseGeometry) -> list[Polygon]:
    if geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        return [geom]
    return [p for g in getattr(geom, "geoms", []) for p in _polygons(g)]


def _discretize(nusc_map: Any, tokens: list[str], resolution: float) -> dict[str, np.ndarray]:
    """Centerlines (P >= 2, 2) of lanes / connectors from their arcline paths (the devkit's
    `discretize_lanes`); lanes without a usable path are left out."""
    out = {}
    for tok, poses in nusc_map.discretize_lanes(tokens, resolution).items():
        if len(poses) == 0:
            continue
        pts = dedupe_consecutive(np.asarray(poses, dtype=np.float64)[:, :2])
        if len(pts) >= 2:
            out[tok] = pts
    return out


def centerline_chains(
    order: list[str], successors: dict[str, list[str]], predecessors: dict[str, list[str]]
) -> list[list[str]]:
    """Partition lanes into maximal chains along the lane graph.

    Lane a continues into lane b when b is a's only successor and a is b's only predecessor,
    so a chain runs between forks and merges and every lane lies on exactly one chain.
    This is MapTRv2's joining of lane + lane_connector centerlines into paths, made at the
    world level: MapTRv2 enumerates root-to-leaf paths inside each patch, which share their
    common lanes; whole-region paths would repeat a lane once per path through it.
    `order` fixes the output order (chains start in that order; cycles start at their first
    lane in `order`).
    """

    def nxt(a: str) -> str | None:
        succ = successors.get(a, [])
        if len(succ) == 1 and predecessors.get(succ[0], []) == [a]:
            return succ[0]
        return None

    def continues_from(b: str) -> bool:
        pred = predecessors.get(b, [])
        return len(pred) == 1 and nxt(pred[0]) == b

    chains: list[list[str]] = []
    seen: set[str] = set()
    starts = [t for t in order if not continues_from(t)]
    for start in starts + order:  # the second pass picks up pure cycles
        if start in seen:
            continue
        chain, cur = [], start
        while cur is not None and cur not in seen:
            chain.append(cur)
            seen.add(cur)
            cur = nxt(cur)
        chains.append(chain)
    return chains


def nuscenes_road_map(
    index: MapIndex,
    region: BaseGeometry,
    lane_resolution: float = 0.5,
    metadata: dict[str, Any] | None = None,
) -> RoadMap:
    """The GT `RoadMap` of the map records that intersect `region` (map frame, metres).

    lane_resolution: metres between discretised centerline points.
    """
    elements: list[MapElement] = []

    # Dividers: road and lane dividers, clipped to the region.
    for layer in _LINE_LAYERS:
        for i in index.query(layer, region):
            pieces = _clip_line(index.geoms[layer][i], region)
            for k, pts in enumerate(pieces):
                eid = index.tokens[layer][i] + (f"#{k}" if len(pieces) > 1 else "")
                elements.append(MapElement(MapClass.DIVIDER, pts, False, eid))

    # Pedestrian crossings: union of the crossing polygons (overlapping ones merge), cut to
    # the region; slivers that only touch it are dropped.
    ped_idx = index.query("ped_crossing", region)
    if len(ped_idx):
        ped_geoms = index.geoms["ped_crossing"][ped_idx]
        ped_tokens = np.array(index.tokens["ped_crossing"], dtype=object)[ped_idx]
        members = STRtree(ped_geoms)
        for poly in _polygons(shapely.union_all(ped_geoms).intersection(region)):
            if poly.area < _MIN_AREA:
                continue
            ring = np.asarray(orient(poly, 1.0).exterior.coords, dtype=np.float64)
            hit = np.sort(members.query(poly, predicate="intersects"))
            eid = "+".join(sorted(ped_tokens[hit]))
            elements.append(MapElement(MapClass.PED_CROSSING, ring[:, :2], True, eid))

    # Boundaries: outline of road segments ∪ lanes; exteriors clockwise, interiors ccw.
    road = [index.geoms[layer][index.query(layer, region)] for layer in ("road_segment", "lane")]
    road_geoms = np.concatenate(road)
    if len(road_geoms):
        union = shapely.union_all(road_geoms)
        rings: list[tuple[str, LinearRing]] = []
        for p, poly in enumerate(_polygons(union)):
            ext = poly.exterior
            rings.append((f"boundary/{p}/exterior", ext if not ext.is_ccw else ext.reverse()))
            for h, inter in enumerate(poly.interiors):
                hole = inter if inter.is_ccw else inter.reverse()
                rings.append((f"boundary/{p}/interior{h}", hole))
        for name, ring in rings:
            pieces = _clip_line(LineString(ring.coords), region)
            for k, pts in enumerate(pieces):
                eid = name + (f"#{k}" if len(pieces) > 1 else "")
                elements.append(MapElement(MapClass.BOUNDARY, pts, False, eid))

    # Lanes and connectors: the lane graph, and centerline chains clipped to the region.
    lane_geoms: dict[str, BaseGeometry] = {}
    internal: set[str] = set()
    for layer in ("lane", "lane_connector"):
        for i in index.query(layer, region):
            lane_geoms[index.tokens[layer][i]] = index.geoms[layer][i]
            if layer == "lane_connector":
                internal.add(index.tokens[layer][i])
    centers = _discretize(index.nusc_map, sorted(lane_geoms), lane_resolution)
    ordered = sorted(centers)
    conn = index.nusc_map.connectivity
    succ = {t: [s for s in conn.get(t, {}).get("outgoing", []) if s in centers] for t in ordered}
    pred = {t: [s for s in conn.get(t, {}).get("incoming", []) if s in centers] for t in ordered}
    lanes = []
    for t in ordered:
        length = float(np.linalg.norm(np.diff(centers[t], axis=0), axis=1).sum())
        # Mean width = polygon area / centerline length; 3.5 m where there is no polygon.
        geom = lane_geoms[t]
        width = geom.area / length if isinstance(geom, Polygon) and length > 0 else 3.5
        lanes.append(
            Lane(
                id=t,
                centerline=centers[t],
                width=float(min(width, _MAX_LANE_WIDTH)),
                successors=tuple(succ[t]),
                predecessors=tuple(pred[t]),
                internal=t in internal,
            )
        )
    for chain in centerline_chains(ordered, succ, pred):
        pts = dedupe_consecutive(np.concatenate([centers[t] for t in chain]))
        pieces = _clip_line(LineString(pts), region)
        for k, piece in enumerate(pieces):
            eid = "+".join(chain) + (f"#{k}" if len(pieces) > 1 else "")
            elements.append(MapElement(MapClass.CENTERLINE, piece, False, eid))

    # Drivable area: the drivable_area polygons, cut to the region.
    da_idx = index.query("drivable_area", region)
    drivable = (
        shapely.union_all(index.geoms["drivable_area"][da_idx]).intersection(region)
        if len(da_idx)
        else Polygon()
    )
    if not isinstance(drivable, (Polygon, MultiPolygon)):
        drivable = MultiPolygon(_polygons(drivable))
    return RoadMap(
        elements=tuple(elements),
        lane_graph=LaneGraph(tuple(lanes)),
        drivable_area=drivable,
        source="nuscenes",
        metadata=metadata or {},
    )


# --- the registered road source -------------------------------------------------------------------
@dataclass(frozen=True)
class NuScenesRoadConfig:
    """``[road.nuscenes]``.

    dataroot: the nuScenes folder holding ``<version>/`` and ``maps/expansion/``.
    version: e.g. ``v1.0-mini``, ``v1.0-trainval``.
    scene: one scene, by token, name (``scene-0061``) or index in the scene table; or
    scenes: the scenes to draw from with the build's rng (tokens or names); when neither is
        set, every scene of the version is drawn from.
    margin: metres of map kept around the ego trajectory; keep it >= the BEV radius.
    lane_resolution: metres between discretised centerline points.
    """

    dataroot: str = ""
    version: str = "v1.0-mini"
    scene: str | int | None = None
    scenes: tuple[str, ...] = ()
    margin: float = 50.0
    lane_resolution: float = 0.5

    def __post_init__(self) -> None:
        if not self.dataroot:
            raise ConfigError(
                "road.nuscenes.dataroot is not set; pass --dataroot PATH or set dataroot "
                "in [road.nuscenes]"
            )
        if not self.version:
            raise ConfigError("road.nuscenes.version must be a version such as 'v1.0-mini'")
        if self.scene is not None and self.scenes:
            raise ConfigError("set either road.nuscenes.scene or road.nuscenes.scenes, not both")
        check_range("road.nuscenes.margin", self.margin, 0.0, 5000.0, lo_open=True)
        check_range("road.nuscenes.lane_resolution", self.lane_resolution, 0.05, 10.0)


@ROAD_SOURCES.register("nuscenes")
class NuScenesRoadSource(RoadSource):
    """GT map of one nuScenes scene (the scene's token is in ``road_map.metadata``)."""

    name = "nuscenes"
    Config = NuScenesRoadConfig

    def build(self, workdir: Path, rng: np.random.Generator) -> RoadBuild:
        cfg: NuScenesRoadConfig = self.config
        nusc = load_nuscenes(cfg.dataroot, cfg.version)
        scene = resolve_scene(nusc, cfg.scene, cfg.scenes, rng)
        kf = scene_keyframes(nusc, scene["token"])
        index = load_map_index(cfg.dataroot, kf.location)
        region = trajectory_region(kf.ego_xy, cfg.margin)
        meta = {
            "nuscenes": {
                "dataroot": str(check_dataroot(cfg.dataroot)),
                "version": cfg.version,
                "scene_token": kf.scene_token,
                "scene_name": kf.scene_name,
                "location": kf.location,
                "margin": cfg.margin,
                "lane_resolution": cfg.lane_resolution,
                "region_bounds": [round(v, 3) for v in region.bounds],
            }
        }
        return RoadBuild(nuscenes_road_map(index, region, cfg.lane_resolution, meta))


__all__ = [
    "MapIndex",
    "NuScenesRoadConfig",
    "NuScenesRoadSource",
    "centerline_chains",
    "load_map_index",
    "nuscenes_road_map",
    "trajectory_region",
]
