"""Simulation backends of the closed-loop env: the registry, the base class and the world state.

A backend owns one traffic simulator for one episode at a time. ``start`` simulates a warm-up
in which the simulator drives the ego too, and returns the last frames of it (the ego's and
the agents' histories); from then on the env moves the ego with its own bicycle model and
``step`` places it and advances the traffic by one 0.1 s step. Backends register with
``@ENV_BACKENDS.register(name)`` and say which road sources they run on; `simbench.env.backends`
imports the built-in ones.
"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from simbench.config import from_dict
from simbench.env.backends.signals import NetworkLinks
from simbench.errors import SimbenchError
from simbench.registry import Registry
from simbench.roads.source import RoadBuild

DT = 0.1  # seconds per env step (10 Hz)


class SimulatorError(SimbenchError):
    """The traffic simulator failed or went away mid-episode; `reset()` starts a new one."""


@dataclass(frozen=True, eq=False)
class Frame:
    """The simulated world at one step, world frame (metres, radians, m/s).

    ego: (4,) float64 (x, y, yaw, speed) of the ego's centre; ego_size: (2,) (length, width).
    ids: (A,) int64, the other vehicles' ids, stable within an episode (first-seen order).
    position: (A, 2) centres; heading: (A,); velocity: (A, 2) of the centre; size: (A, 2).
    signals: traffic light id -> SUMO state string (one character per controlled link, see
    `simbench.env.backends.signals`); empty without traffic lights.
    """

    ego: np.ndarray
    ego_size: np.ndarray
    ids: np.ndarray
    position: np.ndarray
    heading: np.ndarray
    velocity: np.ndarray
    size: np.ndarray
    signals: dict[str, str] = field(default_factory=dict)

    @property
    def boxes(self) -> np.ndarray:
        """(A, 5) [x, y, yaw, length, width] of the other vehicles."""
        return np.concatenate([self.position, self.heading[:, None], self.size], axis=1)

    @property
    def ego_box(self) -> np.ndarray:
        return np.array([*self.ego[:3], *self.ego_size])


class SimBackend(ABC):
    """One traffic simulator; see the module docstring.

    Subclasses set `name`, `Config` (a frozen dataclass validated in `__post_init__`) and
    `road_sources` (the road source names whose builds they run on).
    """

    name: ClassVar[str]
    Config: ClassVar[type]
    road_sources: ClassVar[tuple[str, ...]]

    def __init__(self, config: Any) -> None:
        self.config = config
        # Facts about the last `start` that reset() adds to its info (e.g. traffic redraws).
        self.start_info: dict[str, Any] = {}
        # The network's turnarounds and signalised connections, known after `start`.
        self.links = NetworkLinks()

    @classmethod
    def from_params(cls, params: dict[str, Any]) -> SimBackend:
        return cls(from_dict(cls.Config, params, prefix=f"traffic.{cls.name}"))

    @abstractmethod
    def start(
        self, build: RoadBuild, rng: np.random.Generator, history_steps: int, episode_s: float
    ) -> list[Frame]:
        """Start an episode on `build`: warm up, and return the last `history_steps` + 1
        frames (oldest first; the last is the current one), in which the simulator drove the
        ego. `rng` is the only source of randomness; `episode_s` sizes the traffic demand."""

    @abstractmethod
    def step(self, ego: np.ndarray) -> Frame:
        """Place the ego at state `ego` (4,) = (x, y, yaw, speed) and advance the traffic by
        one step of `DT` seconds; returns the new frame. Raises `SimulatorError` when the
        simulator has gone away."""

    @abstractmethod
    def close(self) -> None:
        """Release the simulator (idempotent)."""

    def demand_advice(self) -> str | None:
        """What to change for denser traffic, saying what is set now (the sparse-traffic
        warning's advice); None where the backend has no such knob."""
        return None


ENV_BACKENDS: Registry[type[SimBackend]] = Registry("env backend")


# Keys of a scenario's [traffic.<backend>] table the env does not take: the recorded window
# and the warm-up of a dataset's scenes (the env has episode_s and a warm-up of its own).
SCENE_ONLY_KEYS = frozenset({"duration_s", "warmup_s"})
DEMAND_KEYS = ("insertion_rate", "vehicles_per_lane_km")


def scenario_traffic(
    name: str, scenario_backend: str, scenario_params: dict[str, Any], own: dict[str, Any]
) -> dict[str, Any]:
    """The `traffic` table of env backend `name`: the keys of the scenario's
    ``[traffic.<backend>]`` table (when it names the same backend) that this backend's config
    also has — the demand (``insertion_rate`` or ``vehicles_per_lane_km``) and the simulator's
    options — under the env's own `traffic` keys `own`, which win. A demand key in `own`
    replaces the scenario's demand as a whole (the two demand keys exclude each other)."""
    if scenario_backend != name or name not in ENV_BACKENDS:
        return dict(own)
    fields = {f.name for f in dataclasses.fields(ENV_BACKENDS.get(name).Config)}
    taken = {k: v for k, v in scenario_params.items() if k in fields and k not in SCENE_ONLY_KEYS}
    if any(k in own for k in DEMAND_KEYS):
        taken = {k: v for k, v in taken.items() if k not in DEMAND_KEYS}
    return {**taken, **own}


def make_backend(name: str, params: dict[str, Any] | None = None) -> SimBackend:
    """Build backend `name` from its `traffic` table (the built-in backends are registered by
    `simbench.env.backends`, which Python imports before this module)."""
    return ENV_BACKENDS.get(name).from_params(params or {})


__all__ = [
    "DT",
    "ENV_BACKENDS",
    "Frame",
    "SimBackend",
    "SimulatorError",
    "make_backend",
    "scenario_traffic",
]
