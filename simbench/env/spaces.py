"""The env's observation and action spaces, fixed by the config.

Observation (a `gymnasium.spaces.Dict`; E = max_map_elements, N = points per element,
R = map_rank, A = max_agents, K = num_modes, F = horizon steps, S = max_signals; ego frame:
x forward, y left, metres; float32 unless stated):

====================  ==============  ========================================================
key                   shape           content
====================  ==============  ========================================================
ego                   (7,)            speed m/s, acceleration m/s², steering rad, yaw rate
                                      rad/s, lane speed limit m/s, length m, width m
route                 (2,)            navigation waypoint 25 m ahead on the route
map_class             (E,) int64      `MapClass` of each element (0 where padded)
map_score             (E,)            confidence in [0, 1]
map_mask              (E,) int8       1 for real elements, nearest to the ego first
map_points            (E, N, 2)       point means
map_point_cov         (E, N, 2, 2)    per-point marginal covariances, m²
map_lowrank           (E, N, 2, R)    rows of the low-rank factor L (m); D = diag(cov) − ΣL²
agent_mask            (A,) int8       1 for real agents, nearest first
agent_size            (A, 2)          length, width
forecast_loc          (A, K, F, 2)    mode means of future positions (0.1 s … F·0.1 s)
forecast_prob         (A, K)          mode probabilities
forecast_scale        (A, K, F, 2)    Laplace scales along x and y
agent_state           (A, 5)          [x, y, yaw, vx, vy] now (only with include_agent_states)
signal_mask           (S,) int8       1 for traffic-light stop lines on the route ahead (within
                                      100 m, nearest first)
signal_state          (S,) int64      `SIGNAL_STATES` index: 0 red, 1 yellow, 2 green, 3 off
signal_points         (S, 2)          the stop line's centre (end of the approach lane)
signal_distance       (S,)            metres to it along the route
====================  ==============  ========================================================

S = max_signals. Signals come from the SUMO backend's traffic lights
(`simbench.env.backends.signals`); other backends leave them empty.

Action: Box([−max_brake, −max_steer], [max_accel, max_steer]) float32 — longitudinal
acceleration (m/s²) and front steering angle (rad) of the bicycle model.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from simbench.env.config import ClosedLoopConfig
from simbench.perception.config import NUM_CLASSES
from simbench.traffic.signals import SIGNAL_STATES

EGO_FIELDS = ("speed", "accel", "steering", "yaw_rate", "speed_limit", "length", "width")


POSITION_BOUND = 1e4  # metres: generous finite bounds (values are clipped into them)
SCALE_BOUND = 1e4


def _box(shape: tuple[int, ...], low: float, high: float) -> spaces.Box:
    return spaces.Box(low=low, high=high, shape=shape, dtype=np.float32)


def observation_space(cfg: ClosedLoopConfig, num_points: int) -> spaces.Dict:
    e, n, r = cfg.max_map_elements, num_points, cfg.map_rank
    a, k, f = cfg.max_agents, cfg.num_modes, cfg.future_steps
    act = cfg.action
    speed = cfg.kinematics.max_speed
    rate = speed / (0.5 * cfg.kinematics.wheelbase)  # yaw rate bound of the bicycle model
    ego_low = [0.0, -act.max_brake, -act.max_steer, -rate, 0.0, 0.0, 0.0]
    ego_high = [speed, act.max_accel, act.max_steer, rate, 100.0, 50.0, 50.0]
    p, s = POSITION_BOUND, SCALE_BOUND
    items: dict[str, spaces.Space] = {
        "ego": spaces.Box(np.array(ego_low, np.float32), np.array(ego_high, np.float32)),
        "route": _box((2,), -p, p),
        "map_class": spaces.Box(0, NUM_CLASSES - 1, (e,), np.int64),
        "map_score": _box((e,), 0.0, 1.0),
        "map_mask": spaces.MultiBinary(e),
        "map_points": _box((e, n, 2), -p, p),
        "map_point_cov": _box((e, n, 2, 2), -s, s),
        "map_lowrank": _box((e, n, 2, r), -s, s),
        "agent_mask": spaces.MultiBinary(a),
        "agent_size": _box((a, 2), 0.0, 50.0),
        "forecast_loc": _box((a, k, f, 2), -p, p),
        "forecast_prob": _box((a, k), 0.0, 1.0),
        "forecast_scale": _box((a, k, f, 2), 0.0, s),
    }
    if cfg.include_agent_states:
        items["agent_state"] = _box((a, 5), -p, p)
    g = cfg.max_signals
    items["signal_mask"] = spaces.MultiBinary(g)
    items["signal_state"] = spaces.Box(0, len(SIGNAL_STATES) - 1, (g,), np.int64)
    items["signal_points"] = _box((g, 2), -p, p)
    items["signal_distance"] = _box((g,), 0.0, p)
    return spaces.Dict(items)


def action_space(cfg: ClosedLoopConfig) -> spaces.Box:
    act = cfg.action
    return spaces.Box(
        low=np.array([-act.max_brake, -act.max_steer], np.float32),
        high=np.array([act.max_accel, act.max_steer], np.float32),
        dtype=np.float32,
    )


def empty_observation(space: spaces.Dict) -> dict[str, np.ndarray]:
    """Zero arrays for every key of `space` (fresh objects)."""
    return {key: np.zeros(s.shape, s.dtype) for key, s in space.spaces.items()}


Bounds = list[tuple[str, Any, Any]]


def float_bounds(space: spaces.Dict) -> Bounds:
    """(key, low, high) of the float32 Boxes of `space`, a bound that is the same everywhere
    as one float32 scalar (clipping against a scalar is several times faster than against an
    array of the observation's size; the result is the same). The env computes them once."""
    out = []
    for key, sub in space.spaces.items():
        if isinstance(sub, spaces.Box) and sub.dtype == np.float32:
            low, high = sub.low, sub.high
            if low.size and (low == low.flat[0]).all():
                low = low.dtype.type(low.flat[0])
            if high.size and (high == high.flat[0]).all():
                high = high.dtype.type(high.flat[0])
            out.append((key, low, high))
    return out


def clip_observation(obs: dict[str, np.ndarray], bounds: Bounds) -> dict[str, np.ndarray]:
    """Clip the entries of `obs` named in `bounds` (`float_bounds` of its space) into them, in
    place (float32 rounding and far-off values must not leave the space)."""
    for key, low, high in bounds:
        np.clip(obs[key], low, high, out=obs[key])
    return obs


__all__ = [
    "EGO_FIELDS",
    "POSITION_BOUND",
    "SCALE_BOUND",
    "action_space",
    "clip_observation",
    "empty_observation",
    "float_bounds",
    "observation_space",
]
