"""The planner's candidate trajectories: lateral offsets × target speeds along the reference
path, and their comfort terms (see `simbench.env.planner`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from simbench.env.planner import PlannerConfig

DT = 0.1  # s, the env step


def candidates(
    ref: np.ndarray,
    s_ref: np.ndarray,
    s0: float,
    d0: float,
    heading0: float,
    speed: float,
    desired: float,
    horizon: int,
    cfg: PlannerConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Candidate trajectories: paths (C, T, 2) ego frame at t = 0.1 … T·0.1 s, speeds (C, T),
    target offsets (C,), target speeds (C,); C = offsets × (speed factors + 1).

    Per offset, the speed factors reach their target within `accel_time_s`, and one more
    candidate brakes to a stop at `max_decel`: without it the hardest braking on offer is
    the gentle stop (v / accel_time_s, 3 m/s² from 6 m/s), which stops only after v · 1 s and
    rear-ends a queue that appears closer."""
    factors = candidate_factors(cfg)
    offsets = np.repeat(np.asarray(cfg.lateral_offsets, np.float64), len(factors))
    targets = np.tile(factors, len(cfg.lateral_offsets)) * desired
    hard = np.tile(np.arange(len(factors)) == len(factors) - 1, len(cfg.lateral_offsets))
    t = np.arange(1, horizon + 1) * DT
    rate = np.clip((targets - speed) / cfg.accel_time_s, -cfg.max_decel, cfg.max_accel)
    rate = np.where(hard, -cfg.max_decel, rate)
    v = speed + rate[:, None] * t
    v = np.where(
        rate[:, None] >= 0, np.minimum(v, targets[:, None]), np.maximum(v, targets[:, None])
    )
    v = np.maximum(v, 0.0)
    s = s0 + np.cumsum(
        0.5 * (np.concatenate([np.full((len(v), 1), speed), v[:, :-1]], 1) + v) * DT, 1
    )
    # Quintic lateral profile d(τ), τ = t / T_lat: from (d0, ḋ0, 0) to (d_T, 0, 0).
    big_t = cfg.lateral_time_s
    d_dot0 = speed * np.sin(-heading0)
    tau = np.minimum(t / big_t, 1.0)
    h = big_t * d_dot0
    poly = _quintic(tau)  # (4, T): basis for d0, v0·T, d_T
    d = d0 * poly[0] + h * poly[1] + offsets[:, None] * poly[2]
    xs = np.interp(s, s_ref, ref[:, 0])
    ys = np.interp(s, s_ref, ref[:, 1])
    tangent = np.gradient(ref, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    tx = np.interp(s, s_ref, tangent[:, 0])
    ty = np.interp(s, s_ref, tangent[:, 1])
    norm = np.maximum(np.hypot(tx, ty), 1e-9)
    paths = np.stack([xs - d * ty / norm, ys + d * tx / norm], -1)
    return paths, v, offsets, targets


def candidate_factors(cfg: PlannerConfig) -> np.ndarray:
    """The speed factors of one offset's candidates: `cfg.speed_factors`, then 0 for the
    hard stop (see `candidates`)."""
    return np.asarray([*cfg.speed_factors, 0.0], np.float64)


def _quintic(tau: np.ndarray) -> np.ndarray:
    """Basis of the quintic with d(0) = a, d'(0) = b (per unit τ), d''(0) = 0, d(1) = c,
    d'(1) = d''(1) = 0: rows for a, b, c. d = a·B0 + b·B1 + c·B2."""
    t3, t4, t5 = tau**3, tau**4, tau**5
    blend = 10 * t3 - 15 * t4 + 6 * t5  # 0 -> 1 with zero end derivatives
    b1 = tau - 6 * t3 + 8 * t4 - 3 * t5
    return np.stack([1.0 - blend, b1, blend])


def _lateral_accel(paths: np.ndarray) -> np.ndarray:
    """Peak |acceleration normal to the path| (C,) from second differences, m/s²."""
    p = np.concatenate([np.zeros((len(paths), 1, 2)), paths], 1)
    vel = np.diff(p, axis=1) / DT
    acc = np.diff(vel, axis=1) / DT
    v = vel[:, 1:]
    speed = np.maximum(np.linalg.norm(v, axis=-1), 1e-6)
    normal = np.abs(v[..., 0] * acc[..., 1] - v[..., 1] * acc[..., 0]) / speed
    return normal.max(1) if normal.shape[1] else np.zeros(len(paths))


def _longitudinal_accel(speeds: np.ndarray, speed: float) -> np.ndarray:
    """Peak |dv/dt| (C,) of the speed profiles."""
    v = np.concatenate([np.full((len(speeds), 1), speed), speeds], 1)
    return np.abs(np.diff(v, axis=1)).max(1) / DT
