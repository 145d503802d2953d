"""What the simulator's network says about its connections beyond the lane graph: which are
turnarounds (U-turns) and which a traffic light controls; signal states on the ego's route and
the stop lines the ego crosses.

A connection is identified as the lane graph links lanes: ``(from lane id, successor id)``,
the successor being the connection's first junction-internal lane where the network has them,
else its target lane (`simbench.roads.sumo_net`). Signal states are SUMO's link characters
reduced to the codes of `simbench.traffic.signals`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from simbench.traffic.signals import OFF, RED, signal_state

# Stop lines farther ahead on the route than this are not observed.
SIGNAL_RANGE_M = 100.0

Link = tuple[str, str]  # (from lane id, successor lane id)


@dataclass(frozen=True, eq=False)
class NetworkLinks:
    """turnarounds: the U-turn connections. signals: the traffic-light controlled ones, with
    (traffic light id, link index) into the light's state string."""

    turnarounds: frozenset[Link] = frozenset()
    signals: dict[Link, tuple[str, int]] = field(default_factory=dict)

    def state(self, link: Link, states: dict[str, str]) -> int | None:
        """The `SIGNAL_STATES` index of `link` under the lights' `states` (id -> SUMO state
        string), or None when no light controls it."""
        where = self.signals.get(link)
        if where is None:
            return None
        text = states.get(where[0], "")
        return signal_state(text[where[1]]) if where[1] < len(text) else OFF


@dataclass(frozen=True, eq=False)
class RouteSignal:
    """A controlled connection on a route: the stop line (world point (2,), the end of the
    approach lane), its arclength along the route (m) and the connection."""

    point: np.ndarray
    s: float
    link: Link


def route_signals(
    lane_ids: list[str], ends: list[np.ndarray], lengths: list[float], links: NetworkLinks
) -> list[RouteSignal]:
    """The controlled connections between consecutive lanes `lane_ids` of a route, whose
    centerlines end at `ends` (world points) after `lengths` metres each, in route order."""
    out = []
    s = 0.0
    for k in range(len(lane_ids) - 1):
        s += lengths[k]
        link = (lane_ids[k], lane_ids[k + 1])
        if link in links.signals:
            out.append(RouteSignal(np.asarray(ends[k], np.float64), s, link))
    return out


def observe_signals(
    obs: dict[str, np.ndarray],
    signals: list[RouteSignal],
    s_ego: float,
    links: NetworkLinks,
    states: dict[str, str],
    pose: np.ndarray,
) -> None:
    """Fill the observation's ``signal_*`` entries, in place: the stop lines of `signals`
    (a route's, `route_signals`) from the ego's arclength `s_ego` on to `SIGNAL_RANGE_M`
    ahead, nearest first, with their states under `states`; points in the ego frame of
    `pose` (x, y, yaw)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    k = 0
    for sig in signals:
        ahead = sig.s - s_ego
        if ahead < 0.0:
            continue
        if ahead > SIGNAL_RANGE_M or k == len(obs["signal_mask"]):
            break
        state = links.state(sig.link, states)
        rel = sig.point - pose[:2]
        obs["signal_mask"][k] = 1
        obs["signal_state"][k] = OFF if state is None else state
        obs["signal_points"][k] = [rel[0] * c + rel[1] * s, -rel[0] * s + rel[1] * c]
        obs["signal_distance"][k] = ahead
        k += 1


class CrossingWatch:
    """Which controlled connection the ego entered this step: a change of the ego's matched
    lane from A to B where (A, B) is controlled, or into a controlled connection's internal
    lane B from any lane (a drifting ego may be matched to the neighbouring approach). Each
    connection counts once per episode."""

    def __init__(self, links: NetworkLinks) -> None:
        self.links = links
        self._via = {succ: (a, succ) for a, succ in links.signals}
        self._previous: str | None = None
        self._seen: set[Link] = set()

    def update(self, lane_id: str) -> Link | None:
        previous, self._previous = self._previous, lane_id
        if previous is None or previous == lane_id:
            return None
        link = (previous, lane_id)
        if link not in self.links.signals:
            link = self._via.get(lane_id) if lane_id.startswith(":") else None
        if link is None or link in self._seen:
            return None
        self._seen.add(link)
        return link

    def ran_red(self, lane_id: str, states: dict[str, str]) -> bool:
        """`update` with the ego's matched lane, and whether the connection it entered (if
        any) was red under the lights' `states`."""
        link = self.update(lane_id)
        return link is not None and self.links.state(link, states) == RED


__all__ = [
    "SIGNAL_RANGE_M",
    "CrossingWatch",
    "Link",
    "NetworkLinks",
    "RouteSignal",
    "observe_signals",
    "route_signals",
]
