"""Closed-loop driving scores: small registered accumulators, per step and per episode.

Every metric is a `SafetyMetric` registered in `SAFETY_METRICS`: ``reset(road, dt)`` at the
start of an episode, ``update(frame) -> {name: value}`` once per 0.1 s step (these values go
to the env's ``info["metrics"]``), ``summary() -> {name: value}`` at the end. `EpisodeScorer`
runs a set of them and adds the composite score. Geometry is in the world frame (metres,
radians); boxes are ``[x, y, yaw, length, width]`` around the vehicle centre.

Metrics (per episode):

- ``collision``: 1 if the ego's box ever overlaps another vehicle's (oriented boxes, separating
  axis test, vectorised over agents); ``collision_time_s`` of the first one (-1 if none).
- ``ttc``: time to collision under constant velocity (both boxes keep their heading and velocity;
  τ = 0.1 … 3.0 s in 0.1 s steps; capped at the 3 s horizon when no overlap is predicted).
  Agents whose centre is behind the ego's centre are ignored (nuPlan's at-fault convention:
  a follower closing in is not the ego's hazard). ``min_ttc_s`` and ``ttc_below_s``, the
  time spent with TTC < 1.5 s.
- ``offroad``: 1 if a corner of the ego's box ever leaves the ground-truth drivable area by
  more than 0.3 m (nuPlan's drivable-area tolerance); ``offroad_time_s``.
- ``lane_deviation``: distance of the ego centre to the nearest ground-truth centerline
  (heading-aware match, see `RoadContext.match`), mean and max; ``lane_keeping`` is the
  fraction of steps with a deviation ≤ 1 m.
- ``progress``: metres driven along the matched lane's direction (v·dt·cos of the heading
  error, summed); ``progress_ratio`` divides by the distance at the lane speed limit.
- ``comfort``: nuPlan's comfort bounds on centred Savitzky–Golay derivatives (window 0.7 s,
  order 2, so a step's values describe the ego 0.3 s earlier; the first 6 steps count as
  comfortable) of the ego's speed and heading — longitudinal acceleration in
  [−4.05, 2.40] m/s², |lateral acceleration| ≤ 4.89 m/s², |longitudinal jerk| ≤ 4.13 m/s³,
  |yaw rate| ≤ 0.95 rad/s, |yaw acceleration| ≤ 1.93 rad/s²; ``comfort_ratio`` is the
  fraction of steps within all bounds.
- ``traffic``: other vehicles whose centre is in the ego's patch (the default BEV, 60 m x 30 m
  around the ego, ego frame): ``agents_in_patch_mean`` per step and ``alone_max_s``, the
  longest time with none. When that reaches `ALONE_WARN_S` (`simbench.traffic.density`), a
  `RuntimeWarning` (once per process) says the traffic is too sparse for the network.
- ``red_light``: 1 if the ego ever entered a traffic-light controlled connection (crossed its
  stop line) while its light was red (the env decides, `SafetyFrame.ran_red_light`);
  ``red_light_violations`` counts them.
- ``forecast``: minADE_K / minFDE_K / MR (`simbench.metrics.forecast`) of the forecasts issued
  at each step, scored F steps later against the positions the agents really reached; agents
  that left the simulation before then are not scored.

Composite score (nuPlan-like, in [0, 1])::

    score = (1 − collision) · (1 − offroad)
            · (5·progress + 5·ttc + 2·comfort + 2·lane) / 14

with progress = min(1, progress_ratio / 0.5) (half the speed limit on average counts as full
progress: traffic rarely allows more), ttc = 1 − ttc_below_s / duration, comfort =
comfort_ratio, lane = lane_keeping.
"""

from __future__ import annotations

import warnings
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from scipy.signal import savgol_coeffs

from simbench.metrics.boxes import (
    TTC_HORIZON_S,
    box_corners,
    boxes_overlap,
    overlapping,
    time_to_collision,
)
from simbench.metrics.forecast import ForecastMetrics
from simbench.metrics.road_context import LaneMatch, RoadContext
from simbench.registry import Registry
from simbench.traffic.density import ALONE_WARN_S, in_patch

TTC_THRESHOLD_S = 1.5
LANE_KEEPING_M = 1.0
PROGRESS_TARGET = 0.5
COMPOSITE_WEIGHTS = {"progress": 5.0, "ttc": 5.0, "comfort": 2.0, "lane": 2.0}
# nuPlan's ego_is_comfortable thresholds.
COMFORT_BOUNDS = {
    "lon_accel": (-4.05, 2.40),
    "lat_accel": (-4.89, 4.89),
    "lon_jerk": (-4.13, 4.13),
    "yaw_rate": (-0.95, 0.95),
    "yaw_accel": (-1.93, 1.93),
}


# --- per-step input -------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ForecastRecord:
    """Forecasts issued at one step, world frame: ids (A,) int64 agent ids; loc (A, K, F, 2)
    metres, positions at the F steps after this one."""

    ids: np.ndarray
    loc: np.ndarray


@dataclass(frozen=True, eq=False)
class SafetyFrame:
    """The world after one step, world frame.

    time: seconds since the episode started. ego_box (5,); ego_velocity (2,) m/s;
    ego_speed m/s; agent_ids (A,) int64 (stable within an episode); agent_boxes (A, 5);
    agent_velocity (A, 2) m/s; lane: the ego's `LaneMatch`; forecast: the forecasts issued
    at this step, if any; ran_red_light: the ego entered a traffic-light controlled
    connection on red at this step.
    """

    time: float
    ego_box: np.ndarray
    ego_velocity: np.ndarray
    ego_speed: float
    agent_ids: np.ndarray
    agent_boxes: np.ndarray
    agent_velocity: np.ndarray
    lane: LaneMatch
    forecast: ForecastRecord | None = None
    ran_red_light: bool = False


class SafetyMetric(ABC):
    """An accumulator over one episode; see the module docstring for the registered ones."""

    name: ClassVar[str]

    def reset(self, road: RoadContext, dt: float) -> None:
        self.road = road
        self.dt = dt

    @abstractmethod
    def update(self, frame: SafetyFrame) -> dict[str, float]:
        """This step's values (finite floats)."""

    @abstractmethod
    def summary(self) -> dict[str, float]:
        """The episode's values."""


SAFETY_METRICS: Registry[type[SafetyMetric]] = Registry("safety metric")


@SAFETY_METRICS.register("collision")
class Collision(SafetyMetric):
    name = "collision"

    def reset(self, road: RoadContext, dt: float) -> None:
        super().reset(road, dt)
        self._first = -1.0

    def update(self, frame: SafetyFrame) -> dict[str, float]:
        hit = overlapping(frame.ego_box, frame.agent_boxes)
        if hit.any() and self._first < 0:
            self._first = frame.time
        return {"collision": float(hit.any()), "collided_agents": float(hit.sum())}

    def summary(self) -> dict[str, float]:
        return {"collision": float(self._first >= 0), "collision_time_s": self._first}


@SAFETY_METRICS.register("ttc")
class TimeToCollision(SafetyMetric):
    name = "ttc"

    def reset(self, road: RoadContext, dt: float) -> None:
        super().reset(road, dt)
        self._min = TTC_HORIZON_S
        self._below = 0

    def update(self, frame: SafetyFrame) -> dict[str, float]:
        ego = frame.ego_box
        rel = frame.agent_boxes[:, :2] - ego[:2]
        ahead = rel @ np.array([np.cos(ego[2]), np.sin(ego[2])]) > 0.0
        ttc = TTC_HORIZON_S
        if ahead.any():
            ttc = float(
                time_to_collision(
                    ego, frame.ego_velocity, frame.agent_boxes[ahead], frame.agent_velocity[ahead]
                ).min()
            )
        self._min = min(self._min, ttc)
        self._below += ttc < TTC_THRESHOLD_S
        return {"ttc_s": ttc}

    def summary(self) -> dict[str, float]:
        return {"min_ttc_s": self._min, "ttc_below_s": self._below * self.dt}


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


@SAFETY_METRICS.register("traffic")
class TrafficNearby(SafetyMetric):
    name = "traffic"
    MESSAGE = (
        "the ego's 60 m x 30 m patch held no other vehicle for {:g} s: the traffic is too "
        "sparse for this network (a rate per network thins out on a large one); set the "
        "env's traffic.vehicles_per_lane_km (sumo backend) for traffic that scales with it"
    )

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
            warnings.warn(self.MESSAGE.format(ALONE_WARN_S), RuntimeWarning, stacklevel=2)
        return {"agents_in_patch": float(n)}

    def summary(self) -> dict[str, float]:
        mean = self._count / self._steps if self._steps else 0.0
        return {"agents_in_patch_mean": mean, "alone_max_s": self._longest * self.dt}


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


# --- episode scoring ------------------------------------------------------------------------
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


__all__ = [
    "COMFORT_BOUNDS",
    "SAFETY_METRICS",
    "EpisodeScorer",
    "ForecastRecord",
    "LaneMatch",
    "RoadContext",
    "SafetyFrame",
    "SafetyMetric",
    "box_corners",
    "boxes_overlap",
    "composite_score",
    "overlapping",
    "time_to_collision",
]
