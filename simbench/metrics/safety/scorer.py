"""`EpisodeScorer`: runs the registered safety metrics over an episode and adds the
composite score (`composite_score`, see `simbench.metrics.safety`)."""

from __future__ import annotations

from collections.abc import Iterable

from simbench.metrics.road_context import RoadContext
from simbench.metrics.safety.base import SAFETY_METRICS, SafetyFrame

PROGRESS_TARGET = 0.5
COMPOSITE_WEIGHTS = {"progress": 5.0, "ttc": 5.0, "comfort": 2.0, "lane": 2.0}


def composite_score(summary: dict[str, float], duration_s: float) -> float:
    """The composite score of an episode summary (see the module docstring), in [0, 1]."""
    gate = (1.0 - summary["collision"]) * (1.0 - summary["offroad"])
    terms = {
        "progress": min(1.0, max(0.0, summary["progress_ratio"] / PROGRESS_TARGET)),
        "ttc": 1.0 - min(1.0, summary["ttc_below_s"] / max(duration_s, 1e-9)),
        "comfort": summary["comfort_ratio"],
        "lane": summary["lane_keeping"],
    }
    total = sum(COMPOSITE_WEIGHTS.values())
    return gate * sum(COMPOSITE_WEIGHTS[k] * v for k, v in terms.items()) / total


class EpisodeScorer:
    """Runs the metrics `names` (default: all registered) over one episode."""

    def __init__(self, names: Iterable[str] | None = None) -> None:
        names = SAFETY_METRICS.names() if names is None else list(names)
        self.metrics = [SAFETY_METRICS.get(n)() for n in names]
        self._duration = 0.0

    def reset(self, road: RoadContext, dt: float) -> None:
        self._dt = dt
        self._duration = 0.0
        for m in self.metrics:
            m.reset(road, dt)

    def update(self, frame: SafetyFrame) -> dict[str, float]:
        self._duration += self._dt
        out: dict[str, float] = {}
        for m in self.metrics:
            out.update(m.update(frame))
        return out

    def summary(self) -> dict[str, float]:
        out: dict[str, float] = {"duration_s": self._duration}
        for m in self.metrics:
            out.update(m.summary())
        needed = {"collision", "offroad", "progress_ratio", "ttc_below_s", "comfort_ratio"}
        if needed | {"lane_keeping"} <= set(out):
            out["score"] = composite_score(out, self._duration)
        return out


__all__ = ["COMPOSITE_WEIGHTS", "PROGRESS_TARGET", "EpisodeScorer", "composite_score"]
