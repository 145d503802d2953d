"""SUMO plain XML, as netconvert reads it: the nodes, edges, roundabouts, lane connections,
forbidden turns and pedestrian crossings a road is written as (frozen value types, metres,
world frame).

The block grammar (`simbench.roads.blocks`) produces these pieces; `simbench.roads.procedural`
writes them to .nod/.edg/.con.xml (`write_plain_xml`) and runs netconvert.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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


__all__ = [
    "CROSSING_WIDTH",
    "Connection",
    "Crossing",
    "Forbidden",
    "PlainEdge",
    "PlainNode",
    "Roundabout",
]
