"""Road sources: the registry and base class behind `procedural`, `sumo`, `highway`, `nuscenes`."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from simbench.config import from_dict
from simbench.registry import Registry
from simbench.roads.types import RoadMap


@dataclass(frozen=True)
class RoadBuild:
    """What a road source produced.

    road_map: the ground-truth map in the world frame.
    sumo_net_file: a SUMO network with exactly this geometry, when the source has one
        (procedural, sumo), so that libsumo traffic can run on it.
    highway_env_id: the highway-env environment id, when the map came from highway-env.
    """

    road_map: RoadMap
    sumo_net_file: Path | None = None
    highway_env_id: str | None = None


class RoadSource(ABC):
    """Turns a validated config into a `RoadBuild`.

    Subclasses set `name` and `Config` (a frozen dataclass validated in `__post_init__`) and
    register themselves with `@ROAD_SOURCES.register(name)`. `path_params` names the params
    that are file paths: `load_scenario` resolves relative ones against the directory of the
    scenario file.
    """

    name: ClassVar[str]
    Config: ClassVar[type]
    path_params: ClassVar[tuple[str, ...]] = ()

    def __init__(self, config: Any) -> None:
        self.config = config

    @classmethod
    def from_params(cls, params: dict[str, Any]) -> RoadSource:
        """Build from a TOML table; unknown keys and bad values raise `ConfigError`."""
        return cls(from_dict(cls.Config, params, prefix=f"road.{cls.name}"))

    def input_files(self) -> dict[str, Path]:
        """The files whose contents decide the road (param name -> path), so that a dataset's
        fingerprint can hold their sha256; none by default."""
        return {}

    @abstractmethod
    def build(self, workdir: Path, rng: np.random.Generator) -> RoadBuild:
        """Make the road. `workdir` receives any intermediate files (SUMO networks);
        `rng` is the only source of randomness."""


ROAD_SOURCES: Registry[type[RoadSource]] = Registry("road source")


def make_road_source(name: str, params: dict[str, Any] | None = None) -> RoadSource:
    """Look up `name` in the registry and build it from `params`."""
    _import_builtin_sources()
    return ROAD_SOURCES.get(name).from_params(params or {})


def road_source_path_params(name: str) -> tuple[str, ...]:
    """`path_params` of the road source `name`; () for a name that is not registered (the
    error comes when the source is made)."""
    _import_builtin_sources()
    return ROAD_SOURCES.get(name).path_params if name in ROAD_SOURCES else ()


def _import_builtin_sources() -> None:
    # Importing registers them; heavy dependencies are imported lazily inside each source.
    import importlib

    for module in ("procedural", "sumo", "highway", "nuscenes"):
        try:
            importlib.import_module(f"simbench.roads.{module}")
        except ModuleNotFoundError as exc:
            if exc.name != f"simbench.roads.{module}":
                raise
