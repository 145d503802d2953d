"""The ego's kinematic bicycle model (centre-of-mass reference, slip angle β).

State (x, y, yaw, v): the vehicle centre in metres (world frame), heading in radians, speed
along the heading in m/s (never negative: the model has no reverse gear). Inputs: longitudinal
acceleration a (m/s²) and front steering angle δ (rad). With the centre halfway between the
axles (l_r = wheelbase / 2),

    β = atan(l_r / L · tan δ),   ẋ = v cos(ψ + β),   ẏ = v sin(ψ + β),   ψ̇ = v / l_r · sin β,
    v̇ = a,

integrated with the midpoint rule over one step (second order; at 10 Hz and urban speeds the
position error against a fine integration is below a centimetre per step). Vectorised: every
argument may carry leading batch dimensions, so the planner can roll candidates out with it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simbench.config import check_range

DEFAULT_WHEELBASE_M = 2.7


@dataclass(frozen=True)
class BicycleModel:
    """wheelbase: L, metres; max_speed: cap on v, m/s."""

    wheelbase: float = DEFAULT_WHEELBASE_M
    max_speed: float = 40.0

    def __post_init__(self) -> None:
        check_range("kinematics.wheelbase", self.wheelbase, 0.5, 10.0)
        check_range("kinematics.max_speed", self.max_speed, 0.0, 100.0, lo_open=True)

    def slip_angle(self, steering: np.ndarray | float) -> np.ndarray:
        """β (rad) of the centre's velocity off the heading, for steering δ (rad)."""
        return np.arctan(0.5 * np.tan(steering))

    def yaw_rate(self, speed: np.ndarray | float, steering: np.ndarray | float) -> np.ndarray:
        """ψ̇ (rad/s) at speed v (m/s) and steering δ (rad)."""
        return np.asarray(speed) / (0.5 * self.wheelbase) * np.sin(self.slip_angle(steering))

    def step(
        self,
        state: np.ndarray,
        accel: np.ndarray | float,
        steering: np.ndarray | float,
        dt: float,
    ) -> np.ndarray:
        """Advance `state` (..., 4) = (x, y, yaw, v) by `dt` seconds under constant inputs.

        accel (...) m/s², steering (...) rad. Returns the new (..., 4) state; the speed is
        clipped to [0, max_speed] (braking to a stop holds the vehicle there).
        """
        state = np.asarray(state, dtype=np.float64)
        x, y, yaw, v = (state[..., i] for i in range(4))
        v_end = np.clip(v + np.asarray(accel) * dt, 0.0, self.max_speed)
        v_mid = 0.5 * (v + v_end)
        beta = self.slip_angle(steering)
        rate = v_mid / (0.5 * self.wheelbase) * np.sin(beta)
        yaw_mid = yaw + 0.5 * dt * rate
        course = yaw_mid + beta
        out = np.empty(np.broadcast_shapes(state.shape, (*np.shape(v_end), 4)))
        out[..., 0] = x + dt * v_mid * np.cos(course)
        out[..., 1] = y + dt * v_mid * np.sin(course)
        out[..., 2] = (yaw + dt * rate + np.pi) % (2 * np.pi) - np.pi
        out[..., 3] = v_end
        return out

    def velocity(self, state: np.ndarray, steering: np.ndarray | float) -> np.ndarray:
        """World velocity (..., 2) m/s of the centre: speed along heading + slip angle."""
        state = np.asarray(state, dtype=np.float64)
        course = state[..., 2] + self.slip_angle(steering)
        return state[..., 3, None] * np.stack([np.cos(course), np.sin(course)], -1)


__all__ = ["DEFAULT_WHEELBASE_M", "BicycleModel"]
