"""Traffic demand on a SUMO network through libsumo: which vehicles enter, where and when, and
the routes they take — randomTrips-style, from the rng only.

A Poisson process of `insertion_rate` vehicles per second (`add_poisson_demand`), or
`vehicles_per_lane_km` vehicles per km of passenger lane placed at time 0 and replaced as they
arrive (`add_density_demand`); each vehicle joins a random origin and destination edge open to
passenger cars by SUMO's fastest route (`random_route`). `add_long_trip` chains routes into
one vehicle that spans a whole recording. Used by the `sumo` traffic backend
(`simbench.traffic.sumo`) and by the closed-loop env's SUMO backend.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from simbench.config import check_range
from simbench.errors import ConfigError

VEHICLE_CLASS = "passenger"
# Origin/destination draws per vehicle before it is dropped (disconnected pairs find no route).
ROUTE_TRIES = 20
# One vehicle gets a long chained route, departing shortly before recording starts, so that
# some vehicle spans the whole window. Its route is planned for LONG_TRIP_MARGIN times the
# time it must last at free-flow speed, as stops and queues slow it down.
LONG_TRIP_ID = "long0"
LONG_TRIP_LEAD_S = 10.0
LONG_TRIP_MARGIN = 3.0
LONG_TRIP_MAX_LEGS = 50

DEFAULT_INSERTION_RATE = 0.5
MAX_VEHICLES_PER_LANE_KM = 150.0  # about jam density: a car every 6.7 m


def resolve_demand(config: Any, prefix: str, positive_rate: bool) -> None:
    """Validate `config`'s insertion_rate / vehicles_per_lane_km (one of them, not both) and
    fill in the default rate when neither is set (a frozen dataclass, in __post_init__)."""
    rate, density = config.insertion_rate, config.vehicles_per_lane_km
    if rate is not None and density is not None:
        raise ConfigError(
            f"set {prefix}.insertion_rate (per network) or {prefix}.vehicles_per_lane_km "
            "(per km of lane), not both"
        )
    if density is not None:
        check_range(
            f"{prefix}.vehicles_per_lane_km", density, 0.0, MAX_VEHICLES_PER_LANE_KM, lo_open=True
        )
        return
    if rate is None:
        object.__setattr__(config, "insertion_rate", DEFAULT_INSERTION_RATE)
    else:
        check_range(f"{prefix}.insertion_rate", rate, 0.0, 100.0, lo_open=positive_rate)


def add_poisson_demand(
    ls: Any,
    rng: np.random.Generator,
    edges: list[str],
    rate: float,
    horizon: float,
    start: float = 0.0,
    prefix: str = "v",
) -> tuple[int, int]:
    """Poisson departures of `rate` vehicles/s from `start` to `horizon` (s) on random routes,
    named prefix + index; returns (requested, routed)."""
    span = horizon - start
    # Expected count plus a 6-sigma margin of exponential gaps, cut at the horizon.
    n_max = int(rate * span + 6 * math.sqrt(rate * span) + 10)
    departs = start + np.cumsum(rng.exponential(1.0 / rate, n_max))
    departs = departs[departs < horizon]
    added = 0
    for i, depart in enumerate(departs):
        route = random_route(ls, rng, edges)
        if route is not None:
            add_vehicle(ls, f"{prefix}{i}", route[0], depart)
            added += 1
    return len(departs), added


def add_density_demand(
    ls: Any, rng: np.random.Generator, edges: list[str], density: float, horizon: float
) -> tuple[int, int]:
    """About `density` vehicles per km of passenger lane from time 0 to `horizon` (s): that
    many start at random free places on random routes at time 0 (named ``d<i>``), and Poisson
    departures (``v<i>``) replace those that arrive, at count / mean free-flow trip time.
    Returns (requested, routed)."""
    target = round(density * passenger_lane_km(ls, edges))
    times = []
    for i in range(target):
        route = random_route(ls, rng, edges)
        if route is not None:
            add_vehicle(ls, f"d{i}", route[0], 0.0, depart_pos="random_free")
            times.append(route[1])
    if not times:
        return target, 0
    rate = len(times) / max(float(np.mean(times)), 1.0)
    requested, added = add_poisson_demand(ls, rng, edges, rate, horizon)
    return target + requested, len(times) + added


def passenger_lane_km(ls: Any, edges: list[str]) -> float:
    """Total length (km) of the lanes open to passenger cars on `edges`."""
    wanted = set(edges)
    total = 0.0
    for lane in ls.lane.getIDList():
        if ls.lane.getEdgeID(lane) in wanted and _passenger_lane(ls, lane):
            total += ls.lane.getLength(lane)
    return total / 1000.0


def random_route(
    ls: Any, rng: np.random.Generator, edges: list[str], start: str | None = None
) -> tuple[list[str], float] | None:
    """SUMO's fastest route between random distinct edges (from `start` if given) and its
    free-flow travel time (s), or None when no drawn pair is connected."""
    for _ in range(ROUTE_TRIES):
        a = start if start is not None else edges[int(rng.integers(len(edges)))]
        b = edges[int(rng.integers(len(edges)))]
        if a == b:
            continue
        stage = ls.simulation.findRoute(a, b, vType="DEFAULT_VEHTYPE")
        if stage.edges:
            return list(stage.edges), float(stage.travelTime)
    return None


def chained_route(
    ls: Any, rng: np.random.Generator, edges: list[str], travel_time: float, max_legs: int
) -> list[str]:
    """Random routes (`random_route`) chained end to start until their free-flow travel time
    reaches `travel_time` (s) or `max_legs` legs; empty when not even one leg is found."""
    route: list[str] = []
    total = 0.0
    for _ in range(max_legs):
        leg = random_route(ls, rng, edges, route[-1] if route else None)
        if leg is None:
            break
        route += leg[0] if not route else leg[0][1:]
        total += leg[1]
        if total >= travel_time:
            break
    return route


def add_long_trip(
    ls: Any, rng: np.random.Generator, edges: list[str], depart: float, travel_time: float
) -> bool:
    """Add vehicle `LONG_TRIP_ID` on a `chained_route` of `travel_time` (s), so that one
    vehicle spans the recorded window: the ego."""
    route = chained_route(ls, rng, edges, travel_time, LONG_TRIP_MAX_LEGS)
    if route:
        add_vehicle(ls, LONG_TRIP_ID, route, depart)
    return bool(route)


def add_vehicle(
    ls: Any, vid: str, route: list[str], depart: float, depart_pos: str = "base"
) -> None:
    ls.route.add(f"r_{vid}", route)
    ls.vehicle.add(
        vid,
        f"r_{vid}",
        depart=f"{round(depart, 1):.1f}",
        departLane="best",
        departPos=depart_pos,
        departSpeed="max",
    )


def _passenger_lane(ls: Any, lane: str) -> bool:
    allowed = ls.lane.getAllowed(lane)
    return VEHICLE_CLASS in allowed or (
        not allowed and VEHICLE_CLASS not in ls.lane.getDisallowed(lane)
    )


def passenger_edges(ls: Any) -> list[str]:
    """Sorted ids of the normal edges with at least one lane open to passenger cars."""
    edges = set()
    for lane in ls.lane.getIDList():
        if not lane.startswith(":") and _passenger_lane(ls, lane):
            edges.add(ls.lane.getEdgeID(lane))
    return sorted(edges)


__all__ = [
    "DEFAULT_INSERTION_RATE",
    "LONG_TRIP_ID",
    "MAX_VEHICLES_PER_LANE_KM",
    "ROUTE_TRIES",
    "VEHICLE_CLASS",
    "add_density_demand",
    "add_long_trip",
    "add_poisson_demand",
    "add_vehicle",
    "chained_route",
    "passenger_edges",
    "passenger_lane_km",
    "random_route",
    "resolve_demand",
]
