"""Scenario files: road source + traffic + noise profile + BEV range, loaded from TOML.

A scenario file has the tables::

    [road]      source = "procedural" | "sumo" | "highway" | "nuscenes", plus [road.<source>]
    [traffic]   backend = "sumo" | "highway" | ..., plus [traffic.<backend>]
    [patch]     bev range and points per element
    [noise]     the corruptor (see simbench.perception)
    [dataset]   scenes, keyframe rate, history/future horizons

Unknown tables and keys are errors naming the key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from simbench.config import check_range, from_dict, load_toml, replace
from simbench.errors import ConfigError
from simbench.resources import scenarios_dir
from simbench.roads.patch import BevRange
from simbench.roads.source import road_source_path_params

SCENARIO_DIR = scenarios_dir()
DEFAULT_SCENARIO = "correlated"


@dataclass(frozen=True)
class RoadSection:
    """`source` names a registered road source; `params` is its own table, validated by it."""

    source: str = "procedural"
    params: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TrafficSection:
    backend: str = "sumo"
    params: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class PatchSection:
    """BEV patch and polyline sampling.

    num_points: N, points per element (flattened dimension 2N).
    """

    bev: BevRange = field(default_factory=BevRange)
    num_points: int = 20

    def __post_init__(self) -> None:
        check_range("patch.num_points", self.num_points, 2, 200)


@dataclass(frozen=True)
class DatasetSection:
    """Dataset generation.

    scenes: number of scenes; keyframe_hz: keyframe rate (2 Hz as nuScenes);
    history_s / future_s: agent track horizons stored with each keyframe;
    scenes_per_shard: scenes written per shard file.
    """

    scenes: int = 8
    keyframe_hz: float = 2.0
    history_s: float = 2.0
    future_s: float = 3.0
    scenes_per_shard: int = 4

    def __post_init__(self) -> None:
        check_range("dataset.scenes", self.scenes, 1, 10_000_000)
        check_range("dataset.keyframe_hz", self.keyframe_hz, 0.0, 10.0, lo_open=True)
        check_range("dataset.history_s", self.history_s, 0.0, 60.0)
        check_range("dataset.future_s", self.future_s, 0.0, 60.0)
        check_range("dataset.scenes_per_shard", self.scenes_per_shard, 1, 100_000)


@dataclass(frozen=True)
class Scenario:
    """A fully resolved scenario. `noise` is the raw [noise] table, validated by the corruptor."""

    name: str
    road: RoadSection
    traffic: TrafficSection
    patch: PatchSection
    dataset: DatasetSection
    noise: dict[str, Any]
    seed: int = 0

    def __post_init__(self) -> None:
        check_range("seed", self.seed, 0, 2**63 - 1)


_TOP_KEYS = {"name", "seed", "road", "traffic", "patch", "noise", "dataset"}


def _section(table: dict[str, Any], key: str, selector: str, default: str) -> dict[str, Any]:
    """Split `[road] source = "x"` + `[road.x]` into {selector, params}."""
    sub = dict(table.get(key, {}))
    if not isinstance(sub, dict):
        raise ConfigError(f"[{key}] must be a table")
    chosen = sub.pop(selector, default)
    params = sub.pop(chosen, {}) if isinstance(chosen, str) else {}
    if sub:
        other = sorted(sub)[0]
        raise ConfigError(
            f"unknown key {other!r} in [{key}]; allowed: {selector!r} and a [{key}.{chosen}] table"
        )
    return {selector: chosen, "params": params}


def scenario_from_dict(data: dict[str, Any], name: str = "scenario") -> Scenario:
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise ConfigError(
            f"unknown table or key {unknown[0]!r}; allowed: {', '.join(sorted(_TOP_KEYS))}"
        )
    return Scenario(
        name=str(data.get("name", name)),
        road=from_dict(RoadSection, _section(data, "road", "source", "procedural"), "road"),
        traffic=from_dict(TrafficSection, _section(data, "traffic", "backend", "sumo"), "traffic"),
        patch=from_dict(PatchSection, data.get("patch", {}), "patch"),
        dataset=from_dict(DatasetSection, data.get("dataset", {}), "dataset"),
        noise=dict(data.get("noise", {})),
        seed=data.get("seed", 0),
    )


def resolve_scenario_path(name_or_path: str | Path) -> Path:
    """A path to a TOML file, or the name of a built-in scenario (`simbench.resources`)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    return SCENARIO_DIR / f"{name_or_path}.toml"


def load_scenario(
    name_or_path: str | Path = DEFAULT_SCENARIO, allow_empty: bool = False
) -> Scenario:
    """The scenario of a TOML file or built-in name. The road source's file params
    (`RoadSource.path_params`, e.g. `road.sumo.net_file`) given as relative paths are made
    absolute against the scenario file's directory, so the scenario works from any cwd. An
    empty file is an error unless `allow_empty` (then it is the default scenario)."""
    if not str(name_or_path).strip():
        raise ConfigError("the scenario is an empty name; give a scenario file or preset name")
    path = resolve_scenario_path(name_or_path)
    scenario = scenario_from_dict(load_toml(path, allow_empty), name=path.stem)
    return _resolve_paths(scenario, path.resolve().parent)


def _resolve_paths(scenario: Scenario, base: Path) -> Scenario:
    params = dict(scenario.road.params)
    for key in road_source_path_params(scenario.road.source):
        value = params.get(key)
        if isinstance(value, str) and value:
            path = Path(value).expanduser()
            params[key] = str(path if path.is_absolute() else base / path)
    if params == scenario.road.params:
        return scenario
    return replace(scenario, road=RoadSection(scenario.road.source, params))
