"""The ego's navigation route: a lane sequence on the ground-truth lane graph, and the coarse
waypoint ahead on it that the observation carries (like a sat-nav's next waypoint).

Only the waypoint reaches the planner, not the route's geometry: it says which branch to
take at a junction, while the lane itself must still come from the estimated map. Routes
avoid dead ends where the graph allows: every lane's *reach* (the longest drive from its start
before a dead end, capped at `REACH_CAP_M`) is computed once per road by relaxation over the
successor lists, and each branch takes a successor of maximal reach (ties broken by the rng).

Routes never take a turnaround (a U-turn connection, SUMO's ``dir="t"``, from the backend's
`NetworkLinks`): the ego's bicycle model cannot make the tight turn, and city cut-outs end in
them. Where another successor exists it is taken; a lane whose only continuations are
turnarounds is a dead end, the end of the road (`RoadContext` agrees).
"""

from __future__ import annotations

import numpy as np

from simbench.env.backends.signals import Link, NetworkLinks, route_signals
from simbench.geometry import project_on_polyline
from simbench.roads.types import RoadMap

REACH_CAP_M = 2000.0
WAYPOINT_AHEAD_M = 25.0


class RouteGraph:
    """Lane lengths, successors and reach of a road map's lane graph (lanes by index)."""

    def __init__(self, road_map: RoadMap, turnarounds: frozenset[Link] = frozenset()) -> None:
        lanes = road_map.lane_graph.lanes
        index = {ln.id: i for i, ln in enumerate(lanes)}
        self.lanes = lanes
        self.length = np.array([ln.length for ln in lanes])
        self.successors = [
            np.array([index[s] for s in ln.successors if (ln.id, s) not in turnarounds], np.int64)
            for ln in lanes
        ]
        width = max((len(s) for s in self.successors), default=0)
        succ = np.full((len(lanes), max(width, 1)), -1, np.int64)
        for i, s in enumerate(self.successors):
            succ[i, : len(s)] = s
        reach = self.length.copy()
        for _ in range(len(lanes) + 1):  # longest simple paths are at most |lanes| long
            nxt = np.where(succ >= 0, reach[np.maximum(succ, 0)], 0.0).max(1)
            new = np.minimum(self.length + nxt, REACH_CAP_M)
            if np.allclose(new, reach):
                break
            reach = new
        self.reach = reach

    def plan(self, lane: int, rng: np.random.Generator, length: float) -> list[int]:
        """Lanes from `lane` on, at least `length` metres long where the graph allows."""
        route = [lane]
        total = float(self.length[lane])
        while total < length:
            succ = self.successors[route[-1]]
            if len(succ) == 0:
                break
            best = succ[self.reach[succ] >= self.reach[succ].max() - 1e-6]
            route.append(int(best[rng.integers(len(best))]) if len(best) > 1 else int(best[0]))
            total += float(self.length[route[-1]])
        return route


class Route:
    """A planned lane sequence as one world polyline; `waypoint` gives the point ahead, and
    `signals` the traffic-light controlled connections on it."""

    def __init__(
        self, graph: RouteGraph, lanes: list[int], links: NetworkLinks | None = None
    ) -> None:
        self.lanes = lanes
        pts = np.concatenate([graph.lanes[i].centerline for i in lanes])
        keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6])
        self.points = pts[keep]
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        self.signals = route_signals(
            [graph.lanes[i].id for i in lanes],
            [graph.lanes[i].centerline[-1] for i in lanes],
            [float(graph.length[i]) for i in lanes],
            links or NetworkLinks(),
        )

    def locate(self, xy: np.ndarray) -> tuple[float, float]:
        """The arclength (m) of the projection of `xy` (2,) on the route, and the distance of
        `xy` from the route (m)."""
        proj = project_on_polyline(self.points, xy, self.s)
        return float(proj.s), float(proj.distance)

    def waypoint(self, xy: np.ndarray, ahead: float = WAYPOINT_AHEAD_M) -> tuple[np.ndarray, float]:
        """The world point (2,) `ahead` metres along the route past the projection of `xy`
        (2,), and the distance of `xy` from the route (m)."""
        s, dist = self.locate(xy)
        target = s + ahead
        d = np.diff(self.points, axis=0)
        dd = np.maximum((d * d).sum(1), 1e-12)
        if target <= self.s[-1]:
            x = np.interp(target, self.s, self.points[:, 0])
            y = np.interp(target, self.s, self.points[:, 1])
            return np.array([x, y]), dist
        tail = d[-1] / np.sqrt(dd[-1])
        return self.points[-1] + (target - self.s[-1]) * tail, dist


__all__ = ["REACH_CAP_M", "WAYPOINT_AHEAD_M", "Route", "RouteGraph"]
