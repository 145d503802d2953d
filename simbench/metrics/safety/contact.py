"""Contact with other vehicles: ``collision`` (oriented boxes overlap) and ``ttc`` (time to
collision under constant velocity); see `simbench.metrics.safety`."""

from __future__ import annotations

import numpy as np

from simbench.metrics.boxes import TTC_HORIZON_S, overlapping, time_to_collision
from simbench.metrics.road_context import RoadContext
from simbench.metrics.safety.base import SAFETY_METRICS, SafetyFrame, SafetyMetric

TTC_THRESHOLD_S = 1.5


@SAFETY_METRICS.register("collision")
class Collision(SafetyMetric):
    name = "collision"

    def reset(self, road: RoadContext, dt: float) -> None:
        super().reset(road, dt)
        self._first = -1.0

    def update(self, frame: SafetyFrame) -> dict[str, float]:
        hit = overlapping(frame.ego_box, frame.agent_boxes)
        if hit.any() and self._first < 0:
            self._first = frame.time
        return {"collision": float(hit.any()), "collided_agents": float(hit.sum())}

    def summary(self) -> dict[str, float]:
        return {"collision": float(self._first >= 0), "collision_time_s": self._first}


@SAFETY_METRICS.register("ttc")
class TimeToCollision(SafetyMetric):
    name = "ttc"

    def reset(self, road: RoadContext, dt: float) -> None:
        super().reset(road, dt)
        self._min = TTC_HORIZON_S
        self._below = 0

    def update(self, frame: SafetyFrame) -> dict[str, float]:
        ego = frame.ego_box
        rel = frame.agent_boxes[:, :2] - ego[:2]
        ahead = rel @ np.array([np.cos(ego[2]), np.sin(ego[2])]) > 0.0
        ttc = TTC_HORIZON_S
        if ahead.any():
            ttc = float(
                time_to_collision(
                    ego, frame.ego_velocity, frame.agent_boxes[ahead], frame.agent_velocity[ahead]
                ).min()
            )
        self._min = min(self._min, ttc)
        self._below += ttc < TTC_THRESHOLD_S
        return {"ttc_s": ttc}

    def summary(self) -> dict[str, float]:
        return {"min_ttc_s": self._min, "ttc_below_s": self._below * self.dt}


__all__ = ["TTC_THRESHOLD_S", "Collision", "TimeToCollision"]
