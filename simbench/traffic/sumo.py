"""Traffic backend `sumo`: libsumo traffic on a road build's SUMO network, recorded at 10 Hz.

Demand is randomTrips-style and comes only from the rng: departures form a Poisson process of
`insertion_rate` vehicles per second over the warm-up and the recorded window; each vehicle
gets a random origin and destination edge (both open to passenger cars) joined by SUMO's
fastest route (`libsumo.simulation.findRoute`). A rate per network gives a small network
dense traffic and a city almost none, so `vehicles_per_lane_km` may replace it: that many
vehicles per km of passenger lane start at random free places of their first edges at time 0,
and Poisson departures at the rate that keeps the count (count / mean free-flow trip time
of the drawn trips) follow (`simbench.traffic.sumo_demand`). One more vehicle drives chained
random routes through the whole window, so that a full-length ego exists even when trips are
short. SUMO itself is seeded from the rng too, so a seed fixes the scene bit for bit.

Tracks hold vehicle centres: SUMO reports the front bumper, and the rear bumper is taken one
vehicle length back along the path the front drove; heading is rear-to-front, which stays
smooth where SUMO's own angle jumps at kinks between lane polylines (see `_Recorder`).
Lane changes take `lane_change_duration` seconds instead of SUMO's one-step jump. Teleports
and collisions over the whole run (warm-up included) go into the scene metadata.

libsumo is one simulation per process (a C++ singleton): `simulate` holds a process-wide lock,
refuses to start while another libsumo simulation is loaded, and always closes its own. Run
scenes in parallel with separate processes, not threads.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from simbench.config import check_range
from simbench.errors import ConfigError, InputFileError, MissingDependencyError, SimbenchError
from simbench.geometry import wrap_angle
from simbench.roads.source import RoadBuild
from simbench.traffic.backend import TRAFFIC_BACKENDS, TrafficBackend
from simbench.traffic.density import (
    ALONE_WARN_S,
    demand_advice,
    demand_setting,
    in_patch,
    warn_sparse_traffic,
)
from simbench.traffic.scene import AgentType, Scene, Tracks
from simbench.traffic.sumo_connection import sumo_command
from simbench.traffic.sumo_demand import (
    LONG_TRIP_LEAD_S,
    LONG_TRIP_MARGIN,
    add_density_demand,
    add_long_trip,
    add_poisson_demand,
    passenger_edges,
    resolve_demand,
)

STEP_LENGTH = 0.1  # seconds: scenes are 10 Hz and SUMO steps at the same rate
# libsumo returns this for the position of a vehicle that is not on the network (teleporting).
_INVALID = -1e9
_LOCK = threading.Lock()


@dataclass(frozen=True)
class SumoTrafficConfig:
    """The `[traffic.sumo]` table.

    duration_s: recorded window, seconds (10 Hz steps); its first step is SUMO time
        warmup_s + 0.1 (scene metadata "start_time_s").
    warmup_s: simulated before recording starts, so the network fills with traffic, seconds.
    insertion_rate: mean vehicle departures per second over the whole network (default 0.5
        unless vehicles_per_lane_km is set).
    vehicles_per_lane_km: instead of insertion_rate, traffic that scales with the network:
        about this many vehicles per km of passenger lane (module docstring); 10-30 is
        moderate urban traffic, above 50 queues.
    time_to_teleport: SUMO's --time-to-teleport, seconds; -1 disables teleports (jammed
        vehicles wait). Teleports and collisions are counted in the scene metadata.
    lane_change_duration: seconds a lane change takes (SUMO's --lanechange.duration); 0 makes
        lane changes instantaneous, a lane-width jump in one step.
    """

    duration_s: float = 60.0
    warmup_s: float = 20.0
    insertion_rate: float | None = None
    vehicles_per_lane_km: float | None = None
    time_to_teleport: float = -1.0
    lane_change_duration: float = 3.0

    def __post_init__(self) -> None:
        p = "traffic.sumo"
        check_range(f"{p}.duration_s", self.duration_s, 0.0, 3600.0, lo_open=True)
        check_range(f"{p}.warmup_s", self.warmup_s, 0.0, 3600.0)
        resolve_demand(self, p, positive_rate=True)
        if self.time_to_teleport != -1.0:
            check_range(f"{p}.time_to_teleport", self.time_to_teleport, 0.0, 3600.0, lo_open=True)
        check_range(f"{p}.lane_change_duration", self.lane_change_duration, 0.0, 10.0)


def _libsumo() -> Any:
    try:
        import libsumo
    except ImportError:
        raise MissingDependencyError(
            "the sumo traffic backend needs libsumo: pip install libsumo"
        ) from None
    return libsumo


def sumo_angle_to_heading(angle_deg: np.ndarray) -> np.ndarray:
    """SUMO's angle (degrees clockwise from north) -> heading (radians CCW from +x)."""
    return wrap_angle(np.pi / 2 - np.deg2rad(angle_deg))


@TRAFFIC_BACKENDS.register("sumo")
class SumoTrafficBackend(TrafficBackend):
    """libsumo traffic with randomTrips-style demand; the ego is the vehicle present for the
    whole recorded window that travels farthest (else the one recorded longest)."""

    name = "sumo"
    Config = SumoTrafficConfig

    def simulate(self, build: RoadBuild, workdir: Path, rng: np.random.Generator) -> Scene:
        """Simulate warm-up + `duration_s` on `build.sumo_net_file` into a 10 Hz `Scene`."""
        net = build.sumo_net_file
        if net is None:
            raise ConfigError(
                "traffic backend 'sumo' needs a road source with a SUMO network "
                "(procedural or sumo)"
            )
        net = Path(net)
        if not net.is_file():
            raise InputFileError(f"SUMO network file not found: {net}")
        ls = _libsumo()
        if not _LOCK.acquire(blocking=False):
            raise SimbenchError("libsumo already runs a simulation in this process")
        try:
            if ls.simulation.isLoaded():
                raise SimbenchError(
                    "libsumo already runs a simulation in this process; "
                    "run one simulation per process"
                )
            return self._run(ls, net, rng, build)
        finally:
            _LOCK.release()

    def _run(self, ls: Any, net: Path, rng: np.random.Generator, build: RoadBuild) -> Scene:
        c: SumoTrafficConfig = self.config
        seed = int(rng.integers(0, 2**31 - 1))
        warmup = round(c.warmup_s / STEP_LENGTH)
        steps = round(c.duration_s / STEP_LENGTH)
        cmd = sumo_command(
            net,
            step_length=STEP_LENGTH,
            seed=seed,
            time_to_teleport=c.time_to_teleport,
            lane_change_duration=c.lane_change_duration,
            collision_action="teleport",  # SUMO's default; the scene metadata counts them
        )
        try:
            ls.start(cmd)
        except ls.TraCIException as exc:
            raise InputFileError(f"SUMO cannot load network {net}: {exc}") from None
        try:
            counts = _add_demand(ls, rng, c, warmup * STEP_LENGTH)
            recorder = _Recorder(steps)
            teleports = collisions = 0
            subscribed = [ls.VAR_POSITION, ls.VAR_ANGLE, ls.VAR_SPEED, ls.VAR_LENGTH, ls.VAR_WIDTH]
            for k in range(warmup + steps):
                ls.simulationStep()
                for vid in ls.simulation.getDepartedIDList():
                    ls.vehicle.subscribe(vid, subscribed)
                teleports += ls.simulation.getStartingTeleportNumber()
                collisions += len(ls.simulation.getCollisions())
                recorder.record(k - warmup, ls.vehicle.getAllSubscriptionResults(), ls)
            version = ls.getVersion()[1]
        finally:
            ls.close()
        tracks = recorder.tracks()
        if tracks.num_agents == 0:
            now = demand_setting("traffic.sumo", c.insertion_rate, c.vehicles_per_lane_km)
            raise ConfigError(
                f"SUMO simulated no vehicles in the recorded window; raise {now} or "
                f"traffic.sumo.warmup_s = {c.warmup_s:g}"
            )
        metadata = {
            "backend": "sumo",
            "sumo_version": version,
            "sumo_seed": seed,
            **counts,
            "teleports": int(teleports),
            "collisions": int(collisions),
            "warmup_s": c.warmup_s,
            "start_time_s": round((warmup + 1) * STEP_LENGTH, 6),
            "duration_s": c.duration_s,
            "insertion_rate": c.insertion_rate,
        }
        if c.vehicles_per_lane_km is not None:  # only then: scenes of rate demand keep their bytes
            metadata["vehicles_per_lane_km"] = c.vehicles_per_lane_km
        scene = Scene(build.road_map, tracks, choose_ego(tracks), metadata)
        advice = demand_advice("traffic.sumo", c.insertion_rate, c.vehicles_per_lane_km)
        warn_if_alone(alone_s(tracks, scene.ego_index), advice)
        return scene


def _add_demand(
    ls: Any, rng: np.random.Generator, c: SumoTrafficConfig, warmup_s: float
) -> dict[str, int]:
    """Add the long-running trip and the demand of `c` over the whole simulated time.

    Returns counts for the scene metadata."""
    edges = passenger_edges(ls)
    if len(edges) < 2:
        raise InputFileError("the SUMO network needs at least two edges open to passenger cars")
    lead = min(warmup_s, LONG_TRIP_LEAD_S)
    long_trip = add_long_trip(
        ls, rng, edges, warmup_s - lead, LONG_TRIP_MARGIN * (lead + c.duration_s)
    )
    horizon = warmup_s + c.duration_s
    if c.vehicles_per_lane_km is not None:
        requested, added = add_density_demand(ls, rng, edges, c.vehicles_per_lane_km, horizon)
    else:
        assert c.insertion_rate is not None
        requested, added = add_poisson_demand(ls, rng, edges, c.insertion_rate, horizon)
    return {
        "vehicles_requested": requested + 1,
        "vehicles_routed": added + int(long_trip),
        "long_trip": int(long_trip),
    }


def alone_s(tracks: Tracks, ego: int) -> float:
    """The longest time (s) in which no other agent's centre was in the ego's patch
    (`simbench.traffic.density.in_patch`) while the ego was recorded."""
    alone = tracks.valid[ego].copy()
    for t in np.flatnonzero(alone):
        box = np.array([*tracks.position[ego, t], tracks.heading[ego, t], 0.0, 0.0])
        others = tracks.valid[:, t].copy()
        others[ego] = False
        alone[t] = not in_patch(box, tracks.position[others, t]).any()
    longest = run = 0
    for a in alone:
        run = run + 1 if a else 0
        longest = max(longest, run)
    return longest * tracks.dt


def warn_if_alone(seconds: float, advice: str = "") -> None:
    """Warn (`simbench.traffic.density.warn_sparse_traffic`, once per run and `advice`) when
    the ego was alone for at least `ALONE_WARN_S`; `advice` says what is set and what to
    change (`simbench.traffic.density.demand_advice`)."""
    if seconds >= ALONE_WARN_S:
        warn_sparse_traffic(advice or "set traffic.sumo.vehicles_per_lane_km for denser traffic")


class _Recorder:
    """Collects front-bumper states step by step and turns them into centre tracks.

    SUMO reports the front bumper and the lane direction under it, which jumps at the kinks
    between lane polylines (up to ~20 degrees in one step at junction exits). The tracks
    instead take the rear bumper at `length` metres back along the path the front has driven
    (extended straight back along SUMO's heading before the vehicle has driven that far): the
    heading is the rear-to-front direction and the centre their midpoint, both continuous.
    Steps before the window (negative `step`) only extend the path.
    """

    def __init__(self, steps: int) -> None:
        self.steps = steps
        self.index: dict[str, int] = {}
        self.size: list[tuple[float, float]] = []
        self.rows: list[tuple[int, int, float, float, float, float]] = []

    def record(self, step: int, results: dict[str, dict[int, Any]], ls: Any) -> None:
        for vid, r in results.items():
            x, y = r[ls.VAR_POSITION]
            if x < _INVALID or y < _INVALID:
                continue
            vehicle = self.index.setdefault(vid, len(self.index))
            if vehicle == len(self.size):
                self.size.append((float(r[ls.VAR_LENGTH]), float(r[ls.VAR_WIDTH])))
            self.rows.append((vehicle, step, x, y, float(r[ls.VAR_ANGLE]), float(r[ls.VAR_SPEED])))

    def tracks(self) -> Tracks:
        if not any(row[1] >= 0 for row in self.rows):
            z = np.zeros((0, self.steps))
            return Tracks(
                (),
                z[..., None].repeat(2, -1),
                z,
                z[..., None].repeat(2, -1),
                np.zeros((0, 2)),
                np.zeros(0, np.int8),
                z.astype(bool),
                STEP_LENGTH,
            )
        rows = np.array(self.rows, np.float64).reshape(-1, 6)
        vehicle, step = rows[:, 0].astype(np.int64), rows[:, 1].astype(np.int64)
        order = np.lexsort((step, vehicle))
        rows, vehicle, step = rows[order], vehicle[order], step[order]
        size = np.array(self.size, np.float64).reshape(-1, 2)
        front = rows[:, 2:4]
        length = size[vehicle, 0]
        # Stretches: one vehicle on consecutive steps (a teleport starts a new one).
        new = np.ones(len(rows), bool)
        new[1:] = (vehicle[1:] != vehicle[:-1]) | (step[1:] != step[:-1] + 1)
        first = np.flatnonzero(new)[np.cumsum(new) - 1]
        # Driven distance on one increasing axis; stretches one unit apart.
        d = np.linalg.norm(np.diff(front, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(np.where(new[1:], 1.0, d))])
        back = s - length
        behind = back < s[first]  # not yet driven a length: extend straight back
        rear = np.stack([np.interp(back, s, front[:, 0]), np.interp(back, s, front[:, 1])], 1)
        h0 = sumo_angle_to_heading(rows[first, 4])
        extra = (s[first] - back)[:, None] * np.stack([np.cos(h0), np.sin(h0)], 1)
        rear = np.where(behind[:, None], front[first] - extra, rear)
        chord = front - rear
        heading = np.arctan2(chord[:, 1], chord[:, 0])
        centre = 0.5 * (front + rear)
        velocity = rows[:, 5:6] * np.stack([np.cos(heading), np.sin(heading)], 1)

        keep = step >= 0
        vehicle, step = vehicle[keep], step[keep]
        # Agents: the vehicles seen in the window, in order of first appearance there.
        seen = vehicle[np.lexsort((vehicle, step))]
        _, first_seen = np.unique(seen, return_index=True)
        agents_vehicle = seen[np.sort(first_seen)]
        agent_of = np.full(len(self.size), -1, np.int64)
        agent_of[agents_vehicle] = np.arange(len(agents_vehicle))
        agent = agent_of[vehicle]
        ids = list(self.index)
        a, t = len(agents_vehicle), self.steps
        position = np.zeros((a, t, 2))
        head = np.zeros((a, t))
        vel = np.zeros((a, t, 2))
        valid = np.zeros((a, t), bool)
        position[agent, step] = centre[keep]
        head[agent, step] = heading[keep]
        vel[agent, step] = velocity[keep]
        valid[agent, step] = True
        return Tracks(
            ids=tuple(ids[v] for v in agents_vehicle),
            position=position,
            heading=head,
            velocity=vel,
            size=size[agents_vehicle],
            agent_type=np.full(a, AgentType.VEHICLE, np.int8),
            valid=valid,
            dt=STEP_LENGTH,
        )


def choose_ego(tracks: Tracks) -> int:
    """Index of the agent valid over the whole window that travels farthest; if none is, the
    agent valid longest (ties: farthest, then first recorded)."""
    step = np.linalg.norm(np.diff(tracks.position, axis=1), axis=-1)
    both = tracks.valid[:, 1:] & tracks.valid[:, :-1]
    travelled = np.where(both, step, 0.0).sum(axis=1)
    coverage = tracks.valid.sum(axis=1)
    full = coverage == tracks.num_steps
    if full.any():
        return int(np.argmax(np.where(full, travelled, -1.0)))
    order = np.lexsort((-travelled, -coverage))
    return int(order[0])


__all__ = [
    "STEP_LENGTH",
    "SumoTrafficBackend",
    "SumoTrafficConfig",
    "alone_s",
    "choose_ego",
    "warn_if_alone",
]
