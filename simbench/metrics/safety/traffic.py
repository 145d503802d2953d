"""``traffic``: other vehicles in the ego's patch, and the sparse-traffic warning
(`simbench.traffic.density`); see `simbench.metrics.safety`."""

from __future__ import annotations

from simbench.metrics.road_context import RoadContext
from simbench.metrics.safety.base import SAFETY_METRICS, SafetyFrame, SafetyMetric
from simbench.traffic.density import (
    ALONE_WARN_S,
    DEFAULT_ADVICE,
    in_patch,
    warn_sparse_traffic,
)


@SAFETY_METRICS.register("traffic")
class TrafficNearby(SafetyMetric):
    name = "traffic"
    # What to change, saying what is set (`simbench.traffic.density.demand_advice`); the env
    # sets it from its backend's traffic config.
    advice: str = DEFAULT_ADVICE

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
            warn_sparse_traffic(self.advice)  # once per run (see there)
        return {"agents_in_patch": float(n)}

    def summary(self) -> dict[str, float]:
        mean = self._count / self._steps if self._steps else 0.0
        return {"agents_in_patch_mean": mean, "alone_max_s": self._longest * self.dt}


__all__ = ["TrafficNearby"]
