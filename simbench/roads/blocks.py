"""The block grammar of the `procedural` road source, in the spirit of MetaDrive's PG maps.

A map grows from one open *socket* (a node, a position and an outward heading) at the origin.
Each block attaches to an open socket, lays out SUMO plain nodes and edges in the socket's
frame (u forward, v left, metres), and opens new sockets at its exits. A block whose footprint
overlaps the road already placed is rejected and a new one is drawn.

Roads are two-way: an edge and its reverse share one reference line, each direction's lanes
lying to its right (SUMO's default spread), so the reference line is the direction divider.
Ramps and roundabout rings are one-way. With crossings on, every edge has a sidewalk on its
right (SUMO builds crossings only between sidewalks; sidewalks on all edges keep the junctions
at block joints zero-length and the pedestrian topology of ramp junctions valid), and the arms
of intersections and roundabouts get pedestrian crossings.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon
from shapely.geometry.base import BaseGeometry

from simbench.errors import SimbenchError
from simbench.roads.plain_xml import (
    Connection,
    Crossing,
    Forbidden,
    PlainEdge,
    PlainNode,
    Roundabout,
)

BLOCK_TYPES: tuple[str, ...] = (
    "straight",
    "curve",
    "s_curve",
    "t_intersection",
    "x_intersection",
    "roundabout",
    "on_ramp",
    "off_ramp",
)
# Block types whose junctions get pedestrian crossings.
CROSSING_BLOCKS: frozenset[str] = frozenset({"t_intersection", "x_intersection", "roundabout"})

# Attempts to place one block (new socket, type and parameters each time) before giving up.
MAX_TRIES = 60
# Clear space kept between the carriageways of different blocks, metres.
MARGIN = 2.5
# Overlap area (m²) tolerated between a new block and the road already placed.
OVERLAP_TOL = 0.5
# Road length between an intersection's junction node and its arm ends, beyond the junction's
# own extent (metres): room for the crossing and the stop line.
ARM_EXTRA = 25.0
# Largest chord of sampled arcs, and the length of their first and last chords, metres.
ARC_STEP = 2.0
END_CHORD = 0.3
SIDEWALK_WIDTH = 2.0
RAMP_ANGLE = math.radians(20.0)
# Length of the road after an acceleration lane ends / before a deceleration lane opens, m.
TAPER = 30.0


@dataclass(frozen=True)
class Grammar:
    """What every block of one map shares.

    lanes: lanes per direction; lane_width: metres; speed: speed limit, m/s.
    crossings: pedestrian crossings on intersection and roundabout arms, and sidewalks.
    straight_length, curve_radius, roundabout_radius, ramp_length: (min, max), metres.
    curve_angle: (min, max), radians, turned by a curve block and by each half of an S-curve.
    """

    lanes: int
    lane_width: float
    speed: float
    crossings: bool
    straight_length: tuple[float, float]
    curve_radius: tuple[float, float]
    curve_angle: tuple[float, float]
    roundabout_radius: tuple[float, float]
    ramp_length: tuple[float, float]

    @property
    def half_width(self) -> float:
        """Half width of a two-way road without sidewalks, metres."""
        return self.lanes * self.lane_width


@dataclass(frozen=True)
class Socket:
    """An open road end: `node` at `xy` (metres, world frame) with outward `heading` (rad)."""

    node: str
    xy: tuple[float, float]
    heading: float


@dataclass
class Block:
    """One placed (or candidate) block: its SUMO pieces, footprint and new sockets."""

    kind: str
    index: int
    nodes: list[PlainNode] = field(default_factory=list)
    edges: list[PlainEdge] = field(default_factory=list)
    crossings: list[Crossing] = field(default_factory=list)
    roundabouts: list[Roundabout] = field(default_factory=list)
    connections: list[Connection] = field(default_factory=list)
    forbidden: list[Forbidden] = field(default_factory=list)
    exits: list[Socket] = field(default_factory=list)
    footprint_parts: list[BaseGeometry] = field(default_factory=list)

    def footprint(self) -> BaseGeometry:
        """Road area plus `MARGIN`, metres, world frame (shapely geometry)."""
        return shapely.union_all(self.footprint_parts)


@dataclass(frozen=True)
class PlainNetwork:
    """All blocks of a map, ready to be written as SUMO plain XML."""

    blocks: tuple[Block, ...]
    origin: PlainNode

    @property
    def nodes(self) -> list[PlainNode]:
        return [self.origin, *(n for b in self.blocks for n in b.nodes)]

    @property
    def edges(self) -> list[PlainEdge]:
        return [e for b in self.blocks for e in b.edges]

    @property
    def crossings(self) -> list[Crossing]:
        return [c for b in self.blocks for c in b.crossings]

    @property
    def roundabouts(self) -> list[Roundabout]:
        return [r for b in self.blocks for r in b.roundabouts]

    @property
    def connections(self) -> list[Connection]:
        return [c for b in self.blocks for c in b.connections]

    @property
    def forbidden(self) -> list[Forbidden]:
        return [f for b in self.blocks for f in b.forbidden]


def _arc(pose: tuple[float, float, float], radius: float, angle: float, side: int):
    """Points (K, 2) of a circular arc starting at `pose` = (u, v, heading), turning by
    `angle` radians to the left (side=+1) or right (side=-1); and the end pose."""
    u, v, h = pose
    k = max(2, math.ceil(radius * angle / ARC_STEP)) + 1
    # Short first and last chords: SUMO squares lane ends off perpendicular to the end
    # segment, which then follows the tangent, so that joints with the next block match.
    tip = min(END_CHORD / radius, angle / (2 * k))
    phi = np.concatenate([[0.0, tip], np.linspace(0.0, angle, k)[1:-1], [angle - tip, angle]])
    cu, cv = u - side * radius * math.sin(h), v + side * radius * math.cos(h)
    a = h - side * math.pi / 2 + side * phi
    pts = np.stack([cu + radius * np.cos(a), cv + radius * np.sin(a)], axis=1)
    pts[0] = (u, v)
    return pts, (float(pts[-1, 0]), float(pts[-1, 1]), h + side * angle)


def _hermite(p0, t0, p1, t1, step: float = ARC_STEP) -> np.ndarray:
    """Cubic Hermite curve (K, 2) from point p0 with tangent t0 to p1 with tangent t1."""
    p0, t0, p1, t1 = (np.asarray(x, np.float64) for x in (p0, t0, p1, t1))
    k = max(2, math.ceil(np.linalg.norm(p1 - p0) / step)) + 1
    s = np.linspace(0.0, 1.0, k)[:, None]
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    return h00 * p0 + h10 * t0 + h01 * p1 + h11 * t1


class _Builder:
    """Lays out one block in the frame of its socket: local (u, v) -> world (x, y)."""

    def __init__(self, kind: str, index: int, socket: Socket, g: Grammar) -> None:
        self.block = Block(kind, index)
        self.socket = socket
        self.g = g
        self.sidewalk = SIDEWALK_WIDTH if g.crossings else 0.0
        c, s = math.cos(socket.heading), math.sin(socket.heading)
        self._rot = np.array([[c, -s], [s, c]])
        self._origin = np.asarray(socket.xy, np.float64)
        self._edges = 0

    def world(self, local: np.ndarray) -> np.ndarray:
        return np.asarray(local, np.float64) @ self._rot.T + self._origin

    def node(self, u: float, v: float, kind: str = "priority") -> str:
        x, y = self.world(np.array([u, v]))
        node_id = f"b{self.block.index}n{len(self.block.nodes)}"
        self.block.nodes.append(PlainNode(node_id, float(x), float(y), kind))
        return node_id

    def _edge_id(self) -> str:
        self._edges += 1
        return f"b{self.block.index}e{self._edges - 1}"

    def road(
        self,
        src: str,
        dst: str,
        local_shape: np.ndarray,
        forward_lanes: int | None = None,
    ) -> tuple[str, str]:
        """A two-way road src -> dst along `local_shape` (K, 2); returns (forward, reverse)
        edge ids. `forward_lanes` > lanes adds acceleration / deceleration lanes on the right
        of the forward direction."""
        g = self.g
        shape = self.world(local_shape)
        fwd = forward_lanes or g.lanes
        edge_id = self._edge_id()
        b = self.block
        b.edges.append(
            PlainEdge(edge_id, src, dst, shape, fwd, g.lane_width, g.speed, "right", self.sidewalk)
        )
        b.edges.append(
            PlainEdge(
                f"-{edge_id}",
                dst,
                src,
                shape[::-1].copy(),
                g.lanes,
                g.lane_width,
                g.speed,
                "right",
                self.sidewalk,
            )
        )
        half = max(fwd, g.lanes) * g.lane_width + self.sidewalk + MARGIN
        b.footprint_parts.append(LineString(shape).buffer(half, cap_style="flat"))
        return edge_id, f"-{edge_id}"

    def oneway(
        self,
        src: str,
        dst: str,
        local_shape: np.ndarray,
        lanes: int,
        spread: str = "right",
    ) -> str:
        """A one-way edge src -> dst along `local_shape` (K, 2); returns its id."""
        g = self.g
        shape = self.world(local_shape)
        sw = self.sidewalk
        edge_id = self._edge_id()
        self.block.edges.append(
            PlainEdge(edge_id, src, dst, shape, lanes, g.lane_width, g.speed, spread, sw)
        )
        reach = (lanes * g.lane_width + sw) / (2 if spread == "center" else 1) + MARGIN
        self.block.footprint_parts.append(LineString(shape).buffer(reach, cap_style="flat"))
        return edge_id

    def disc(self, u: float, v: float, radius: float) -> None:
        x, y = self.world(np.array([u, v]))
        self.block.footprint_parts.append(Point(x, y).buffer(radius))

    def exit(self, node: str, u: float, v: float, heading: float) -> None:
        x, y = self.world(np.array([u, v]))
        self.block.exits.append(
            Socket(
                node, (float(x), float(y)), math.remainder(self.socket.heading + heading, math.tau)
            )
        )

    def connect(self, src: str, dst: str, src_lane: int, dst_lane: int) -> None:
        """Connect vehicle lane `src_lane` of `src` to `dst_lane` of `dst` (0 = rightmost
        vehicle lane; a sidewalk shifts the SUMO index by one)."""
        walk = {e.id: int(e.sidewalk > 0) for e in self.block.edges}
        self.block.connections.append(
            Connection(src, dst, src_lane + walk[src], dst_lane + walk[dst])
        )

    def crossing(self, node: str, edges: tuple[str, str]) -> None:
        if self.sidewalk > 0 and self.block.kind in CROSSING_BLOCKS:
            self.block.crossings.append(Crossing(node, edges))


def _uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    return float(rng.uniform(bounds[0], bounds[1]))


def _side(rng: np.random.Generator) -> int:
    return 1 if rng.random() < 0.5 else -1


def _min_radius(g: Grammar) -> float:
    # A curve tighter than the road's half width would fold its inner edge over itself.
    return g.half_width + 5.0


def _straight(b: _Builder, rng: np.random.Generator) -> None:
    length = _uniform(rng, b.g.straight_length)
    end = b.node(length, 0.0)
    b.road(b.socket.node, end, np.array([[0.0, 0.0], [length, 0.0]]))
    b.exit(end, length, 0.0, 0.0)


def _curve(b: _Builder, rng: np.random.Generator) -> None:
    radius = max(_uniform(rng, b.g.curve_radius), _min_radius(b.g))
    angle = _uniform(rng, b.g.curve_angle)
    pts, (u, v, h) = _arc((0.0, 0.0, 0.0), radius, angle, _side(rng))
    end = b.node(u, v)
    b.road(b.socket.node, end, pts)
    b.exit(end, u, v, h)


def _s_curve(b: _Builder, rng: np.random.Generator) -> None:
    radius = max(_uniform(rng, b.g.curve_radius), _min_radius(b.g))
    angle = _uniform(rng, b.g.curve_angle)
    side = _side(rng)
    first, pose = _arc((0.0, 0.0, 0.0), radius, angle, side)
    second, (u, v, h) = _arc(pose, radius, angle, -side)
    end = b.node(u, v)
    b.road(b.socket.node, end, np.vstack([first, second[1:]]))
    b.exit(end, u, v, h)


def _junction_reach(b: _Builder) -> float:
    """Distance from a junction node to where its arms are plain road again, metres."""
    return b.g.half_width + b.sidewalk + ARM_EXTRA


def _intersection(b: _Builder, arms: tuple[float, ...]) -> None:
    """A junction at distance `reach` ahead of the socket with exit arms at local headings
    `arms` (radians); crossings over every arm."""
    reach = _junction_reach(b)
    centre = b.node(reach, 0.0)
    b.disc(reach, 0.0, b.g.half_width + b.sidewalk + MARGIN)
    entry = b.road(b.socket.node, centre, np.array([[0.0, 0.0], [reach, 0.0]]))
    b.crossing(centre, entry)
    for heading in arms:
        u = reach + reach * math.cos(heading)
        v = reach * math.sin(heading)
        end = b.node(u, v)
        arm = b.road(centre, end, np.array([[reach, 0.0], [u, v]]))
        b.crossing(centre, arm)
        b.exit(end, u, v, heading)


def _t_intersection(b: _Builder, rng: np.random.Generator) -> None:
    # Arriving on the stem (left + right) or on one of the through arms.
    layouts = ((math.pi / 2, -math.pi / 2), (0.0, math.pi / 2), (0.0, -math.pi / 2))
    _intersection(b, layouts[int(rng.integers(len(layouts)))])


def _x_intersection(b: _Builder, rng: np.random.Generator) -> None:
    _intersection(b, (math.pi / 2, 0.0, -math.pi / 2))


def _roundabout(b: _Builder, rng: np.random.Generator) -> None:
    """A counter-clockwise ring (right-hand traffic) with four two-way arms, 90° apart."""
    g = b.g
    ring_lanes = min(g.lanes, 2)
    # Half the length of ring that the junction of one arm takes, metres.
    junction_half = g.half_width + b.sidewalk + 4.0
    # Large enough for a central island and for the junctions of neighbouring arms (a quarter
    # circle apart) to leave 10 m of plain ring between them.
    radius = max(
        _uniform(rng, g.roundabout_radius),
        ring_lanes * g.lane_width / 2 + 8.0,
        (2 * junction_half + 10.0) * 2 / math.pi,
    )
    reach = _junction_reach(b)
    cu = reach + radius
    b.disc(cu, 0.0, radius + ring_lanes * g.lane_width / 2 + b.sidewalk + MARGIN)
    # Ring nodes in driving order, starting at the entry (angle pi around the centre).
    angles = [math.pi, 1.5 * math.pi, 2.0 * math.pi, 2.5 * math.pi]
    ring = [b.node(cu + radius * math.cos(a), radius * math.sin(a)) for a in angles]
    ring_edges = []
    # The ring's sidewalk (lane 0, outermost) would pull its centred lanes inwards: widen the
    # shape by half the sidewalk so the vehicle lanes stay centred on `radius`.
    shape_radius = radius + b.sidewalk / 2
    for i, a in enumerate(angles):
        phi = np.linspace(a, a + math.pi / 2, max(8, math.ceil(radius * math.pi / 2 / ARC_STEP)))
        pts = np.stack([cu + shape_radius * np.cos(phi), shape_radius * np.sin(phi)], axis=1)
        ring_edges.append(b.oneway(ring[i], ring[(i + 1) % 4], pts, ring_lanes, "center"))
    b.block.roundabouts.append(Roundabout(tuple(ring), tuple(ring_edges)))
    entry = b.road(b.socket.node, ring[0], np.array([[0.0, 0.0], [reach, 0.0]]))
    b.crossing(ring[0], entry)
    for node, a in zip(ring[1:], angles[1:]):
        start = np.array([cu + radius * math.cos(a), radius * math.sin(a)])
        end_uv = start + reach * np.array([math.cos(a), math.sin(a)])
        end = b.node(*end_uv)
        arm = b.road(node, end, np.stack([start, end_uv]))
        b.crossing(node, arm)
        b.exit(end, *end_uv, a)


def _ramp_geometry(b: _Builder, rng: np.random.Generator) -> tuple[float, float]:
    """(ramp length, lateral distance of the ramp's far end from the road edge), metres.

    The ramp is a cubic Hermite curve, tangent to the road at the road end and at
    `RAMP_ANGLE` to it at the far end; 0.6 of the straight-line offset keeps it free of
    S-bends."""
    length = _uniform(rng, b.g.ramp_length)
    return length, length * math.sin(RAMP_ANGLE) * 0.6


def _shift_lanes(b: _Builder, src: str, dst: str, shift: int) -> None:
    """Connect the through lanes of `src` to `dst`, lane i to lane i + shift (one of the two
    has the extra lane on its right)."""
    for i in range(b.g.lanes):
        src_lane, dst_lane = (i, i + shift) if shift >= 0 else (i - shift, i)
        b.connect(src, dst, src_lane, dst_lane)


def _on_ramp(b: _Builder, rng: np.random.Generator) -> None:
    """A one-way ramp merging from the right into an acceleration lane, which then ends."""
    g = b.g
    ramp_len, offset = _ramp_geometry(b, rng)
    lead = 10.0  # keeps the ramp's far end clear of the block before
    accel = _uniform(rng, g.straight_length)
    u_merge, u_drop = lead + ramp_len, lead + ramp_len + accel
    u_end = u_drop + TAPER
    merge, drop, end = b.node(u_merge, 0.0), b.node(u_drop, 0.0), b.node(u_end, 0.0)
    ramp_start = b.node(lead, -(g.half_width + offset))
    into, _ = b.road(b.socket.node, merge, np.array([[0.0, 0.0], [u_merge, 0.0]]))
    wide, _ = b.road(
        merge, drop, np.array([[u_merge, 0.0], [u_drop, 0.0]]), forward_lanes=g.lanes + 1
    )
    out, _ = b.road(drop, end, np.array([[u_drop, 0.0], [u_end, 0.0]]))
    heading = np.array([math.cos(RAMP_ANGLE), math.sin(RAMP_ANGLE)]) * ramp_len
    shape = _hermite(
        (lead, -(g.half_width + offset)), heading, (u_merge, -g.half_width), (ramp_len, 0.0)
    )
    ramp = b.oneway(ramp_start, merge, shape, 1)
    # Explicit lanes: netconvert would otherwise end the leftmost lane instead of the
    # acceleration lane, and let the ramp turn left across the median (an edge with explicit
    # connections gets no guessed ones).
    _shift_lanes(b, into, wide, 1)
    b.connect(ramp, wide, 0, 0)
    _shift_lanes(b, wide, out, -1)
    b.connect(wide, out, 0, 0)
    b.exit(end, u_end, 0.0, 0.0)


def _off_ramp(b: _Builder, rng: np.random.Generator) -> None:
    """A deceleration lane on the right that leaves as a one-way ramp."""
    g = b.g
    ramp_len, offset = _ramp_geometry(b, rng)
    decel = _uniform(rng, g.straight_length)
    u_add, u_split = TAPER, TAPER + decel
    u_end = u_split + ramp_len + 10.0
    add, split, end = b.node(u_add, 0.0), b.node(u_split, 0.0), b.node(u_end, 0.0)
    ramp_end = b.node(u_split + ramp_len, -(g.half_width + offset))
    into, _ = b.road(b.socket.node, add, np.array([[0.0, 0.0], [u_add, 0.0]]))
    wide, _ = b.road(
        add, split, np.array([[u_add, 0.0], [u_split, 0.0]]), forward_lanes=g.lanes + 1
    )
    out, after = b.road(split, end, np.array([[u_split, 0.0], [u_end, 0.0]]))
    heading = np.array([math.cos(RAMP_ANGLE), -math.sin(RAMP_ANGLE)]) * ramp_len
    shape = _hermite(
        (u_split, -g.half_width),
        (ramp_len, 0.0),
        (u_split + ramp_len, -(g.half_width + offset)),
        heading,
    )
    ramp = b.oneway(split, ramp_end, shape, 1)
    # Explicit lanes: the deceleration lane opens on the right and only it leads to the ramp;
    # no left turn from the opposite carriageway across the median onto the ramp.
    _shift_lanes(b, into, wide, 1)
    b.connect(into, wide, 0, 0)
    _shift_lanes(b, wide, out, -1)
    b.connect(wide, ramp, 0, 0)
    b.block.forbidden.append(Forbidden(after, ramp))
    b.exit(end, u_end, 0.0, 0.0)


BUILDERS: dict[str, Callable[[_Builder, np.random.Generator], None]] = {
    "straight": _straight,
    "curve": _curve,
    "s_curve": _s_curve,
    "t_intersection": _t_intersection,
    "x_intersection": _x_intersection,
    "roundabout": _roundabout,
    "on_ramp": _on_ramp,
    "off_ramp": _off_ramp,
}


def grow(
    grammar: Grammar, block_types: tuple[str, ...], num_blocks: int, rng: np.random.Generator
) -> PlainNetwork:
    """Place `num_blocks` blocks drawn from `block_types`, each on an open socket.

    The socket is drawn from the previous block's exits first (the map grows as a chain) and
    from all open sockets when those keep failing. A candidate whose footprint overlaps the
    road placed so far is rejected; after `MAX_TRIES` rejections in a row the map cannot
    grow and `SimbenchError` is raised.
    """
    origin = PlainNode("n0", 0.0, 0.0)
    sockets = [Socket("n0", (0.0, 0.0), 0.0)]
    placed: list[Block] = []
    road: BaseGeometry = Polygon()
    for index in range(num_blocks):
        recent = [s for s in sockets if placed and s in placed[-1].exits] or sockets
        for attempt in range(MAX_TRIES):
            pool = recent if attempt < MAX_TRIES // 3 else sockets
            socket = pool[int(rng.integers(len(pool)))]
            kind = block_types[int(rng.integers(len(block_types)))]
            builder = _Builder(kind, index, socket, grammar)
            BUILDERS[kind](builder, rng)
            footprint = builder.block.footprint()
            # The new block meets its parent at the socket: ignore the seam there.
            seam = Point(socket.xy).buffer(grammar.half_width + SIDEWALK_WIDTH + MARGIN + 1.0)
            if footprint.intersection(road).difference(seam).area <= OVERLAP_TOL:
                placed.append(builder.block)
                sockets.remove(socket)
                sockets.extend(builder.block.exits)
                road = shapely.union(road, footprint)
                break
        else:
            raise SimbenchError(
                f"procedural road: could not place block {index + 1} of {num_blocks} without "
                f"overlap after {MAX_TRIES} tries; lower num_blocks or the length ranges"
            )
    return PlainNetwork(tuple(placed), origin)


__all__ = [
    "BLOCK_TYPES",
    "CROSSING_BLOCKS",
    "Block",
    "Grammar",
    "PlainNetwork",
    "Socket",
    "grow",
]
