"""SUMO plain XML, as netconvert reads it: the nodes, edges, roundabouts, lane connections,
forbidden turns and pedestrian crossings a road is written as (frozen value types, metres,
world frame), and `write_plain_xml`, which writes a network of them to .nod/.edg/.con.xml.

The block grammar (`simbench.roads.blocks`) produces these pieces; `simbench.roads.procedural`
writes them and runs netconvert.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from simbench.io import atomic_write_bytes

if TYPE_CHECKING:  # blocks builds on these types; the network type is only named here
    from simbench.roads.blocks import PlainNetwork

CROSSING_WIDTH = 4.0  # metres, a pedestrian crossing's default width


@dataclass(frozen=True)
class PlainNode:
    """A SUMO plain-XML node; x, y in metres, world frame; kind is its SUMO node type."""

    id: str
    x: float
    y: float
    kind: str = "priority"


@dataclass(frozen=True)
class PlainEdge:
    """A SUMO plain-XML edge.

    shape: (P, 2) float64, metres, world frame, from the `src` node to the `dst` node.
    spread: SUMO spreadType, "right" (lanes right of the shape) or "center".
    sidewalk: sidewalk width in metres, 0 for none.
    """

    id: str
    src: str
    dst: str
    shape: np.ndarray
    lanes: int
    width: float
    speed: float
    spread: str = "right"
    sidewalk: float = 0.0


@dataclass(frozen=True)
class Crossing:
    """A pedestrian crossing at `node` over the two edges of one arm."""

    node: str
    edges: tuple[str, str]
    width: float = CROSSING_WIDTH


@dataclass(frozen=True)
class Connection:
    """An explicit lane-to-lane connection; SUMO lane indices (from the right, 0, where a
    sidewalk is lane 0)."""

    src: str
    dst: str
    src_lane: int
    dst_lane: int


@dataclass(frozen=True)
class Forbidden:
    """A connection netconvert would guess but the road does not have: `src` -> `dst`."""

    src: str
    dst: str


@dataclass(frozen=True)
class Roundabout:
    """A SUMO roundabout: its ring nodes and ring edges, in driving order."""

    nodes: tuple[str, ...]
    edges: tuple[str, ...]


def _fmt(points: np.ndarray) -> str:
    return " ".join(f"{x:.3f},{y:.3f}" for x, y in points)


def write_plain_xml(network: PlainNetwork, workdir: Path, stem: str) -> dict[str, Path]:
    """Write `stem`.nod.xml, .edg.xml and (for lane connections, forbidden turns and
    crossings) .con.xml into `workdir`.

    Returns {"node-files": path, "edge-files": path[, "connection-files": path]}.
    """
    nodes = [
        f'    <node id="{n.id}" x="{n.x:.3f}" y="{n.y:.3f}" type="{n.kind}"/>'
        for n in network.nodes
    ]
    edges = []
    for e in network.edges:
        sidewalk = f' sidewalkWidth="{e.sidewalk:.2f}"' if e.sidewalk > 0 else ""
        edges.append(
            f'    <edge id="{e.id}" from="{e.src}" to="{e.dst}" numLanes="{e.lanes}" '
            f'width="{e.width:.3f}" speed="{e.speed:.2f}" spreadType="{e.spread}"{sidewalk} '
            f'shape="{_fmt(e.shape)}"/>'
        )
    for r in network.roundabouts:
        edges.append(f'    <roundabout nodes="{" ".join(r.nodes)}" edges="{" ".join(r.edges)}"/>')
    files = {
        "node-files": (workdir / f"{stem}.nod.xml", "nodes", nodes),
        "edge-files": (workdir / f"{stem}.edg.xml", "edges", edges),
    }
    connections = [
        f'    <connection from="{c.src}" to="{c.dst}" fromLane="{c.src_lane}" '
        f'toLane="{c.dst_lane}"/>'
        for c in network.connections
    ]
    connections += [f'    <delete from="{f.src}" to="{f.dst}"/>' for f in network.forbidden]
    connections += [
        f'    <crossing node="{c.node}" edges="{" ".join(c.edges)}" priority="true" '
        f'width="{c.width:.2f}"/>'
        for c in network.crossings
    ]
    if connections:
        files["connection-files"] = (workdir / f"{stem}.con.xml", "connections", connections)
    out = {}
    for option, (path, root, lines) in files.items():
        text = "\n".join(['<?xml version="1.0" encoding="UTF-8"?>', f"<{root}>", *lines])
        atomic_write_bytes(path, f"{text}\n</{root}>\n".encode())
        out[option] = path
    return out


__all__ = [
    "CROSSING_WIDTH",
    "Connection",
    "Crossing",
    "Forbidden",
    "PlainEdge",
    "PlainNode",
    "Roundabout",
    "write_plain_xml",
]
