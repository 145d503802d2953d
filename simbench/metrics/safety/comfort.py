"""``comfort``: nuPlan's comfort bounds on centred Savitzky–Golay derivatives of the ego's
speed and heading; see `simbench.metrics.safety`."""

from __future__ import annotations

from collections import deque

import numpy as np
from scipy.signal import savgol_coeffs

from simbench.metrics.road_context import RoadContext
from simbench.metrics.safety.base import SAFETY_METRICS, SafetyFrame, SafetyMetric

# nuPlan's ego_is_comfortable thresholds.
COMFORT_BOUNDS = {
    "lon_accel": (-4.05, 2.40),
    "lat_accel": (-4.89, 4.89),
    "lon_jerk": (-4.13, 4.13),
    "yaw_rate": (-0.95, 0.95),
    "yaw_accel": (-1.93, 1.93),
}


@SAFETY_METRICS.register("comfort")
class Comfort(SafetyMetric):
    name = "comfort"
    WINDOW = 7
    ORDER = 2

    def reset(self, road: RoadContext, dt: float) -> None:
        super().reset(road, dt)
        w, p = self.WINDOW, self.ORDER
        # Centred Savitzky-Golay (end-point fits overshoot): derivatives at the window's
        # middle sample, 0.3 s before the newest.
        self._d1 = savgol_coeffs(w, p, deriv=1, delta=dt, pos=w // 2, use="dot")
        self._d2 = savgol_coeffs(w, p, deriv=2, delta=dt, pos=w // 2, use="dot")
        self._speed: deque[float] = deque(maxlen=w)
        self._yaw: deque[float] = deque(maxlen=w)
        self._steps = 0
        self._ok = 0

    def update(self, frame: SafetyFrame) -> dict[str, float]:
        self._speed.append(frame.ego_speed)
        yaw = float(frame.ego_box[2])
        if self._yaw:  # unwrap against the previous sample
            yaw = self._yaw[-1] + float((yaw - self._yaw[-1] + np.pi) % (2 * np.pi) - np.pi)
        self._yaw.append(yaw)
        values = {k: 0.0 for k in COMFORT_BOUNDS}
        if len(self._speed) == self.WINDOW:
            v, psi = np.array(self._speed), np.array(self._yaw)
            values = {
                "lon_accel": float(self._d1 @ v),
                "lat_accel": float(v[self.WINDOW // 2] * (self._d1 @ psi)),
                "lon_jerk": float(self._d2 @ v),
                "yaw_rate": float(self._d1 @ psi),
                "yaw_accel": float(self._d2 @ psi),
            }
        ok = all(lo <= values[k] <= hi for k, (lo, hi) in COMFORT_BOUNDS.items())
        self._steps += 1
        self._ok += ok
        return {"comfortable": float(ok), **{f"{k}": v for k, v in values.items()}}

    def summary(self) -> dict[str, float]:
        ratio = self._ok / self._steps if self._steps else 1.0
        return {"comfort_ratio": ratio, "comfortable": float(self._ok == self._steps)}


__all__ = ["COMFORT_BOUNDS", "Comfort"]
