"""Road source `highway`: the road network of a highway-env environment as a `RoadMap`.

highway-env (https://github.com/Farama-Foundation/HighwayEnv) builds its roads as a graph of
lanes, ``network.graph[from][to] = [lane_0, lane_1, ...]``; each lane has lane coordinates
(``position(s, r)``, ``heading_at(s)``, ``width_at(s)``) and a painted line type per side.
This source samples that network into map elements:

- **centerline**: one per highway-env lane, sampled every `sample_spacing_m` (straight lanes
  by their two end points, curves more densely so that the heading turns by at most 2° per
  segment); lanes longer than `max_lane_length_m` (highway-v0's are 10 km) are cut there.
- **boundary**: the parts of the lane side lines (of any line type) that lie on the edge of
  the drivable area, i.e. with road on one side only. The drivable area is the union of the
  lane polygons; lane end caps are never boundaries.
- **divider**: the parts of painted side lines (striped or continuous) inside the drivable
  area that run along a side line of another lane (the line between two lanes, in the same
  or opposite directions), except where another lane drives across them (junctions).
  highway-env often paints a shared line once (one lane says STRIPED, its neighbour NONE)
  and sometimes twice; coincident pieces are kept once. Painted lines that cut across other
  lanes (roundabout entries drawn across the ring, straight-through lanes' lines drawn across
  intersection-v0's junction) are not dividers.
- **ped_crossing**: highway-env has no pedestrian crossings, so this class is always empty.

Boundaries and dividers that continue from one lane segment into the next are merged into one
polyline (a closed ring when they close, e.g. the roundabout's central island).

The lane graph follows highway-env's own `RoadNetwork.next_lane` rule: lane ``(a, b, i)`` is
followed, for every road ``(b, c)``, by lane ``(b, c, i)`` when both roads have the same number
of lanes, else by the lane of ``(b, c)`` closest to the end of ``(a, b, i)``; a continuation
that reverses the heading (two-way-v0's oncoming lane) is not a successor. highway-env's joints
are loose: a successor may start a few metres from where its predecessor ends (roundabout
exits), because its vehicles steer onto the next lane rather than follow a continuous path.

**Frame.** highway-env draws its world in screen coordinates, with y pointing down, so its raw
(x, y) is the mirror image of what it shows: its vehicles keep right on screen but keep left
in a y-up frame. simbench's world frame is y-up, so every highway-env position is mirrored,
(x, y) -> (x, -y) and heading h -> -h (`to_world_xy`, `to_world_heading`): the map then looks
like highway-env's rendering, with right-hand traffic, and a lane's left side (simbench lateral
r > 0) is highway-env's side 0 (lateral -w/2), and a simbench lane's lateral coordinate is
minus highway-env's. Its longitudinal coordinate is the arclength of the sampled centerline,
as highway-env's on straight and circular lanes (its SineLane measures s along the chord).
highway-env's default lane width is 4 m (`AbstractLane.DEFAULT_WIDTH`; racetrack-v0 uses 5 m).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import shapely
from scipy.spatial import cKDTree
from shapely.geometry import LineString, MultiLineString, Polygon
from shapely.geometry.base import BaseGeometry
from shapely.strtree import STRtree

from simbench.config import check_range
from simbench.errors import ConfigError, MissingDependencyError
from simbench.geometry import dedupe_consecutive
from simbench.roads.source import ROAD_SOURCES, RoadBuild, RoadSource
from simbench.roads.types import Lane, LaneGraph, MapClass, MapElement, RoadMap

INSTALL_HINT = "pip install simbench[highway]"

# Curves are sampled so that the heading turns by at most this much per segment (chord error
# below 0.04 % of the radius).
_MAX_TURN_RAD = math.radians(2.0)
# Morphological closing of the lane union, metres: heals the slits highway-env leaves between
# lane segments that do not quite meet (racetrack-v0's joints are up to ~0.4 m apart).
_CLOSING_M = 0.25
# A side line point is on the road edge when it is within this distance of the drivable
# area's outline, metres. Tight, so that lines converging onto the edge (turn lanes ending
# at a curb) count only where they really are the edge.
_EDGE_TOL_M = 0.05
# Two side lines coincide (one painted line) when within this distance, metres.
_COINCIDE_TOL_M = 0.3
# Line pieces shorter than this are dropped (slivers where highway-env lane segments overlap
# or miss each other at their joints), metres.
_MIN_PIECE_M = 2.0
# Line ends closer than this are joined when merging pieces across lane segments, metres.
_SNAP_M = 0.5
# A successor whose start heading differs from its predecessor's end heading by more than
# this reverses the direction of travel and is not a continuation.
_MAX_JOINT_TURN_RAD = math.radians(90.0)

# highway-env's `LineType` values.
_LINE_NONE = 0


def import_highway_env() -> tuple[ModuleType, ModuleType]:
    """(gymnasium, highway_env), imported on first use; `MissingDependencyError` if absent."""
    try:
        import gymnasium
        import highway_env
    except ImportError as exc:
        raise MissingDependencyError(
            f"the highway road source and traffic backend need highway-env ({exc.name} is "
            f"missing); install it with: {INSTALL_HINT}"
        ) from None
    return gymnasium, highway_env


def highway_env_ids() -> list[str]:
    """Sorted gymnasium ids of the environments that highway-env registers."""
    gym, _ = import_highway_env()
    return sorted(
        env_id
        for env_id, spec in gym.envs.registry.items()
        if isinstance(spec.entry_point, str) and spec.entry_point.startswith("highway_env.")
    )


def check_env_id(env_id: str, key: str) -> None:
    """Raise `ConfigError` unless `env_id` is a registered highway-env environment."""
    ids = highway_env_ids()
    if env_id not in ids:
        common = [i for i in _COMMON_IDS if i in ids]
        raise ConfigError(
            f"{key} = {env_id!r} is not a highway-env environment; valid ids include "
            f"{', '.join(common)} ({len(ids)} in all)"
        )


_COMMON_IDS = (
    "highway-v0",
    "highway-fast-v0",
    "merge-v0",
    "roundabout-v0",
    "intersection-v0",
    "racetrack-v0",
    "two-way-v0",
    "u-turn-v0",
    "exit-v0",
)


def default_env_config(env_id: str) -> dict[str, Any]:
    """highway-env's `default_config()` of `env_id`, read from the class without building it."""
    gym, _ = import_highway_env()
    spec = gym.spec(env_id)
    env_class = gym.envs.registration.load_env_creator(spec.entry_point)
    return env_class.default_config()


def check_env_config(env_id: str, env_config: dict[str, Any], key: str) -> None:
    """Reject keys that `env_id` does not have: highway-env itself ignores them silently."""
    allowed = default_env_config(env_id)
    unknown = sorted(set(env_config) - set(allowed))
    if unknown:
        raise ConfigError(
            f"unknown key {unknown[0]!r} in {key} for {env_id}; allowed keys: "
            f"{', '.join(sorted(allowed))}"
        )


def make_highway_env(env_id: str, env_config: dict[str, Any]) -> Any:
    """`gym.make(env_id)` configured with `env_config` (not yet reset with a seed)."""
    gym, _ = import_highway_env()
    with warnings.catch_warnings():
        # gymnasium flags every highway-env "-v0" id as out of date; the v0 ids are the
        # documented ones, so the notice is noise here.
        warnings.simplefilter("ignore", DeprecationWarning)
        env = gym.make(env_id, disable_env_checker=True)
    env.unwrapped.configure(dict(env_config))
    return env


def to_world_xy(xy: np.ndarray) -> np.ndarray:
    """highway-env positions (..., 2) -> simbench world (..., 2): y mirrored (see module doc)."""
    out = np.array(xy, dtype=np.float64)
    out[..., 1] *= -1.0
    return out


def to_world_heading(heading: np.ndarray | float) -> np.ndarray:
    """highway-env headings -> simbench world headings (radians, wrapped to [-pi, pi))."""
    return (-np.asarray(heading, dtype=np.float64) + np.pi) % (2 * np.pi) - np.pi


def lane_id(index: tuple[str, str, int]) -> str:
    """simbench lane id of highway-env lane index ``(from, to, i)``: ``"from:to:i"``."""
    return f"{index[0]}:{index[1]}:{index[2]}"


@dataclass(frozen=True)
class HighwayRoadConfig:
    """[road.highway]

    env: a highway-env gymnasium id (highway-v0, merge-v0, roundabout-v0, intersection-v0, ...).
    env_config: entries of that environment's config (e.g. ``lanes_count``); keys it does not
        have are errors (highway-env itself would ignore them).
    max_lane_length_m: lanes are sampled up to this arclength, metres.
    sample_spacing_m: centerline and side line sampling step on curved lanes, metres.
    """

    env: str = "highway-v0"
    env_config: dict[str, Any] = field(default_factory=dict)
    max_lane_length_m: float = 2000.0
    sample_spacing_m: float = 1.0

    def __post_init__(self) -> None:
        check_range("road.highway.max_lane_length_m", self.max_lane_length_m, 10.0, 100_000.0)
        check_range("road.highway.sample_spacing_m", self.sample_spacing_m, 0.05, 10.0)
        check_env_id(self.env, "road.highway.env")
        check_env_config(self.env, self.env_config, "road.highway.env_config")


@ROAD_SOURCES.register("highway")
class HighwayRoadSource(RoadSource):
    """The road of a highway-env environment after ``reset(seed)`` (seed drawn from `rng`)."""

    name = "highway"
    Config = HighwayRoadConfig

    def build(self, workdir: Path, rng: np.random.Generator) -> RoadBuild:
        cfg: HighwayRoadConfig = self.config
        seed = int(rng.integers(0, 2**31 - 1))
        env = make_highway_env(cfg.env, cfg.env_config)
        try:
            env.reset(seed=seed)
            network = env.unwrapped.road.network
            metadata = {
                "env": cfg.env,
                "env_config": dict(cfg.env_config),
                "seed": seed,
                "max_lane_length_m": cfg.max_lane_length_m,
                "frame": "highway-env (x, y) mirrored to (x, -y)",
            }
            road_map = network_to_road_map(
                network,
                max_lane_length_m=cfg.max_lane_length_m,
                sample_spacing_m=cfg.sample_spacing_m,
                metadata=metadata,
            )
        finally:
            env.close()
        return RoadBuild(road_map, highway_env_id=cfg.env)


# --- network -> road map -------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _SampledLane:
    """One highway-env lane sampled in the simbench world frame; all arrays (P, 2), metres."""

    index: tuple[str, str, int]
    center: np.ndarray
    left: np.ndarray  # highway-env side 0 (lateral -w/2)
    right: np.ndarray  # highway-env side 1 (lateral +w/2)
    width: float
    line_types: tuple[int, int]
    speed_limit: float | None
    truncated: bool


def _lane_arclengths(lane: Any, s_max: float, spacing: float) -> np.ndarray:
    """Sample arclengths (P,) in [0, s_max]: ends only for straight lanes, else every
    `spacing` metres, refined until the heading turns by at most `_MAX_TURN_RAD` a step."""
    from highway_env.road.lane import StraightLane

    if type(lane) is StraightLane:
        return np.array([0.0, s_max])
    n = max(2, math.ceil(s_max / spacing) + 1)
    s = np.linspace(0.0, s_max, n)
    heading = np.unwrap([float(lane.heading_at(x)) for x in s])
    turn = float(np.abs(np.diff(heading)).max())
    if turn > _MAX_TURN_RAD:
        n = math.ceil((n - 1) * turn / _MAX_TURN_RAD) + 1
        s = np.linspace(0.0, s_max, n)
    return s


def _sample_lane(
    index: tuple[str, str, int], lane: Any, cap: float, spacing: float
) -> _SampledLane:
    s_max = min(float(lane.length), cap)
    s = _lane_arclengths(lane, s_max, spacing)
    half = np.array([float(lane.width_at(x)) for x in s]) / 2.0
    center = np.array([lane.position(x, 0.0) for x in s])
    side0 = np.array([lane.position(x, -h) for x, h in zip(s, half)])
    side1 = np.array([lane.position(x, h) for x, h in zip(s, half)])
    kinds = lane.line_types or (_LINE_NONE, _LINE_NONE)  # PolyLane may have none
    return _SampledLane(
        index=index,
        center=dedupe_consecutive(to_world_xy(center)),
        left=dedupe_consecutive(to_world_xy(side0)),
        right=dedupe_consecutive(to_world_xy(side1)),
        width=float(2.0 * half.mean()),
        line_types=(int(kinds[0]), int(kinds[1])),
        speed_limit=None if lane.speed_limit is None else float(lane.speed_limit),
        truncated=s_max < float(lane.length),
    )


def _successors(network: Any) -> dict[tuple[str, str, int], list[tuple[str, str, int]]]:
    """highway-env's `next_lane` rule for every lane and every next road (see module doc)."""
    graph = network.graph
    out: dict[tuple[str, str, int], list[tuple[str, str, int]]] = {}
    for a, tos in graph.items():
        for b, lanes in tos.items():
            for i, lane in enumerate(lanes):
                end = lane.position(lane.length, 0.0)
                end_heading = float(lane.heading_at(lane.length))
                succ = []
                for c, nxt in graph.get(b, {}).items():
                    if len(nxt) == len(lanes):
                        j = i
                    else:
                        j = int(np.argmin([other.distance(end) for other in nxt]))
                    turn = math.remainder(float(nxt[j].heading_at(0.0)) - end_heading, math.tau)
                    if abs(turn) <= _MAX_JOINT_TURN_RAD:
                        succ.append((b, c, j))
                out[(a, b, i)] = succ
    return out


def _line_parts(geom: BaseGeometry) -> list[LineString]:
    """The non-empty LineStrings of `geom` (LineString, MultiLineString or collection)."""
    if geom.is_empty:
        return []
    if isinstance(geom, LineString):
        return [geom]
    return [g for g in getattr(geom, "geoms", []) if isinstance(g, LineString) and not g.is_empty]


def _dedupe(pieces: list[BaseGeometry]) -> list[LineString]:
    """Keep each stretch of line once: every piece minus the (flat-capped) neighbourhood of
    the pieces kept before it; slivers shorter than `_MIN_PIECE_M` are dropped."""
    kept: list[LineString] = []
    covered: BaseGeometry | None = None
    for piece in pieces:
        if covered is not None:
            piece = piece.difference(covered)
        parts = [p for p in _line_parts(piece) if p.length >= _MIN_PIECE_M]
        if not parts:
            continue
        kept.extend(parts)
        zone = shapely.union_all(shapely.buffer(parts, _COINCIDE_TOL_M, cap_style="flat"))
        covered = zone if covered is None else covered.union(zone)
    return kept


def _merge(parts: list[LineString]) -> list[np.ndarray]:
    """Join pieces whose ends meet (within `_SNAP_M`) into longer polylines, (P, 2) each."""
    if not parts:
        return []
    coords = [np.asarray(p.coords, dtype=np.float64)[:, :2] for p in parts]
    ends = np.concatenate([np.stack([c[0], c[-1]]) for c in coords])
    # Snap each cluster of nearby ends to its mean so that shapely sees them as one node.
    parent = np.arange(len(ends))

    def root(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    for i, j in sorted(cKDTree(ends).query_pairs(_SNAP_M)):
        parent[root(i)] = root(j)
    roots = np.array([root(k) for k in range(len(ends))])
    means = np.zeros_like(ends)
    np.add.at(means, roots, ends)
    means /= np.bincount(roots, minlength=len(ends))[:, None].clip(1)
    snapped = []
    for k, c in enumerate(coords):
        c = c.copy()
        c[0], c[-1] = means[roots[2 * k]], means[roots[2 * k + 1]]
        c = dedupe_consecutive(c)
        if len(c) >= 2:
            snapped.append(LineString(c))
    merged = shapely.line_merge(MultiLineString(snapped))
    return [np.asarray(g.coords, dtype=np.float64)[:, :2] for g in _line_parts(merged)]


def _elements(cls: MapClass, lines: list[np.ndarray]) -> list[MapElement]:
    name = cls.name.lower()
    out = []
    for k, pts in enumerate(lines):
        closed = len(pts) > 3 and bool(np.allclose(pts[0], pts[-1], atol=1e-9))
        out.append(MapElement(cls, pts, closed=closed, id=f"{name}:{k}"))
    return out


def network_to_road_map(
    network: Any,
    *,
    max_lane_length_m: float = 2000.0,
    sample_spacing_m: float = 1.0,
    metadata: dict[str, Any] | None = None,
) -> RoadMap:
    """Sample a highway-env `RoadNetwork` into a `RoadMap` (simbench world frame, metres).

    The classification of side lines into boundaries and dividers is described in the module
    docstring; ped_crossing is always empty.
    """
    sampled = [
        _sample_lane((a, b, i), lane, max_lane_length_m, sample_spacing_m)
        for a, tos in network.graph.items()
        for b, lanes in tos.items()
        for i, lane in enumerate(lanes)
    ]
    if not sampled:
        raise ConfigError("highway-env network has no lanes")

    polygons = [shapely.make_valid(Polygon(np.vstack([ln.left, ln.right[::-1]]))) for ln in sampled]
    area = shapely.union_all(polygons)
    area = area.buffer(_CLOSING_M, join_style="mitre").buffer(-_CLOSING_M, join_style="mitre")
    interior = area.buffer(-_EDGE_TOL_M)

    # Side lines: (geometry, owning lane, painted?) in lane order, side 0 before side 1.
    sides = [
        (LineString(pts), k, kind != _LINE_NONE)
        for k, ln in enumerate(sampled)
        for pts, kind in ((ln.left, ln.line_types[0]), (ln.right, ln.line_types[1]))
    ]
    side_geoms = np.array([g for g, _, _ in sides], dtype=object)
    owner = np.array([k for _, k, _ in sides])
    side_zones = shapely.buffer(side_geoms, _COINCIDE_TOL_M, cap_style="flat")

    boundary_pieces = list(shapely.difference(side_geoms, interior))

    side_tree = STRtree(side_geoms)
    centers = np.array([LineString(ln.center) for ln in sampled], dtype=object)
    center_tree = STRtree(centers)
    divider_pieces = []
    for g, k, painted in sides:
        if not painted:
            continue
        near = side_tree.query(g, predicate="dwithin", distance=_COINCIDE_TOL_M)
        near = near[owner[near] != k]
        if len(near) == 0:
            continue
        piece = g.intersection(interior).intersection(shapely.union_all(side_zones[near]))
        # Lanes driving across the line (junctions) interrupt it.
        crossing = center_tree.query(piece, predicate="crosses")
        if len(crossing):
            piece = piece.difference(shapely.union_all([polygons[c] for c in crossing]))
        divider_pieces.append(piece)

    successors = _successors(network)
    predecessors: dict[tuple[str, str, int], list[tuple[str, str, int]]] = {
        ln.index: [] for ln in sampled
    }
    for src, dsts in successors.items():
        for dst in dsts:
            predecessors[dst].append(src)
    lanes = tuple(
        Lane(
            id=lane_id(ln.index),
            centerline=ln.center,
            width=ln.width,
            successors=tuple(lane_id(i) for i in successors[ln.index]),
            predecessors=tuple(lane_id(i) for i in predecessors[ln.index]),
            **({} if ln.speed_limit is None else {"speed_limit": ln.speed_limit}),
        )
        for ln in sampled
    )

    elements = [
        *_elements(MapClass.DIVIDER, _merge(_dedupe(divider_pieces))),
        *_elements(MapClass.BOUNDARY, _merge(_dedupe(boundary_pieces))),
        *(MapElement(MapClass.CENTERLINE, ln.center, id=lane_id(ln.index)) for ln in sampled),
    ]
    meta = dict(metadata or {})
    meta["truncated_lanes"] = [lane_id(ln.index) for ln in sampled if ln.truncated]
    return RoadMap(tuple(elements), LaneGraph(lanes), area, source="highway", metadata=meta)
