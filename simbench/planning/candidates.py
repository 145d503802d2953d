"""The planner's candidate trajectories: lateral offsets × target speeds along the reference
path, and their comfort terms (see `simbench.planning.lane`)."""

from __future__ import annotations

import numpy as np

from simbench.planning import kernels
from simbench.planning.config import PlannerConfig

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
    tangent = kernels.gradient(ref)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    paths, v = kernels.candidate_paths(
        ref, s_ref, tangent, s0, d0, heading0, speed, offsets, targets, hard, horizon, DT,
        cfg.accel_time_s, cfg.max_decel, cfg.max_accel, cfg.lateral_time_s,
    )  # fmt: skip
    return paths, v, offsets, targets


def candidate_factors(cfg: PlannerConfig) -> np.ndarray:
    """The speed factors of one offset's candidates: `cfg.speed_factors`, then 0 for the
    hard stop (see `candidates`)."""
    return np.asarray([*cfg.speed_factors, 0.0], np.float64)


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
