"""Env backend `highway`: highway-env's IDM/MOBIL traffic around an ego moved by the env.

The environment is the one the `highway` road source built the map from (same id, its road
config, plus this backend's `env_config` traffic overrides such as ``vehicles_count``), reset
with a seed from the episode's rng. During the warm-up the ego is an `other_vehicles_type`
vehicle (IDM + MOBIL by default) in the controlled vehicle's place, so its history is as
smooth as the traffic's. When the episode starts it is swapped for a *puppet*: a highway-env
vehicle that neither decides nor integrates anything itself; every step the env's own bicycle
model (`simbench.env.kinematics`, the same as with SUMO) sets its pose and speed, and the
traffic reacts to it through highway-env's usual neighbour queries. Choosing the bicycle model
rather than highway-env's continuous action keeps the ego dynamics identical across backends.

Stepping calls highway-env's ``road.act()`` and ``road.step(dt)`` `substeps` times per 0.1 s
(the ego's pose interpolated linearly in between), as ``AbstractEnv._simulate`` does; the
environment's own ``step`` (observation, reward, rendering) is skipped, and so are
environment-specific step hooks (intersection-v0's spawning of new vehicles).

Frames are in the simbench world frame: highway-env's y axis is mirrored
(`simbench.roads.highway.to_world_xy` / `to_world_heading`), so a heading ψ is −ψ there and a
steering angle δ is −δ.
"""

from __future__ import annotations

import functools
import inspect
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from simbench.config import check_range
from simbench.env.backends.base import DT, ENV_BACKENDS, Frame, SimBackend, SimulatorError
from simbench.errors import ConfigError
from simbench.roads.highway import (
    check_env_config,
    make_highway_env,
    to_world_heading,
    to_world_xy,
)
from simbench.roads.source import RoadBuild

_RESERVED = ("simulation_frequency", "policy_frequency", "observation", "action")


@dataclass(frozen=True)
class HighwayEnvConfig:
    """The env's `traffic` table for the `highway` backend.

    env_config: highway-env config overrides for the traffic (vehicles_count,
        vehicles_density, other_vehicles_type, ...); keys the environment lacks are errors.
    substeps: highway-env simulation steps per 0.1 s step (2 = 20 Hz, near its own 15 Hz).
    warmup_s: simulated before the episode, seconds (at least the history window).
    """

    env_config: dict[str, Any] = field(default_factory=dict)
    substeps: int = 2
    warmup_s: float = 2.0

    def __post_init__(self) -> None:
        check_range("traffic.highway.substeps", self.substeps, 1, 20)
        check_range("traffic.highway.warmup_s", self.warmup_s, 0.0, 600.0)
        for key in _RESERVED:
            if key in self.env_config:
                raise ConfigError(
                    f"traffic.highway.env_config.{key} is set by the env backend; use "
                    "traffic.highway.substeps for the simulation rate"
                )


@functools.cache
def _puppet_class() -> type:
    from highway_env.vehicle.kinematics import Vehicle

    class PuppetVehicle(Vehicle):
        """A highway-env vehicle whose state only the simbench env sets."""

        def act(self, action: Any = None) -> None:
            return None

        def step(self, dt: float) -> None:
            self.impact = None  # collisions are scored by simbench; nothing pushes the ego

    return PuppetVehicle


@ENV_BACKENDS.register("highway")
class HighwayBackend(SimBackend):
    """highway-env traffic; see the module docstring."""

    name = "highway"
    Config = HighwayEnvConfig
    road_sources = ("highway",)

    def __init__(self, config: HighwayEnvConfig) -> None:
        super().__init__(config)
        self._env: Any = None
        self._ego: Any = None
        self._known: dict[int, int] = {}
        self._keep: list[Any] = []  # vehicles seen, kept alive so that ids are never reused

    def start(
        self, build: RoadBuild, rng: np.random.Generator, history_steps: int, episode_s: float
    ) -> list[Frame]:
        cfg: HighwayEnvConfig = self.config
        env_id = build.highway_env_id
        if env_id is None:
            raise ConfigError("env backend 'highway' needs a road from the 'highway' road source")
        if cfg.warmup_s < history_steps * DT:
            raise ConfigError(
                f"traffic.highway.warmup_s = {cfg.warmup_s} must cover the history window "
                f"({history_steps * DT:g} s)"
            )
        check_env_config(env_id, cfg.env_config, "traffic.highway.env_config")
        self.close()
        env_config = {
            **build.road_map.metadata.get("env_config", {}),
            **cfg.env_config,
            "simulation_frequency": round(cfg.substeps / DT),
            "policy_frequency": round(1 / DT),
            "observation": {"type": "Kinematics"},
        }
        self._env = make_highway_env(env_id, env_config)
        try:
            self._env.reset(seed=int(rng.integers(0, 2**31 - 1)))
            sim = self._env.unwrapped
            lanes = sum(len(ls) for tos in sim.road.network.graph.values() for ls in tos.values())
            if lanes != len(build.road_map.lane_graph):
                raise ConfigError(
                    "traffic.highway.env_config changes the road (lane count differs from the "
                    "map); set road keys in the road source's env_config"
                )
            self._known, self._keep = {}, []
            self._ego = self._replace_ego(sim, _traffic_model(sim))
            frames = []
            warm = max(round(cfg.warmup_s / DT), history_steps + 1)
            for k in range(warm):
                self._substeps(sim, None)
                if k >= warm - history_steps - 1:
                    frames.append(self._frame(sim, None))
            self._ego = self._replace_ego(sim, _puppet_class())
            return frames
        except BaseException:
            self.close()
            raise

    def step(self, ego: np.ndarray) -> Frame:
        if self._env is None:
            raise SimulatorError("the highway-env simulation is not running; call reset()")
        sim = self._env.unwrapped
        ego = np.asarray(ego, np.float64)
        self._substeps(sim, ego)
        return self._frame(sim, ego)

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
        self._env = None
        self._ego = None

    # --- internals --------------------------------------------------------------------------
    def _replace_ego(self, sim: Any, cls: type) -> Any:
        old = self._ego if self._ego is not None else sim.controlled_vehicles[0]
        # Keep the lane target and route for the traffic model (the puppet takes none).
        kwargs = {
            "target_lane_index": getattr(old, "target_lane_index", None),
            "target_speed": getattr(old, "target_speed", None),
            "route": list(old.route) if getattr(old, "route", None) else None,
        }
        kwargs = {k: v for k, v in kwargs.items() if _accepts(cls, k)}
        new = cls(
            sim.road, np.array(old.position, float), heading=old.heading, speed=old.speed, **kwargs
        )
        sim.road.vehicles[sim.road.vehicles.index(old)] = new
        return new

    def _substeps(self, sim: Any, ego: np.ndarray | None) -> None:
        n = self.config.substeps
        start = None
        if ego is not None:
            e = self._ego
            start = np.array([e.position[0], e.position[1], e.heading, e.speed])
            target = np.array([ego[0], -ego[1], -ego[2], ego[3]])
            turn = (target[2] - start[2] + np.pi) % (2 * np.pi) - np.pi
        for k in range(1, n + 1):
            if start is not None:
                f = k / n
                e.position = start[:2] + f * (target[:2] - start[:2])
                e.heading = start[2] + f * turn
                e.speed = start[3] + f * (target[3] - start[3])
                e.on_state_update()
            sim.road.act()
            sim.road.step(DT / n)
            sim.steps += 1
        sim.time += DT

    def _frame(self, sim: Any, ego: np.ndarray | None) -> Frame:
        e = self._ego
        if ego is None:
            ego = np.array([*to_world_xy(e.position), float(to_world_heading(e.heading)), e.speed])
        others = [v for v in sim.road.vehicles if v is not e]
        ids = []
        for v in others:
            k = self._known.get(id(v))
            if k is None:
                k = self._known[id(v)] = len(self._keep)
                self._keep.append(v)
            ids.append(k)
        raw = np.array(
            [
                [*v.position, v.heading, v.speed, v.action.get("steering", 0.0), v.LENGTH, v.WIDTH]
                for v in others
            ],
            np.float64,
        ).reshape(-1, 7)
        heading = to_world_heading(raw[:, 2])
        # The centre moves at the slip angle β off the heading; the mirror flips its sign.
        course = heading - np.arctan(0.5 * np.tan(raw[:, 4]))
        return Frame(
            ego=np.asarray(ego, np.float64).copy(),
            ego_size=np.array([float(e.LENGTH), float(e.WIDTH)]),
            ids=np.array(ids, np.int64),
            position=to_world_xy(raw[:, :2]),
            heading=np.asarray(heading, np.float64).reshape(-1),
            velocity=raw[:, 3:4] * np.stack([np.cos(course), np.sin(course)], -1),
            size=raw[:, 5:7],
        )


def _traffic_model(sim: Any) -> type:
    from highway_env import utils

    if not sim.controlled_vehicles:
        raise SimulatorError("the highway-env environment has no ego vehicle")
    return utils.class_from_path(sim.config["other_vehicles_type"])


def _accepts(cls: type, name: str) -> bool:
    return name in inspect.signature(cls.__init__).parameters


__all__ = ["HighwayBackend", "HighwayEnvConfig"]
