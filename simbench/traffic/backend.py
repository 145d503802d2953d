"""Traffic backends: the registry and base class behind `sumo` and `highway` scene simulation."""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from simbench.config import from_dict
from simbench.registry import Registry
from simbench.roads.source import RoadBuild
from simbench.traffic.scene import Scene


class TrafficBackend(ABC):
    """Simulates traffic on a `RoadBuild` into a 10 Hz `Scene`.

    Subclasses set `name` and `Config` and register with `@TRAFFIC_BACKENDS.register(name)`.
    """

    name: ClassVar[str]
    Config: ClassVar[type]

    def __init__(self, config: Any) -> None:
        self.config = config

    @classmethod
    def from_params(cls, params: dict[str, Any]) -> TrafficBackend:
        return cls(from_dict(cls.Config, params, prefix=f"traffic.{cls.name}"))

    @abstractmethod
    def simulate(self, build: RoadBuild, workdir: Path, rng: np.random.Generator) -> Scene:
        """Run the simulation; `rng` is the only source of randomness."""


TRAFFIC_BACKENDS: Registry[type[TrafficBackend]] = Registry("traffic backend")


def make_traffic_backend(name: str, params: dict[str, Any] | None = None) -> TrafficBackend:
    import importlib

    for module in ("sumo", "highway", "nuscenes"):
        try:
            importlib.import_module(f"simbench.traffic.{module}")
        except ModuleNotFoundError as exc:
            if exc.name != f"simbench.traffic.{module}":
                raise
    return TRAFFIC_BACKENDS.get(name).from_params(params or {})
