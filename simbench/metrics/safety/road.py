"""The ego on the road: ``offroad``, ``lane_deviation``, ``progress`` and ``red_light``; see
`simbench.metrics.safety`."""

from __future__ import annotations

import numpy as np

from simbench.metrics.road_context import RoadContext
from simbench.metrics.safety.base import SAFETY_METRICS, SafetyFrame, SafetyMetric

LANE_KEEPING_M = 1.0


@SAFETY_METRICS.register("offroad")
class Offroad(SafetyMetric):
    name = "offroad"

    def reset(self, road: RoadContext, dt: float) -> None:
        super().reset(road, dt)
        self._steps = 0

    def update(self, frame: SafetyFrame) -> dict[str, float]:
        out = bool(self.road.outside(frame.ego_box))
        self._steps += out
        return {"offroad": float(out)}

    def summary(self) -> dict[str, float]:
        return {"offroad": float(self._steps > 0), "offroad_time_s": self._steps * self.dt}


@SAFETY_METRICS.register("lane_deviation")
class LaneDeviation(SafetyMetric):
    name = "lane_deviation"

    def reset(self, road: RoadContext, dt: float) -> None:
        super().reset(road, dt)
        self._values: list[float] = []

    def update(self, frame: SafetyFrame) -> dict[str, float]:
        self._values.append(frame.lane.distance)
        return {"lane_deviation_m": frame.lane.distance}

    def summary(self) -> dict[str, float]:
        v = np.array(self._values)
        if len(v) == 0:
            return {"lane_deviation_mean_m": 0.0, "lane_deviation_max_m": 0.0, "lane_keeping": 1.0}
        return {
            "lane_deviation_mean_m": float(v.mean()),
            "lane_deviation_max_m": float(v.max()),
            "lane_keeping": float((v <= LANE_KEEPING_M).mean()),
        }


@SAFETY_METRICS.register("progress")
class Progress(SafetyMetric):
    name = "progress"

    def reset(self, road: RoadContext, dt: float) -> None:
        super().reset(road, dt)
        self._progress = 0.0
        self._reference = 0.0

    def update(self, frame: SafetyFrame) -> dict[str, float]:
        course = np.arctan2(frame.ego_velocity[1], frame.ego_velocity[0])
        step = frame.ego_speed * self.dt * float(np.cos(course - frame.lane.heading))
        self._progress += step
        self._reference += frame.lane.speed_limit * self.dt
        return {"progress_m": self._progress, "progress_step_m": step}

    def summary(self) -> dict[str, float]:
        ratio = self._progress / self._reference if self._reference > 0 else 0.0
        return {"progress_m": self._progress, "progress_ratio": ratio}


@SAFETY_METRICS.register("red_light")
class RedLight(SafetyMetric):
    name = "red_light"

    def reset(self, road: RoadContext, dt: float) -> None:
        super().reset(road, dt)
        self._count = 0

    def update(self, frame: SafetyFrame) -> dict[str, float]:
        self._count += frame.ran_red_light
        return {"ran_red_light": float(frame.ran_red_light)}

    def summary(self) -> dict[str, float]:
        return {"red_light": float(self._count > 0), "red_light_violations": float(self._count)}


__all__ = ["LANE_KEEPING_M", "LaneDeviation", "Offroad", "Progress", "RedLight"]
