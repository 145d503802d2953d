"""Read any SUMO network (.net.xml) into a `RoadMap`: MapTR elements, lane graph, drivable area.

Extraction rules (world frame, metres; SUMO lane shapes are lane centrelines):

- centerline: the shape of every vehicle lane (one that allows "passenger"), junction-internal
  lanes included, in the driving direction.
- divider: the shared border of each pair of adjacent vehicle lanes of an edge, and the inner
  border of the innermost vehicle lane of one edge of each pair of opposite edges (the edge
  from node B to node A opposite the edge from A to B) when the two directions touch.
- boundary: the exterior and interior rings of the drivable area, closed.
- ped_crossing: each pedestrian crossing lane buffered by half its width, closed.

The drivable area is the union of the vehicle-lane polygons (centreline buffered by half the
lane width, flat caps) and the junction shapes less their walking areas (at a junction with
sidewalks but no walking areas, the part of its shape that the lanes through it cover,
since the shape spans the pavement too). Gaps of up to
0.3 m between neighbouring lanes of one carriageway (old-format nets space 3.2 m lanes
3.3 m apart) are closed, and thin holes are dropped: no boundary inside a carriageway.
"""

from __future__ import annotations

import itertools
import xml.sax
from pathlib import Path
from typing import Any
from xml.parsers.expat import ExpatError

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Polygon
from shapely.geometry.base import BaseGeometry

from simbench.errors import InputFileError, MissingDependencyError
from simbench.geometry import dedupe_consecutive, polyline_length
from simbench.roads.types import Lane, LaneGraph, MapClass, MapElement, RoadMap

VEHICLE_CLASS = "passenger"
# Closing radius (metres) that seals the rounding gaps between adjacent lane polygons; SUMO
# writes coordinates to 0.01 m, so neighbours can miss each other by a few millimetres.
_SEAL = 0.05
# Junction pieces thinner than twice this are pavement slivers, not road (metres).
_SLIVER = 0.5
# Opposite directions whose left borders are farther apart than this have a median between
# them: the boundary outlines it, so no divider is drawn (metres, mean distance).
_OPPOSITE_TOL = 0.3
# Closing radius (metres) that joins the lanes crossing a junction without walking areas
# into its drivable part; smaller than the radius of a kerb at a corner.
_KERB_CLOSING = 1.5
# Neighbouring lanes farther apart than this have a gap that _gap_fills closes (metres);
# closer ones only miss each other by the 0.01 m rounding of SUMO's coordinates.
_MIN_GAP = 0.03
# Holes of the drivable area smaller than this are slivers, not blocks (square metres).
_MIN_HOLE_AREA = 1.0
_MIN_ELEMENT_LENGTH = 0.05


def read_net(path: Path, source: str = "sumo", metadata: dict[str, Any] | None = None) -> RoadMap:
    """Read the SUMO network at `path` (.net.xml or .net.xml.gz) into a `RoadMap`.

    source: the `RoadMap.source` name to record; metadata: JSON-compatible provenance
    (defaults to {"net_file": file name}; the absolute path is left out so that equal nets
    give equal arrays wherever they were written).
    Raises `InputFileError` for a missing or malformed file or a network without vehicle lanes.
    """
    net = _load(Path(path))
    edges = net.getEdges(withInternal=True)
    vehicle_lanes = [
        ln
        for e in edges
        if e.getFunction() in ("", "internal")
        for ln in e.getLanes()
        if ln.allows(VEHICLE_CLASS) and len(ln.getShape()) >= 2
    ]
    if not vehicle_lanes:
        raise InputFileError(f"SUMO network {path} has no lanes that allow passenger vehicles")
    lane_graph = _lane_graph(vehicle_lanes)
    area = _drivable_area(net, vehicle_lanes)
    elements = [
        *_dividers(net),
        *_crossings(edges),
        *_boundaries(area),
        *_centerlines(lane_graph),
    ]
    meta = {"net_file": Path(path).name} if metadata is None else dict(metadata)
    return RoadMap(tuple(elements), lane_graph, area, source, meta)


def _load(path: Path) -> Any:
    try:
        import sumolib
    except ImportError:  # pragma: no cover - sumolib is a hard dependency
        raise MissingDependencyError(
            "reading SUMO networks needs sumolib: pip install sumolib"
        ) from None
    if not path.is_file():
        raise InputFileError(f"SUMO network file not found: {path}")
    try:
        return sumolib.net.readNet(str(path), withInternal=True, withPedestrianConnections=True)
    except (xml.sax.SAXException, ExpatError) as exc:
        raise InputFileError(f"malformed XML in SUMO network {path}: {exc}") from None
    except (KeyError, ValueError, IndexError, TypeError, AttributeError, OSError, EOFError) as exc:
        # sumolib reads attributes without checking them: a missing one surfaces as KeyError.
        raise InputFileError(
            f"cannot read SUMO network {path}: {type(exc).__name__}: {exc}"
        ) from None


def _shape(lane: Any) -> np.ndarray:
    """(P, 2) float64 shape of a sumolib lane without repeated points (P >= 2)."""
    raw = np.asarray(lane.getShape(), np.float64)[:, :2]
    pts = dedupe_consecutive(raw)
    return pts if len(pts) >= 2 else raw[[0, -1]]


def _lane_graph(vehicle_lanes: list[Any]) -> LaneGraph:
    """Lanes linked through their connections; a connection with an internal `via` lane goes
    lane -> via (-> further via lanes) -> target lane."""
    ids = {ln.getID() for ln in vehicle_lanes}
    succ: dict[str, list[str]] = {i: [] for i in ids}
    pred: dict[str, list[str]] = {i: [] for i in ids}
    for ln in vehicle_lanes:
        src = ln.getID()
        for con in ln.getOutgoing():
            dst = con.getViaLaneID() or con.getToLane().getID()
            if dst in ids and dst not in succ[src]:
                succ[src].append(dst)
                pred[dst].append(src)
    lanes = tuple(
        Lane(
            id=ln.getID(),
            centerline=_shape(ln),
            width=float(ln.getWidth()),
            successors=tuple(succ[ln.getID()]),
            predecessors=tuple(pred[ln.getID()]),
            internal=ln.getEdge().getFunction() == "internal",
            speed_limit=float(ln.getSpeed()),
        )
        for ln in vehicle_lanes
    )
    return LaneGraph(lanes)


def _centerlines(lane_graph: LaneGraph) -> list[MapElement]:
    return [
        MapElement(MapClass.CENTERLINE, ln.centerline, False, ln.id)
        for ln in lane_graph.lanes
        if ln.length >= _MIN_ELEMENT_LENGTH
    ]


def _border(a: np.ndarray, wa: float, b: np.ndarray, wb: float) -> np.ndarray:
    """The shared border of adjacent lanes with centrelines `a` (right) and `b` (left)."""
    if a.shape == b.shape:
        # Lanes of one edge are parallel offsets of the edge shape, point for point.
        return a + (b - a) * (wa / (wa + wb))
    return _offset(a, wa / 2)


def _offset(center: np.ndarray, distance: float) -> np.ndarray:
    """The centreline offset by `distance` metres, to the left when positive."""
    off = shapely.offset_curve(LineString(center), distance, join_style="mitre", mitre_limit=2)
    pts = np.asarray(off.coords if isinstance(off, LineString) else [], np.float64)
    return pts if len(pts) >= 2 else center


def _edge_vehicle_lanes(edge: Any) -> list[tuple[np.ndarray, float, str]]:
    """(shape, width, id) of the vehicle lanes of `edge`, right (index 0) to left."""
    return [
        (_shape(ln), float(ln.getWidth()), ln.getID())
        for ln in edge.getLanes()
        if ln.allows(VEHICLE_CLASS)
    ]


def _dividers(net: Any) -> list[MapElement]:
    out: list[MapElement] = []
    normal = [e for e in net.getEdges(withInternal=False) if e.getFunction() == ""]
    by_nodes = {(e.getFromNode().getID(), e.getToNode().getID()): e for e in normal}
    for edge in normal:
        lanes = _edge_vehicle_lanes(edge)
        # Lane dividers: only between lanes that are neighbours by index (a bike lane or
        # sidewalk in between makes them two roads, outlined by the boundary instead).
        idx = [i for i, ln in enumerate(edge.getLanes()) if ln.allows(VEHICLE_CLASS)]
        for k in range(len(lanes) - 1):
            if idx[k + 1] != idx[k] + 1:
                continue
            (a, wa, ia), (b, wb, ib) = lanes[k], lanes[k + 1]
            out.append(MapElement(MapClass.DIVIDER, _border(a, wa, b, wb), False, f"{ia}|{ib}"))
        # Direction divider, once per opposite pair: from the edge with the smaller id.
        opposite = by_nodes.get((edge.getToNode().getID(), edge.getFromNode().getID()))
        if opposite is None or not lanes or opposite.getID() <= edge.getID():
            continue
        other = _edge_vehicle_lanes(opposite)
        if not other:
            continue
        # The innermost lanes (highest index) face each other; which of their borders is
        # shared depends on the driving side, so take the closest pair of borders.
        (a, wa, _), (b, wb, _) = lanes[-1], other[-1]
        mine = [_offset(a, wa / 2), _offset(a, -wa / 2)]
        theirs = [LineString(_offset(b, wb / 2)), LineString(_offset(b, -wb / 2))]
        gaps = [[LineString(m).hausdorff_distance(t) for t in theirs] for m in mine]
        side = int(np.argmin(np.min(gaps, axis=1)))
        if min(gaps[side]) <= _OPPOSITE_TOL:
            pair = f"{edge.getID()}|{opposite.getID()}"
            out.append(MapElement(MapClass.DIVIDER, mine[side], False, pair))
    return [e for e in out if e.length >= _MIN_ELEMENT_LENGTH]


def _crossings(edges: list[Any]) -> list[MapElement]:
    out = []
    for edge in edges:
        if edge.getFunction() != "crossing":
            continue
        for ln in edge.getLanes():
            shape = _shape(ln)
            if polyline_length(shape) < _MIN_ELEMENT_LENGTH:
                continue
            poly = LineString(shape).buffer(ln.getWidth() / 2, cap_style="flat", join_style="mitre")
            if isinstance(poly, Polygon) and not poly.is_empty:
                ring = np.asarray(shapely.orient_polygons(poly).exterior.coords)
                out.append(MapElement(MapClass.PED_CROSSING, ring, True, ln.getID()))
    return out


def _polygon(shape: list[tuple[float, ...]]) -> BaseGeometry | None:
    """A valid polygon from a SUMO outline, or None for degenerate outlines."""
    pts = np.asarray(shape, np.float64)
    if pts.ndim != 2 or len(pts) < 3:
        return None
    poly = shapely.make_valid(Polygon(pts[:, :2]))
    poly = shapely.union_all(
        [g for g in shapely.get_parts(poly) if isinstance(g, Polygon) and g.area > 1e-6]
    )
    return None if poly.is_empty else poly


def _drivable_area(net: Any, vehicle_lanes: list[Any]) -> BaseGeometry:
    """Union of lane polygons and junction shapes less walking areas: (Multi)Polygon."""
    lines = np.array([LineString(_shape(ln)) for ln in vehicle_lanes], dtype=object)
    half = np.array([ln.getWidth() / 2 for ln in vehicle_lanes])
    polys = shapely.buffer(lines, half, cap_style="flat", join_style="round", quad_segs=4)
    parts = list(polys)
    by_id = {ln.getID(): (poly, ln) for ln, poly in zip(vehicle_lanes, polys, strict=True)}
    parts += _gap_fills(net, by_id)
    walking = [
        p
        for e in net.getEdges(withInternal=True)
        if e.getFunction() == "walkingarea"
        for ln in e.getLanes()
        if (p := _polygon(ln.getShape())) is not None
    ]
    walk = shapely.union_all(walking) if walking else None
    for node in net.getNodes():
        poly = _polygon(node.getShape())
        if poly is None:
            continue
        if walk is not None and poly.intersects(walk):
            # Walking-area outlines only roughly follow the junction's: an opening removes the
            # thin slivers of pavement their difference leaves behind.
            poly = poly.difference(walk).buffer(-_SLIVER, join_style="mitre")
            poly = poly.buffer(_SLIVER, join_style="mitre")
        elif _has_pavement(node):
            poly = _kerbed_junction(node, poly, by_id)
        parts.append(poly)
    # Morphological closing with mitre joins: seals the gaps, keeps convex corners in place.
    area = shapely.union_all(parts).buffer(_SEAL, join_style="mitre")
    area = area.buffer(-_SEAL, join_style="mitre")
    return _clean(area)


def _has_pavement(node: Any) -> bool:
    """Whether an edge at `node` has lanes cars may not use (sidewalks, bike lanes): the
    junction's shape then covers their pavement too."""
    edges = [*node.getIncoming(), *node.getOutgoing()]
    return any(
        not ln.allows(VEHICLE_CLASS) for e in edges if e.getFunction() == "" for ln in e.getLanes()
    )


def _kerbed_junction(
    node: Any, poly: BaseGeometry, lanes_by_id: dict[str, tuple[BaseGeometry, Any]]
) -> BaseGeometry:
    """The part of the junction shape `poly` that cars drive on, where no walking area marks
    the pavement: SUMO's junction shape spans the sidewalks too, 1-3 m past the kerb.

    The vehicle lanes through the junction (its internal lanes) and the ends of the lanes at
    it are closed with radius _KERB_CLOSING, which fills the gaps between crossing lanes but
    not the pavement corners (the kerb follows the right-turn lanes, whose radius is larger),
    then cut to the junction shape with holes filled. A junction without internal vehicle
    lanes keeps its shape.
    lanes_by_id: lane id -> (lane polygon, sumolib lane), for the vehicle lanes.
    """
    through = [lanes_by_id[i][0] for i in node.getInternal() if i in lanes_by_id]
    if not through:
        return poly
    ends = [
        lanes_by_id[ln.getID()][0]
        for e in (*node.getIncoming(), *node.getOutgoing())
        for ln in e.getLanes()
        if ln.getID() in lanes_by_id
    ]
    lanes = shapely.union_all([*through, *ends])
    closed = lanes.buffer(_KERB_CLOSING).buffer(-_KERB_CLOSING)
    closed = shapely.union_all(
        [Polygon(p.exterior) for p in shapely.get_parts(closed) if isinstance(p, Polygon)]
    )
    return shapely.intersection(closed, poly)


def _gap_fills(net: Any, lanes_by_id: dict[str, tuple[BaseGeometry, Any]]) -> list[BaseGeometry]:
    """Patches that close the gaps between the neighbouring lanes of one carriageway.

    Old-format nets space 3.2 m lanes 3.3 m apart; the 0.10 m gaps (more or less, after
    rounding) would leave thin holes where a divider belongs. Each pair of lanes that are
    neighbours by index on one edge, and the innermost lanes of opposite edges, whose
    polygons are at most _OPPOSITE_TOL apart (the rule that draws a divider between them)
    get the morphological closing of their two polygons, with a radius of half their gap
    plus _SEAL: it fills the gap and leaves their outer sides in place.
    lanes_by_id: lane id -> (lane polygon, sumolib lane), for the vehicle lanes.
    """
    pairs: list[tuple[str, str]] = []
    normal = [e for e in net.getEdges(withInternal=False) if e.getFunction() == ""]
    by_nodes = {(e.getFromNode().getID(), e.getToNode().getID()): e for e in normal}
    for edge in normal:
        lanes = [
            (i, ln.getID()) for i, ln in enumerate(edge.getLanes()) if ln.getID() in lanes_by_id
        ]
        pairs += [(a, b) for (i, a), (j, b) in itertools.pairwise(lanes) if j == i + 1]
        opposite = by_nodes.get((edge.getToNode().getID(), edge.getFromNode().getID()))
        if lanes and opposite is not None and opposite.getID() > edge.getID():
            other = [ln.getID() for ln in opposite.getLanes() if ln.getID() in lanes_by_id]
            if other:
                pairs.append((lanes[-1][1], other[-1]))
    fills = []
    for a, b in pairs:
        (pa, la), (pb, lb) = lanes_by_id[a], lanes_by_id[b]
        gap = _lane_gap(_shape(la), la.getWidth(), _shape(lb), lb.getWidth())
        if _MIN_GAP < gap <= _OPPOSITE_TOL:
            radius = gap / 2 + _SEAL
            both = shapely.union(pa, pb)
            closed = both.buffer(radius, join_style="mitre").buffer(-radius, join_style="mitre")
            fills.append(closed)
    return fills


def _lane_gap(a: np.ndarray, wa: float, b: np.ndarray, wb: float) -> float:
    """Median gap (metres) between lanes with centrelines `a`, `b` and widths `wa`, `wb`:
    the median distance of each centreline's vertices from the other centreline, less the
    half widths. The median ignores the ends, where a lane of a bent edge sticks out."""
    la, lb = LineString(a), LineString(b)
    dist = np.concatenate(
        [shapely.distance(shapely.points(a), lb), shapely.distance(shapely.points(b), la)]
    )
    return float(np.median(dist)) - (wa + wb) / 2


def _clean(area: BaseGeometry) -> BaseGeometry:
    """Drop sliver holes (small, or thin as a gap between lanes) and collinear vertices;
    orient rings (exterior CCW)."""
    polys = []
    for p in shapely.get_parts(area):
        if not isinstance(p, Polygon) or p.area < _MIN_HOLE_AREA:
            continue
        holes = [h for h in p.interiors if not _is_sliver(Polygon(h))]
        polys.append(Polygon(p.exterior, holes).simplify(0.01))
    if not polys:
        return Polygon()
    geom = polys[0] if len(polys) == 1 else MultiPolygon(polys)
    return shapely.orient_polygons(geom)


def _is_sliver(hole: Polygon) -> bool:
    """Smaller than _MIN_HOLE_AREA, or thinner than _OPPOSITE_TOL on average: a strip of
    width w and length L has 2 * area / perimeter = w * L / (L + w), about w."""
    return hole.area < _MIN_HOLE_AREA or 2 * hole.area / hole.length < _OPPOSITE_TOL


def _boundaries(area: BaseGeometry) -> list[MapElement]:
    out = []
    for i, poly in enumerate(shapely.get_parts(area)):
        rings = [poly.exterior, *poly.interiors]
        for j, ring in enumerate(rings):
            pts = np.asarray(ring.coords, np.float64)
            if len(pts) >= 4:
                out.append(MapElement(MapClass.BOUNDARY, pts, True, f"boundary_{i}_{j}"))
    return out


__all__ = ["VEHICLE_CLASS", "read_net"]
