"""The contract of the safety metrics: the per-step input (`SafetyFrame`, `ForecastRecord`),
the `SafetyMetric` accumulator and its `SAFETY_METRICS` registry (`simbench.metrics.safety`)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from simbench.metrics.road_context import LaneMatch, RoadContext
from simbench.registry import Registry


@dataclass(frozen=True, eq=False)
class ForecastRecord:
    """Forecasts issued at one step, world frame: ids (A,) int64 agent ids; loc (A, K, F, 2)
    metres, positions at the F steps after this one."""

    ids: np.ndarray
    loc: np.ndarray


@dataclass(frozen=True, eq=False)
class SafetyFrame:
    """The world after one step, world frame.

    time: seconds since the episode started. ego_box (5,); ego_velocity (2,) m/s;
    ego_speed m/s; agent_ids (A,) int64 (stable within an episode); agent_boxes (A, 5);
    agent_velocity (A, 2) m/s; lane: the ego's `LaneMatch`; forecast: the forecasts issued
    at this step, if any; ran_red_light: the ego entered a traffic-light controlled
    connection on red at this step.
    """

    time: float
    ego_box: np.ndarray
    ego_velocity: np.ndarray
    ego_speed: float
    agent_ids: np.ndarray
    agent_boxes: np.ndarray
    agent_velocity: np.ndarray
    lane: LaneMatch
    forecast: ForecastRecord | None = None
    ran_red_light: bool = False


class SafetyMetric(ABC):
    """An accumulator over one episode; see the module docstring for the registered ones."""

    name: ClassVar[str]

    def reset(self, road: RoadContext, dt: float) -> None:
        self.road = road
        self.dt = dt

    @abstractmethod
    def update(self, frame: SafetyFrame) -> dict[str, float]:
        """This step's values (finite floats)."""

    @abstractmethod
    def summary(self) -> dict[str, float]:
        """The episode's values."""


SAFETY_METRICS: Registry[type[SafetyMetric]] = Registry("safety metric")


__all__ = ["SAFETY_METRICS", "ForecastRecord", "SafetyFrame", "SafetyMetric"]
