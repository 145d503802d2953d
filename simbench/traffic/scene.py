"""Scenes: a road map plus agent tracks at 10 Hz, saved and loaded without pickle."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path
from typing import Any

import numpy as np

from simbench.errors import ConfigError, InputFileError
from simbench.io import atomic_savez, load_npz
from simbench.roads.types import RoadMap

SCENE_SCHEMA_VERSION = 1


class AgentType(IntEnum):
    VEHICLE = 0
    PEDESTRIAN = 1
    CYCLIST = 2
    OTHER = 3


@dataclass(frozen=True, eq=False)
class Tracks:
    """Agent states on a regular time grid.

    ids: (A,) source identifiers.
    position: (A, T, 2) float64, metres, world frame (vehicle centre).
    heading: (A, T) float64, radians.
    velocity: (A, T, 2) float64, m/s, world frame.
    size: (A, 2) float64, (length, width), metres.
    agent_type: (A,) int8, `AgentType` values.
    valid: (A, T) bool, whether the agent exists at that step (invalid states are zero).
    dt: step, seconds (0.1 for 10 Hz).
    """

    ids: tuple[str, ...]
    position: np.ndarray
    heading: np.ndarray
    velocity: np.ndarray
    size: np.ndarray
    agent_type: np.ndarray
    valid: np.ndarray
    dt: float = 0.1

    def __post_init__(self) -> None:
        a = len(self.ids)
        t = self.position.shape[1] if self.position.ndim == 3 else -1
        shapes = {
            "position": (self.position.shape, (a, t, 2)),
            "heading": (self.heading.shape, (a, t)),
            "velocity": (self.velocity.shape, (a, t, 2)),
            "size": (self.size.shape, (a, 2)),
            "agent_type": (self.agent_type.shape, (a,)),
            "valid": (self.valid.shape, (a, t)),
        }
        for name, (got, want) in shapes.items():
            if got != want:
                raise ConfigError(f"tracks.{name} must have shape {want}, got {got}")
        if self.dt <= 0:
            raise ConfigError(f"tracks.dt must be > 0, got {self.dt}")

    @property
    def num_agents(self) -> int:
        return len(self.ids)

    @property
    def num_steps(self) -> int:
        return self.position.shape[1]

    def pose(self, agent: int, step: int) -> np.ndarray:
        """(x, y, yaw) of `agent` at `step`."""
        return np.array([*self.position[agent, step], self.heading[agent, step]])


@dataclass(frozen=True, eq=False)
class Scene:
    """A simulated (or recorded) scene: road map, tracks, and which agent is the ego."""

    road_map: RoadMap
    tracks: Tracks
    ego_index: int
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not 0 <= self.ego_index < max(self.tracks.num_agents, 1):
            raise ConfigError(f"ego_index {self.ego_index} out of range")

    def to_arrays(self) -> dict[str, np.ndarray]:
        tr = self.tracks
        meta = {
            "schema_version": SCENE_SCHEMA_VERSION,
            "ids": list(tr.ids),
            "dt": tr.dt,
            "ego_index": self.ego_index,
            "metadata": self.metadata,
        }
        arrays = self.road_map.to_arrays("map/")
        arrays.update(
            {
                "scene/meta": np.frombuffer(json.dumps(meta, sort_keys=True).encode(), np.uint8),
                "tracks/position": tr.position.astype(np.float64),
                "tracks/heading": tr.heading.astype(np.float64),
                "tracks/velocity": tr.velocity.astype(np.float64),
                "tracks/size": tr.size.astype(np.float64),
                "tracks/agent_type": tr.agent_type.astype(np.int8),
                "tracks/valid": tr.valid.astype(bool),
            }
        )
        return arrays

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> Scene:
        try:
            meta = json.loads(bytes(arrays["scene/meta"]).decode())
        except KeyError:
            raise InputFileError("not a simbench scene file (no scene/meta)") from None
        if meta.get("schema_version") != SCENE_SCHEMA_VERSION:
            raise InputFileError(
                f"scene schema version {meta.get('schema_version')} is not supported "
                f"(expected {SCENE_SCHEMA_VERSION})"
            )
        tracks = Tracks(
            ids=tuple(meta["ids"]),
            position=arrays["tracks/position"],
            heading=arrays["tracks/heading"],
            velocity=arrays["tracks/velocity"],
            size=arrays["tracks/size"],
            agent_type=arrays["tracks/agent_type"],
            valid=arrays["tracks/valid"],
            dt=meta["dt"],
        )
        return cls(RoadMap.from_arrays(arrays, "map/"), tracks, meta["ego_index"], meta["metadata"])

    def save(self, path: str | Path) -> None:
        """Atomic, pickle-free .npz; equal scenes give equal bytes."""
        atomic_savez(path, self.to_arrays())

    @classmethod
    def load(cls, path: str | Path) -> Scene:
        return cls.from_arrays(load_npz(path))
