"""A small deterministic road map made directly from `MapElement`s, for exercising the
corruptor and raster (tests, benchmarks, plots) without a road source.

A straight main road along world x with junctions every `spacing` metres, each crossed by a
straight road along y: lane boundaries and dividers broken at the junctions, straight
centerlines, right- and left-turn connectors and corner boundary arcs (quarter circles), and
a pedestrian crossing (closed rectangle) on every arm. A 60 m × 30 m patch centred on a
junction holds about 45 elements.
"""

from __future__ import annotations

import numpy as np
from shapely.geometry import box
from shapely.ops import unary_union

from simbench.roads.types import LaneGraph, MapClass, MapElement, RoadMap


def _rot90(points: np.ndarray, centre: np.ndarray, quarter_turns: int) -> np.ndarray:
    a = 0.5 * np.pi * quarter_turns
    c, s = np.cos(a), np.sin(a)
    return (points - centre) @ np.array([[c, s], [-s, c]]) + centre


def _arc(centre: np.ndarray, radius: float, a0: float, a1: float, n: int = 12) -> np.ndarray:
    a = np.linspace(a0, a1, n)
    return centre + radius * np.stack([np.cos(a), np.sin(a)], -1)


def grid_road_map(
    num_junctions: int = 3,
    spacing: float = 100.0,
    lanes: int = 2,
    lane_width: float = 3.5,
    arm_length: float = 60.0,
) -> RoadMap:
    """The map described in the module docstring; junction j is centred at (j·spacing, 0).

    lanes: lanes per direction. Dimensions in metres.
    """
    hw = lanes * lane_width  # half width of a road
    edge = hw + 5.0  # where lines stop before a junction centre
    x_lo, x_hi = -spacing, num_junctions * spacing
    centres = [np.array([j * spacing, 0.0]) for j in range(num_junctions)]
    els: list[MapElement] = []

    def add(cls: MapClass, pts: np.ndarray, name: str, closed: bool = False) -> None:
        els.append(MapElement(cls, np.asarray(pts, np.float64), closed, name))

    offsets_div = [k * lane_width for k in range(-(lanes - 1), lanes)]
    offsets_ctr = [(i + 0.5) * lane_width for i in range(lanes)]

    # Main road: lines broken at each junction; centerlines run through.
    cuts = [x_lo] + [v for c in centres for v in (c[0] - edge, c[0] + edge)] + [x_hi]
    for piece, (a, b) in enumerate(zip(cuts[::2], cuts[1::2])):
        for y in (-hw, hw):
            add(MapClass.BOUNDARY, [[a, y], [b, y]], f"main_bnd_{piece}_{y:+.1f}")
        for y in offsets_div:
            add(MapClass.DIVIDER, [[a, y], [b, y]], f"main_div_{piece}_{y:+.1f}")
    for y in offsets_ctr:
        add(MapClass.CENTERLINE, [[x_lo, -y], [x_hi, -y]], f"main_ctr_east_{y:.2f}")
        add(MapClass.CENTERLINE, [[x_hi, y], [x_lo, y]], f"main_ctr_west_{y:.2f}")

    for j, c in enumerate(centres):
        cx = c[0]
        for sign in (-1.0, 1.0):  # the two arms of the cross road
            a, b = sign * edge, sign * arm_length
            for x in (-hw, hw):
                add(MapClass.BOUNDARY, [[cx + x, a], [cx + x, b]], f"j{j}_bnd_{sign:+.0f}_{x:+.1f}")
            for x in offsets_div:
                add(MapClass.DIVIDER, [[cx + x, a], [cx + x, b]], f"j{j}_div_{sign:+.0f}_{x:+.1f}")
        for x in offsets_ctr:
            add(MapClass.CENTERLINE, [[cx + x, -arm_length], [cx + x, arm_length]], f"j{j}_n{x}")
            add(MapClass.CENTERLINE, [[cx - x, arm_length], [cx - x, -arm_length]], f"j{j}_s{x}")
        half_lane = 0.5 * lane_width
        # The approach from the west (heading +x on y = -half_lane), rotated to all four arms.
        right = _arc(np.array([cx - edge, -edge]), edge - half_lane, 0.5 * np.pi, 0.0)
        left = _arc(np.array([cx - edge, edge]), edge + half_lane, -0.5 * np.pi, 0.0)
        corner = _arc(np.array([cx + edge, edge]), edge - hw, -0.5 * np.pi, -np.pi)
        ped = np.array([[hw + 0.5, -hw], [hw + 4.5, -hw], [hw + 4.5, hw], [hw + 0.5, hw]])
        for q in range(4):
            add(MapClass.CENTERLINE, _rot90(right, c, q), f"j{j}_right_{q}")
            add(MapClass.CENTERLINE, _rot90(left, c, q), f"j{j}_left_{q}")
            add(MapClass.BOUNDARY, _rot90(corner, c, q), f"j{j}_corner_{q}")
            add(MapClass.PED_CROSSING, _rot90(ped + c, c, q), f"j{j}_ped_{q}", closed=True)

    roads = [box(x_lo, -hw, x_hi, hw)]
    roads += [box(c[0] - hw, -arm_length, c[0] + hw, arm_length) for c in centres]
    meta = {"num_junctions": num_junctions, "spacing": spacing, "lanes": lanes}
    return RoadMap(tuple(els), LaneGraph(()), unary_union(roads), "perception.demo", meta)
