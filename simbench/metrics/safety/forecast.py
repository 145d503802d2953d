"""``forecast``: minADE / minFDE / MR of the forecasts issued at each step, scored once their
future has happened; see `simbench.metrics.safety`."""

from __future__ import annotations

from collections import deque

import numpy as np

from simbench.metrics.forecast import ForecastMetrics
from simbench.metrics.road_context import RoadContext
from simbench.metrics.safety.base import (
    SAFETY_METRICS,
    ForecastRecord,
    SafetyFrame,
    SafetyMetric,
)


@SAFETY_METRICS.register("forecast")
class ForecastAccuracy(SafetyMetric):
    """Buffers each step's forecasts and the agents' positions; scores a forecast once its F
    future steps have happened."""

    name = "forecast"

    def reset(self, road: RoadContext, dt: float) -> None:
        super().reset(road, dt)
        self._metrics = ForecastMetrics()
        self._pending: deque[tuple[int, ForecastRecord]] = deque()
        self._positions: deque[tuple[np.ndarray, np.ndarray]] = deque()
        self._step = -1

    def update(self, frame: SafetyFrame) -> dict[str, float]:
        self._step += 1
        order = np.argsort(frame.agent_ids, kind="stable")
        self._positions.append((frame.agent_ids[order], frame.agent_boxes[order, :2]))
        if frame.forecast is not None and len(frame.forecast.ids):
            self._pending.append((self._step, frame.forecast))
        horizon = max((r.loc.shape[2] for _, r in self._pending), default=0)
        while len(self._positions) > horizon + 1:
            self._positions.popleft()
        out: dict[str, float] = {"forecast_count": 0.0}
        while (
            self._pending and self._step - self._pending[0][0] >= self._pending[0][1].loc.shape[2]
        ):
            _, record = self._pending.popleft()
            f = record.loc.shape[2]
            frames = list(self._positions)[-f:]
            target, valid = _gather(frames, record.ids)
            before = self._metrics.count
            self._metrics.update(record.loc, target, valid)
            if self._metrics.count > before:
                ade, fde = self._metrics.latest()
                out = {
                    "forecast_count": float(len(ade)),
                    "forecast_minADE": float(ade.mean()),
                    "forecast_minFDE": float(fde.mean()),
                    "forecast_MR": float((fde > self._metrics.miss_threshold).mean()),
                }
        return out

    def summary(self) -> dict[str, float]:
        m = self._metrics.compute()
        return {
            "forecast_minADE": m["minADE"],
            "forecast_minFDE": m["minFDE"],
            "forecast_MR": m["MR"],
            "forecast_count": float(m["count"]),
        }


def _gather(
    frames: list[tuple[np.ndarray, np.ndarray]], ids: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Positions (A, F, 2) and validity (A, F) of agents `ids` over `frames` (sorted ids,
    positions): one search over the frames' concatenated (frame, id) keys, which are sorted
    because each frame's ids are."""
    target = np.zeros((len(ids), len(frames), 2))
    sizes = [len(sorted_ids) for sorted_ids, _ in frames]
    if not len(ids) or not sum(sizes):
        return target, np.zeros((len(ids), len(frames)), bool)
    keys = np.concatenate([sorted_ids for sorted_ids, _ in frames])
    lo = min(int(keys.min()), int(ids.min()))
    span = max(int(keys.max()), int(ids.max())) - lo + 1
    keys = keys - lo + np.repeat(np.arange(len(frames)) * span, sizes)
    query = (ids - lo)[:, None] + np.arange(len(frames))[None] * span  # (A, F)
    j = np.minimum(np.searchsorted(keys, query), len(keys) - 1)
    valid = keys[j] == query
    target[valid] = np.concatenate([pos for _, pos in frames])[j[valid]]
    return target, valid


__all__ = ["ForecastAccuracy"]
