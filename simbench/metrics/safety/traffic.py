"""``traffic``: other vehicles in the ego's patch, and the sparse-traffic warning
(`simbench.traffic.density`); see `simbench.metrics.safety`."""

from __future__ import annotations

import warnings

from simbench.metrics.road_context import RoadContext
from simbench.metrics.safety.base import SAFETY_METRICS, SafetyFrame, SafetyMetric
from simbench.traffic.density import ALONE_WARN_S, in_patch


@SAFETY_METRICS.register("traffic")
class TrafficNearby(SafetyMetric):
    name = "traffic"
    MESSAGE = (
        "the ego's 60 m x 30 m patch held no other vehicle for {:g} s: the traffic is too "
        "sparse for this network; {}"
    )
    ADVICE = (
        "set the env's traffic.vehicles_per_lane_km (sumo backend) for traffic that scales "
        "with the network"
    )
    # What to change, saying what is set (`simbench.traffic.density.demand_advice`); the env
    # sets it from its backend's traffic config.
    advice: str = ADVICE

    def reset(self, road: RoadContext, dt: float) -> None:
        super().reset(road, dt)
        self._steps = 0
        self._count = 0
        self._run = 0
        self._longest = 0

    def update(self, frame: SafetyFrame) -> dict[str, float]:
        n = int(in_patch(frame.ego_box, frame.agent_boxes[:, :2]).sum())
        self._steps += 1
        self._count += n
        self._run = 0 if n else self._run + 1
        self._longest = max(self._longest, self._run)
        if self._run == round(ALONE_WARN_S / self.dt):
            message = self.MESSAGE.format(ALONE_WARN_S, self.advice)
            warnings.warn(message, RuntimeWarning, stacklevel=2)
        return {"agents_in_patch": float(n)}

    def summary(self) -> dict[str, float]:
        mean = self._count / self._steps if self._steps else 0.0
        return {"agents_in_patch_mean": mean, "alone_max_s": self._longest * self.dt}


__all__ = ["TrafficNearby"]
