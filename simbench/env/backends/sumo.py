"""Env backend `sumo`: libsumo traffic that reacts to an ego moved by the env's bicycle model.

Episode start: SUMO loads the road build's network, gets randomTrips-style demand (Poisson
departures of `insertion_rate` vehicles per second over the warm-up and the episode, random
routed trips, as the `sumo` traffic backend; or `vehicles_per_lane_km`, traffic that scales
with the network, `simbench.traffic.sumo.add_density_demand`) and an ego vehicle ``"ego"`` on
random routes chained to `EGO_ROUTE_MARGIN` times the episode's free-flow time, departing so
that SUMO has driven it through the history window when the warm-up ends; if SUMO is changing
the ego's lane then (a continuous lane change, ``lane_change_duration`` > 0), the warm-up goes
on until that lane change is over, as SUMO 1.28 segfaults when moveToXY takes over a vehicle
mid-lane-change and has put it on the outermost lane by the manoeuvre's half-way point
(`_settled`; issue 16). A draw whose ego finds no route or cannot enter the network is replaced
by the next draw from the same rng, up to `MAX_DRAWS` (reset's info says ``traffic_redraws``).
From then on SUMO never moves the ego: every step places it with ``vehicle.moveToXY(...,
keepRoute=2)`` (exact position, mapped to the closest lane of the whole network, its route
extended or replaced as it goes), so the other vehicles see it on their lanes, follow it, yield
to it and react to its speed (SUMO derives the ego's speed from the distance it was moved).
Where the ego's front bumper is beyond the edge of every lane, SUMO is given the nearest point
on the nearest lane instead: SUMO 1.28 segfaults when a vehicle moved this way leaves the
network with traffic around (`_on_network`). SUMO's own collision handling is off
(``--collision.action none``); the env scores collisions itself. At the first start on a
network the backend reads its turnarounds and traffic-light controlled connections from SUMO
(`network_links`, the backend's `links`); every frame carries the lights' states
(``Frame.signals``, one subscription per light).

Interface (``traffic.interface``, `simbench.traffic.sumo_connection`): ``libsumo`` (the
default) runs SUMO in this process, one simulation per process (a C++ singleton): a backend
holds it from `start` until `close` (or the next `start`), and starting while another
simulation is loaded in the process (another env, a scene simulation) raises `SimbenchError`;
run several envs in separate processes — `simbench rollout --workers` does. ``traci`` runs the
same calls against a SUMO child process: any number of envs per process, and a SUMO crash is a
`SimulatorError` in the next `step` instead of the death of the process. Either way, a
simulation that failed or was closed behind the backend's back makes the next `step` raise
`SimulatorError`, and the next `start` begins a fresh simulation (a fresh child for traci).
"""

from __future__ import annotations

import weakref
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from simbench.config import ADDED_FIELD, check_range
from simbench.env.backends.base import DT, ENV_BACKENDS, Frame, SimBackend, SimulatorError
from simbench.env.backends.signals import NetworkLinks
from simbench.errors import ConfigError, InputFileError, SimbenchError
from simbench.roads.source import RoadBuild
from simbench.traffic.density import demand_advice, demand_setting
from simbench.traffic.sumo import sumo_angle_to_heading
from simbench.traffic.sumo_connection import (
    MAX_TRACI_TIMEOUT_S,
    TRACI_TIMEOUT_S,
    SumoConnection,
    SumoStartError,
    check_interface,
    libsumo_module,
    start_sumo,
    sumo_command,
)
from simbench.traffic.sumo_demand import (
    ROUTE_TRIES,
    VEHICLE_CLASS,
    add_density_demand,
    add_poisson_demand,
    add_vehicle,
    chained_route,
    passenger_edges,
    resolve_demand,
)

EGO_ID = "ego"
# The ego's route: random legs chained until their free-flow time reaches this many times the
# episode (queues and the planner's own pace slow it down).
EGO_ROUTE_MARGIN = 3.0
EGO_ROUTE_MAX_LEGS = 50
# libsumo reports this position for vehicles that are not on the network (teleporting).
_INVALID = -1e9
# The ego may wait at its departure (a blocked lane) at most this long past the warm-up.
_MAX_DEPART_DELAY_S = 30.0
# Traffic draws tried per reset before giving up (each continues the reset's traffic rng).
MAX_DRAWS = 5


class _Redraw(Exception):
    """This traffic draw cannot start an episode (no ego route, the ego blocked); the next
    draw from the same rng may."""


# The backend holding this process's libsumo (weak: a backend dropped without close() closes
# its simulation when collected, and does not block the next one).
_ACTIVE: weakref.ref[SumoBackend] | None = None


def _owner() -> SumoBackend | None:
    return _ACTIVE() if _ACTIVE is not None else None


def _release(conn: SumoConnection) -> None:
    """Close `conn` (if still running); a libsumo one also frees this process's slot."""
    global _ACTIVE
    if conn.interface == "libsumo":
        _ACTIVE = None
    conn.close()


@dataclass(frozen=True)
class SumoEnvConfig:
    """The env's `traffic` table for the `sumo` backend.

    insertion_rate: mean departures per second over the whole network (default 0.5 unless
        vehicles_per_lane_km is set; 0: no traffic).
    vehicles_per_lane_km: instead of insertion_rate, about this many vehicles per km of
        passenger lane, from the start of the warm-up: the same density on a 10-edge and an
        850-edge network (`simbench.traffic.sumo.add_density_demand`); 10-30 is moderate
        urban traffic, above 50 queues.
    warmup_s: simulated before the episode starts (traffic fills the network), seconds; at
        least the history window plus one second.
    time_to_teleport: SUMO's --time-to-teleport, seconds; -1 disables teleports.
    lane_change_duration: seconds a lane change of the traffic takes (SUMO's
        --lanechange.duration); 0 makes them one-step jumps of a lane width.
    interface: ``libsumo`` (in this process, fastest) or ``traci`` (SUMO in a child process:
        survives SUMO crashes, several envs per process); see the module docstring.
    traci_timeout_s: with ``traci``, seconds one call may wait for the SUMO child before it
        counts as hung (a `SimulatorError`): how long a stopped or deadlocked child goes
        unnoticed; raise it for huge networks whose steps take long.
    """

    insertion_rate: float | None = None
    vehicles_per_lane_km: float | None = None
    warmup_s: float = 10.0
    time_to_teleport: float = -1.0
    lane_change_duration: float = 3.0
    interface: str = "libsumo"
    traci_timeout_s: float = field(default=TRACI_TIMEOUT_S, metadata=ADDED_FIELD)

    def __post_init__(self) -> None:
        p = "traffic.sumo"
        resolve_demand(self, p, positive_rate=False)
        check_range(f"{p}.warmup_s", self.warmup_s, 0.0, 3600.0)
        if self.time_to_teleport != -1.0:
            check_range(f"{p}.time_to_teleport", self.time_to_teleport, 0.0, 3600.0, lo_open=True)
        check_range(f"{p}.lane_change_duration", self.lane_change_duration, 0.0, 10.0)
        check_interface(f"{p}.interface", self.interface)
        check_range(
            f"{p}.traci_timeout_s", self.traci_timeout_s, 0.0, MAX_TRACI_TIMEOUT_S, lo_open=True
        )


@ENV_BACKENDS.register("sumo")
class SumoBackend(SimBackend):
    """libsumo traffic; see the module docstring."""

    name = "sumo"
    Config = SumoEnvConfig
    road_sources = ("procedural", "sumo")

    def __init__(self, config: SumoEnvConfig) -> None:
        super().__init__(config)
        self._ls: SumoConnection | None = None
        self._release: weakref.finalize | None = None
        self._ids: dict[str, int] = {}
        self._size = np.array([5.0, 1.8])
        self._links_of: Path | None = None  # the network `links` were read from

    # --- lifecycle --------------------------------------------------------------------------
    def start(
        self, build: RoadBuild, rng: np.random.Generator, history_steps: int, episode_s: float
    ) -> list[Frame]:
        cfg: SumoEnvConfig = self.config
        if build.sumo_net_file is None:
            raise ConfigError(
                "env backend 'sumo' needs a road with a SUMO network (procedural, sumo)"
            )
        net = Path(build.sumo_net_file)
        if not net.is_file():
            raise InputFileError(f"SUMO network file not found: {net}")
        history_s = history_steps * DT
        if cfg.warmup_s < history_s + 1.0:
            raise ConfigError(
                f"traffic.sumo.warmup_s = {cfg.warmup_s} must be at least history_s + 1 = "
                f"{history_s + 1.0:g} s (SUMO drives the ego through the history window)"
            )
        self.close()
        if cfg.interface == "libsumo" and (
            _owner() is not None or libsumo_module().simulation.isLoaded()
        ):
            raise SimbenchError(
                "libsumo already runs a simulation in this process (another env or scene); "
                "libsumo allows one per process: close it first, use separate processes or "
                "traffic.interface = 'traci'"
            )
        reasons = []
        for _ in range(MAX_DRAWS):
            try:
                frames = self._start_once(net, rng, history_steps, episode_s)
            except _Redraw as exc:
                reasons.append(str(exc))
                continue
            self.start_info = {"traffic_redraws": len(reasons)}
            if reasons:
                self.start_info["traffic_redraw_reasons"] = reasons
            return frames
        now = demand_setting("traffic", cfg.insertion_rate, cfg.vehicles_per_lane_km)
        raise SimulatorError(
            f"no traffic draw out of {MAX_DRAWS} could start an episode ({reasons[-1]}); "
            f"is the network connected, is the demand ({now}) too high?"
        )

    def demand_advice(self) -> str | None:
        cfg: SumoEnvConfig = self.config
        return demand_advice("traffic", cfg.insertion_rate, cfg.vehicles_per_lane_km)

    def _start_once(
        self, net: Path, rng: np.random.Generator, history_steps: int, episode_s: float
    ) -> list[Frame]:
        """One traffic draw from `rng`: start SUMO and warm up; `_Redraw` (SUMO closed) when
        this draw cannot start an episode, so that the next draw continues the same stream."""
        global _ACTIVE
        cfg: SumoEnvConfig = self.config
        cmd = sumo_command(
            net,
            step_length=DT,
            seed=int(rng.integers(0, 2**31 - 1)),
            time_to_teleport=cfg.time_to_teleport,
            lane_change_duration=cfg.lane_change_duration,
            collision_action="none",  # the env scores contacts itself
        )
        try:
            ls = start_sumo(cfg.interface, cmd, cfg.traci_timeout_s)
        except SumoStartError as exc:
            raise InputFileError(f"SUMO cannot load network {net}: {exc}") from None
        self._ls = ls
        if ls.interface == "libsumo":
            _ACTIVE = weakref.ref(self)
        self._release = weakref.finalize(self, _release, ls)
        self._ids = {}
        try:
            if self._links_of != net:
                self.links, self._links_of = network_links(ls), net
            for tls in self.links_lights():
                ls.trafficlight.subscribe(tls, [ls.TL_RED_YELLOW_GREEN_STATE])
            return self._warm_up(ls, rng, history_steps, episode_s)
        except ls.errors as exc:
            self.close()
            raise SimulatorError(f"SUMO failed in the warm-up ({exc}); call reset()") from None
        except BaseException:
            self.close()
            raise

    def _warm_up(
        self, ls: SumoConnection, rng: np.random.Generator, history_steps: int, episode_s: float
    ) -> list[Frame]:
        cfg: SumoEnvConfig = self.config
        edges = passenger_edges(ls)
        if len(edges) < 2:
            raise InputFileError("the SUMO network needs at least two edges open to passenger cars")
        horizon = cfg.warmup_s + episode_s
        if cfg.vehicles_per_lane_km is not None:
            add_density_demand(ls, rng, edges, cfg.vehicles_per_lane_km, horizon)
        elif cfg.insertion_rate:
            add_poisson_demand(ls, rng, edges, cfg.insertion_rate, horizon)
        travel = EGO_ROUTE_MARGIN * (episode_s + history_steps * DT)
        route = chained_route(ls, rng, edges, travel, EGO_ROUTE_MAX_LEGS)
        if not route:
            raise _Redraw(f"no route found for the ego in {ROUTE_TRIES} draws")
        add_vehicle(ls, EGO_ID, route, max(0.0, cfg.warmup_s - history_steps * DT - 1.0))
        frames: deque[Frame] = deque(maxlen=history_steps + 1)
        warmup = round(cfg.warmup_s / DT)
        limit = warmup + round(_MAX_DEPART_DELAY_S / DT)
        for k in range(limit):
            frame = self._advance(ls, None)
            if frame is not None:
                frames.append(frame)
            if k + 1 >= warmup and len(frames) == history_steps + 1:
                # No new lane change; one under way finishes before the env takes over.
                ls.vehicle.setLaneChangeMode(EGO_ID, 0)
                if _settled(ls):
                    ls.vehicle.setSpeedMode(EGO_ID, 0)
                    return list(frames)
        raise _Redraw(
            f"the ego could not enter the network within {_MAX_DEPART_DELAY_S:g} s of the "
            "warm-up (its first lane stayed blocked)"
        )

    def step(self, ego: np.ndarray) -> Frame:
        if self._ls is None:
            raise SimulatorError("the SUMO simulation is not running; call reset()")
        frame = self._advance(self._ls, np.asarray(ego, np.float64))
        if frame is None:
            raise SimulatorError("the ego left the SUMO simulation; call reset()")
        return frame

    def close(self) -> None:
        if self._release is not None:
            self._release()  # runs once; also runs when the backend is collected unclosed
        self._release = None
        self._ls = None

    # --- stepping ---------------------------------------------------------------------------
    def _advance(self, ls: SumoConnection, ego: np.ndarray | None) -> Frame | None:
        """Move the ego to `ego` (unless None: SUMO drives it), step, read every vehicle.
        Returns None while the ego is not in the simulation."""
        if not ls.alive():
            # Checked first: libsumo caches its road lookup (convertRoad) on first use, and a
            # lookup built while no network is loaded would stay empty for the next one.
            self.close()
            raise SimulatorError("the SUMO simulation was closed mid-episode; call reset()")
        try:
            if ego is not None:
                length = self._size[0]
                front = ego[:2] + 0.5 * length * np.array([np.cos(ego[2]), np.sin(ego[2])])
                front = _on_network(ls, front)
                angle = 90.0 - np.rad2deg(ego[2])
                ls.vehicle.moveToXY(EGO_ID, "", -1, float(front[0]), float(front[1]), angle, 2)
            ls.step()
            for vid in ls.simulation.getDepartedIDList():
                ls.vehicle.subscribe(
                    vid,
                    [ls.VAR_POSITION, ls.VAR_ANGLE, ls.VAR_SPEED, ls.VAR_LENGTH, ls.VAR_WIDTH],
                )
            results = ls.vehicle.getAllSubscriptionResults()
            lights = ls.trafficlight.getAllSubscriptionResults() if self.links.signals else {}
        except ls.errors as exc:
            self.close()
            raise SimulatorError(
                f"SUMO failed mid-episode ({exc or type(exc).__name__}); call reset()"
            ) from None
        signals = {t: r[ls.TL_RED_YELLOW_GREEN_STATE] for t, r in lights.items()}
        return self._frame(ls, results, ego, signals)

    def links_lights(self) -> list[str]:
        """Ids of the traffic lights that control a connection of the network."""
        return sorted({tls for tls, _ in self.links.signals.values()})

    def _frame(
        self,
        ls: SumoConnection,
        results: dict[str, dict[int, Any]],
        ego: np.ndarray | None,
        signals: dict[str, str],
    ) -> Frame | None:
        if EGO_ID not in results:
            return None
        rows = []
        names = []
        # The variable codes read once: each `ls.VAR_…` goes through the connection's proxy.
        pos_v, angle_v, speed_v = ls.VAR_POSITION, ls.VAR_ANGLE, ls.VAR_SPEED
        length_v, width_v = ls.VAR_LENGTH, ls.VAR_WIDTH
        for vid, r in results.items():
            x, y = r[pos_v]
            if x < _INVALID or y < _INVALID:
                continue
            names.append(vid)
            rows.append((x, y, r[angle_v], r[speed_v], r[length_v], r[width_v]))
        state = np.array(rows, np.float64).reshape(-1, 6)
        heading = sumo_angle_to_heading(state[:, 2])
        direction = np.stack([np.cos(heading), np.sin(heading)], 1)
        centre = state[:, :2] - 0.5 * state[:, 4:5] * direction  # SUMO reports the front bumper
        is_ego = np.array([n == EGO_ID for n in names])
        k = int(np.flatnonzero(is_ego)[0])
        self._size = state[k, 4:6].copy()
        if ego is None:
            ego = np.array([*centre[k], heading[k], state[k, 3]])
        others = ~is_ego
        ids = np.array(
            [self._ids.setdefault(n, len(self._ids)) for n, o in zip(names, others) if o], np.int64
        )
        return Frame(
            ego=np.asarray(ego, np.float64).copy(),
            ego_size=self._size.copy(),
            ids=ids,
            position=centre[others],
            heading=heading[others],
            velocity=state[others, 3:4] * direction[others],
            size=state[others, 4:6],
            signals=signals,
        )


def network_links(ls: SumoConnection) -> NetworkLinks:
    """The turnarounds and traffic-light controlled connections of the loaded network, keyed
    as the lane graph links lanes (`simbench.env.backends.signals`)."""
    turnarounds = set()
    for lane in ls.lane.getIDList():
        if lane.startswith(":"):
            continue
        for link in ls.lane.getLinks(lane):
            to_lane, via, direction = link[0], link[4], link[6]
            if direction == "t":
                turnarounds.add((lane, via or to_lane))
    signals = {}
    for tls in ls.trafficlight.getIDList():
        for index, group in enumerate(ls.trafficlight.getControlledLinks(tls)):
            for from_lane, to_lane, via in group:
                signals[(from_lane, via or to_lane)] = (tls, index)
    return NetworkLinks(frozenset(turnarounds), signals)


def _settled(ls: SumoConnection) -> bool:
    """Whether the ego is not in the middle of one of SUMO's continuous lane changes.

    The env must not take the ego over mid-manoeuvre: moveToXY does not cancel it, and at its
    half-way point SUMO moves the vehicle on to the next lane on the manoeuvre's side. Where
    moveToXY has already put the ego on the outermost lane there is none, and SUMO 1.28
    dereferences a null lane (segfault; issue 16). Without the sublane model a vehicle's
    lateral offset is non-zero exactly while such a manoeuvre runs."""
    return abs(ls.vehicle.getLateralLanePosition(EGO_ID)) < 1e-9


def _on_network(ls: SumoConnection, xy: np.ndarray) -> np.ndarray:
    """`xy` (2,), moved onto the nearest lane when it lies beyond that lane's edge.

    SUMO 1.28 crashes (segfault) when a vehicle moved with keepRoute=2 leaves the network
    while other vehicles refer to it; the ego's SUMO proxy is therefore kept within half a
    lane width (less 5 cm) of the nearest lane's centre. The env's own state, observation and
    scores use the true pose."""
    edge, pos, lane = ls.simulation.convertRoad(float(xy[0]), float(xy[1]), False, VEHICLE_CLASS)
    lane_id = f"{edge}_{lane}"
    # convertRoad may return a position a rounding error past the lane's end, which
    # convert2D rejects ("Position on lane invalid").
    pos = min(max(pos, 0.0), ls.lane.getLength(lane_id))
    centre = np.array(ls.simulation.convert2D(edge, pos, lane))
    half = 0.5 * ls.lane.getWidth(lane_id) - 0.05
    off = xy - centre
    dist = float(np.hypot(*off))
    return xy if dist <= half else centre + off * (max(half, 0.0) / dist)


__all__ = ["EGO_ID", "SumoBackend", "SumoEnvConfig", "network_links"]
