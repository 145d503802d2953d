"""Traffic backend `highway`: highway-env's own IDM/MOBIL traffic recorded as a 10 Hz `Scene`.

The environment is the one the `highway` road source built the map from (same id and config,
plus this backend's `env_config` overrides for traffic keys such as ``vehicles_count``);
the backend checks that the overrides leave the road unchanged.

Stepping: the environment runs with ``policy_frequency = 10`` and ``simulation_frequency =
10 * substeps``, so one ``env.step`` advances exactly 0.1 s and the state after every step is
one frame; ``env.step`` (rather than ``road.step``) keeps each environment's own traffic
logic, e.g. intersection-v0's spawning and removal of vehicles. The ego (the environment's
controlled vehicle) is replaced on the road by a vehicle of the environment's
``other_vehicles_type`` (IDM + MOBIL by default) in the same dynamical state, with the same
route, so that it drives like the rest of the traffic and its track is as smooth as theirs;
the constant action passed to ``env.step`` only reaches the original, which stays parked off
the road for the environment's reward code. Observations are not used, so the backend sets
the cheap ``Kinematics`` one.

Recorded per vehicle and frame (in the simbench world frame, i.e. highway-env's y mirrored,
see `simbench.roads.highway`): centre position, heading, velocity of the centre (``speed``
along the heading turned by the bicycle model's slip angle, as highway-env integrates it),
size ``(LENGTH, WIDTH)`` and validity (vehicles that are spawned or removed are invalid
outside their lifetime). Vehicles are named ``ego`` and ``veh1``, ``veh2``, ... in order of
first appearance. Crashes (highway-env's ``crashed`` flag; crashed vehicles stop and stay) are
counted in the scene metadata.

Randomness: one seed drawn from `rng` goes to ``env.reset(seed=...)``, which seeds the
environment's ``np_random``, the only generator highway-env's traffic uses; equal `rng` states
give byte-identical scenes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from simbench.config import check_range
from simbench.errors import ConfigError
from simbench.roads.highway import (
    check_env_config,
    lane_id,
    make_highway_env,
    to_world_heading,
    to_world_xy,
)
from simbench.roads.source import RoadBuild
from simbench.roads.types import RoadMap
from simbench.traffic.backend import TRAFFIC_BACKENDS, TrafficBackend
from simbench.traffic.scene import AgentType, Scene, Tracks

DT = 0.1
# Keys this backend sets itself.
_RESERVED_KEYS = ("simulation_frequency", "policy_frequency", "observation")
# A rebuilt lane may differ from the map's by this much at its start, metres.
_SAME_ROAD_TOL_M = 1e-6


@dataclass(frozen=True)
class HighwayTrafficConfig:
    """[traffic.highway]

    duration_s: recorded length, seconds; the scene has round(duration_s / 0.1) frames, the
        first one the state after warm-up.
    warmup_s: simulated before the first frame, seconds (lets intersection-v0 spawn traffic).
    substeps: simulation steps per 0.1 s frame. 2 (20 Hz, near highway-env's own 15 Hz) by
        default: at 1, its IDM/MOBIL traffic crashes far more often (roundabout-v0 and
        intersection-v0, 3 seeds x 10 s: 4 and 6 crashed vehicles at 1, none at 2).
    env_config: overrides of the environment config for the traffic (vehicles_count,
        vehicles_density, other_vehicles_type, ...); keys the environment does not have are
        errors, and so are overrides that change the road.
    """

    duration_s: float = 20.0
    warmup_s: float = 0.0
    substeps: int = 2
    env_config: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_range("traffic.highway.duration_s", self.duration_s, DT, 3600.0)
        check_range("traffic.highway.warmup_s", self.warmup_s, 0.0, 600.0)
        check_range("traffic.highway.substeps", self.substeps, 1, 20)
        for key in _RESERVED_KEYS:
            if key in self.env_config:
                raise ConfigError(
                    f"traffic.highway.env_config.{key} is set by the backend (10 Hz frames, "
                    "kinematics observation); use traffic.highway.substeps for the step rate"
                )


@TRAFFIC_BACKENDS.register("highway")
class HighwayTrafficBackend(TrafficBackend):
    """Runs highway-env's traffic on a road built by the `highway` road source."""

    name = "highway"
    Config = HighwayTrafficConfig

    def simulate(self, build: RoadBuild, workdir: Path, rng: np.random.Generator) -> Scene:
        cfg: HighwayTrafficConfig = self.config
        env_id = build.highway_env_id
        if env_id is None:
            raise ConfigError(
                "traffic backend 'highway' needs a road from the 'highway' road source "
                '(set [road] source = "highway")'
            )
        check_env_config(env_id, cfg.env_config, "traffic.highway.env_config")
        env_config = {
            **build.road_map.metadata.get("env_config", {}),
            **cfg.env_config,
            "simulation_frequency": 10 * cfg.substeps,
            "policy_frequency": 10,
            "observation": _kinematics_observation(env_id),
        }
        seed = int(rng.integers(0, 2**31 - 1))
        env = make_highway_env(env_id, env_config)
        try:
            env.reset(seed=seed)
            sim = env.unwrapped
            _check_same_road(sim.road.network, build.road_map)
            ego = _drive_ego_by_traffic_model(sim)
            action = _constant_action(sim.action_space)
            for _ in range(round(cfg.warmup_s / DT)):
                sim.step(action)
            recorder = _Recorder(ego)
            recorder.record(sim.road.vehicles)
            for _ in range(round(cfg.duration_s / DT) - 1):
                sim.step(action)
                recorder.record(sim.road.vehicles)
        finally:
            env.close()
        tracks, crashed = recorder.tracks()
        metadata = {
            "backend": "highway",
            "env": env_id,
            "env_config": env_config,
            "seed": seed,
            "substeps": cfg.substeps,
            "warmup_s": cfg.warmup_s,
            "crashed_vehicles": int(crashed.sum()),
            "ego_crashed": bool(crashed[0]),
        }
        return Scene(build.road_map, tracks, ego_index=0, metadata=metadata)


def _kinematics_observation(env_id: str) -> dict[str, Any]:
    """A cheap observation that works with any ego vehicle class: some environments' own
    (TimeToCollision) need highway-env's MDPVehicle, which the ego no longer is."""
    from simbench.roads.highway import default_env_config

    if default_env_config(env_id)["observation"].get("type") == "MultiAgentObservation":
        return {"type": "MultiAgentObservation", "observation_config": {"type": "Kinematics"}}
    return {"type": "Kinematics"}


def _check_same_road(network: Any, road_map: RoadMap) -> None:
    """Raise `ConfigError` unless `network`'s lanes are the map's lanes (ids and starts)."""
    graph = road_map.lane_graph
    indices = [
        (a, b, i)
        for a, tos in network.graph.items()
        for b, lanes in tos.items()
        for i in range(len(lanes))
    ]
    if len(indices) != len(graph) or any(lane_id(ix) not in graph for ix in indices):
        raise ConfigError(
            "traffic.highway.env_config changes the road (lane count or names differ from the "
            "map); set road keys such as lanes_count in road.highway.env_config"
        )
    for ix in indices:
        start = to_world_xy(network.get_lane(ix).position(0.0, 0.0))
        if np.abs(start - graph[lane_id(ix)].centerline[0]).max() > _SAME_ROAD_TOL_M:
            raise ConfigError(
                f"traffic.highway.env_config moves lane {lane_id(ix)!r} away from the map; "
                "set road keys in road.highway.env_config"
            )


def _drive_ego_by_traffic_model(sim: Any) -> Any:
    """Put an `other_vehicles_type` copy (same state and route) of each controlled vehicle on
    the road in its place; returns the copy of the first one (the ego).

    The original first controlled vehicle stays the environment's ``vehicle``, parked off the
    road (nothing sees or hits it): the environments' reward and observation code is written
    for their own ego class (two-way-v0 reads MDPVehicle's ``speed_index``). The copies stay
    in ``controlled_vehicles`` so that removal rules for traffic (intersection-v0) spare them.
    """
    from highway_env import utils

    if not sim.controlled_vehicles:
        raise ConfigError(f"highway-env {sim.spec.id if sim.spec else sim} has no ego vehicle")
    model = utils.class_from_path(sim.config["other_vehicles_type"])
    copies = []
    for old in sim.controlled_vehicles:
        new = model(
            sim.road,
            old.position.copy(),
            heading=old.heading,
            speed=old.speed,
            target_lane_index=getattr(old, "target_lane_index", None),
            target_speed=getattr(old, "target_speed", None),
            route=list(old.route) if getattr(old, "route", None) else None,
        )
        sim.road.vehicles[sim.road.vehicles.index(old)] = new
        copies.append(new)
    sim.controlled_vehicles = [sim.controlled_vehicles[0], *copies]
    return copies[0]


def _constant_action(space: Any) -> Any:
    """A fixed valid action of `space` (ignored by the traffic-model ego, but the env's reward
    and info code read it)."""
    from gymnasium import spaces

    if isinstance(space, spaces.Discrete):
        return int(space.start)
    if isinstance(space, spaces.Box):
        return np.clip(np.zeros(space.shape, space.dtype), space.low, space.high)
    if isinstance(space, spaces.Tuple):
        return tuple(_constant_action(s) for s in space.spaces)
    raise ConfigError(f"unsupported highway-env action space {space}")


_STATE = 6  # recorded numbers per vehicle and frame


class _Recorder:
    """Collects vehicle states frame by frame; vehicles are told apart by object identity
    (all are kept referenced, so identities are never reused)."""

    def __init__(self, ego: Any) -> None:
        self._vehicles: list[Any] = [ego]
        self._index: dict[int, int] = {id(ego): 0}
        self._frames: list[tuple[np.ndarray, np.ndarray]] = []

    def record(self, vehicles: list[Any]) -> None:
        rows = []
        for v in vehicles:
            k = self._index.get(id(v))
            if k is None:
                k = self._index[id(v)] = len(self._vehicles)
                self._vehicles.append(v)
            rows.append(k)
        # state per vehicle: x, y, heading, speed, steering, crashed (highway-env frame)
        state = np.array(
            [
                [*v.position, v.heading, v.speed, v.action["steering"], float(v.crashed)]
                for v in vehicles
            ],
            dtype=np.float64,
        ).reshape(-1, _STATE)
        self._frames.append((np.array(rows, dtype=np.int64), state))

    def tracks(self) -> tuple[Tracks, np.ndarray]:
        """(Tracks, crashed (A,) bool: whether each vehicle ever crashed)."""
        a, t = len(self._vehicles), len(self._frames)
        raw = np.zeros((a, t, _STATE))
        valid = np.zeros((a, t), dtype=bool)
        for step, (rows, state) in enumerate(self._frames):
            raw[rows, step] = state
            valid[rows, step] = True
        heading = np.where(valid, to_world_heading(raw[..., 2]), 0.0)
        # The centre moves at the bicycle model's slip angle beta off the heading (up to
        # ~0.7 rad at full steering in roundabout-v0); the mirror flips its sign too.
        course = heading - np.arctan(0.5 * np.tan(raw[..., 4]))
        velocity = raw[..., 3, None] * np.stack([np.cos(course), np.sin(course)], axis=-1)
        position = np.where(valid[..., None], to_world_xy(raw[..., :2]), 0.0)
        tracks = Tracks(
            ids=("ego", *(f"veh{k}" for k in range(1, a))),
            position=position,
            heading=heading,
            velocity=np.where(valid[..., None], velocity, 0.0),
            size=np.array([[float(v.LENGTH), float(v.WIDTH)] for v in self._vehicles]),
            agent_type=np.full(a, AgentType.VEHICLE, dtype=np.int8),
            valid=valid,
            dt=DT,
        )
        return tracks, (raw[..., 5] > 0).any(axis=1)
