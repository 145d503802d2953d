"""The built-in planner: follow the *estimated* lane, avoid the *forecast* agents, and weigh
both by their uncertainty. A policy object: ``LanePlanner(...).act(obs) -> action`` works on
the env's observation dict alone (ego frame), so it runs on any env with the same spaces.

Each call:

1. **Reference path** from the estimated map: the centerline whose projection of the ego is
   nearest and best aligned, chained with centerlines that continue from its end (cost =
   distance + 3 m/rad · |heading error| + 0.5 · distance of the chain from the navigation
   waypoint ``obs["route"]``, which picks the branch at junctions; lines are treated as
   undirected, since a mapper's polylines have no reliable direction), extended straight
   beyond the patch. Without a
   centerline: the nearest aligned divider or boundary, shifted by `lane_half_width` to the
   lane's centre (right-hand traffic: a line on the right is shifted left); without any line:
   straight ahead.
2. **Candidates**: every lateral offset from the reference × every target speed (a fraction
   of min(speed limit, `max_speed`, the curve speed √(a_lat,max / κ) of the path ahead)).
   Lateral motion is a quintic from the ego's current offset and lateral velocity to the
   target offset over `lateral_time_s`; speed changes at a constant rate clipped to
   [−max_decel, max_accel] until the target is reached; positions every 0.1 s for the
   forecast horizon F (Frenet → ego frame along the reference).
3. **Collision risk** against the forecast mixture: the ego and every agent are three discs
   along their axes that cover their boxes (an agent that stays put, whose heading its
   forecast does not tell, is taken parallel to the reference path, or to its reported yaw
   when the observation has agent states); for each candidate, agent,
   mode and time, the gap between the nearest discs is turned into an overlap probability
   with the mode's Laplace scales — 1 when the discs overlap, else exp(−gap / b), b the
   scale projected on the ego–agent direction (the Laplace tail mass beyond the gap,
   doubled) — and the risk is max over time of Σ_agents Σ_modes π·p, clipped to 1.
4. **Lane-departure risk** under the map distribution: S samples of every estimated boundary
   x = μ + √D ⊙ z₁ + L z₂ (low-rank + diagonal where the estimate has a factor, the diagonal
   alone otherwise, D = diag(marginal) − rowsum(L²)); a candidate leaves the road in a sample
   when one of its covering discs (+ margin) touches a sampled boundary segment; the risk is
   the mean over samples of 1 − t/T, t the first such time (so leaving sooner is worse, and
   where leaving is unavoidable — a dead end — braking still helps). Boundary segments that
   cannot be reached even at 4σ are pruned first.
5. **Cost** = w_col·collision + w_road·departure + w_prog·(1 − progress) + w_comf·comfort +
   w_off·|offset| / 1 m + w_switch·([offset ≠ previous] + [speed ≠ previous]), progress =
   distance along the reference / (target speed · horizon), comfort = peak lateral
   acceleration / 3 m/s² + |longitudinal acceleration| / 3 m/s².
6. **Tracking**: pure pursuit of the reference shifted by the chosen offset (look-ahead
   max(3 m, 0.6 s · v) along it) gives the steering; a P controller on the chosen candidate's
   speed 0.5 s ahead gives the acceleration; both are rate-limited (jerk, steering rate) and
   clipped to the action box.

Randomness (the map samples) comes only from the generator given to the constructor or
`reset`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from simbench.config import check_range, from_dict
from simbench.errors import ConfigError
from simbench.registry import Registry
from simbench.roads.types import MapClass

_DT = 0.1
_STEP_M = 1.0  # reference path resolution, metres


@dataclass(frozen=True)
class PlannerConfig:
    """Built-in planner settings (metres, seconds, m/s, m/s², rad).

    lateral_offsets: candidate offsets from the reference path, left > 0.
    speed_factors: candidate target speeds as fractions of the desired speed.
    max_speed: cap on the desired speed. max_lat_accel: curve speed limit.
    max_accel / max_decel: the candidates' speed-change rates; accel_time_s: time to reach the
        target speed at most. lateral_time_s: duration of the lateral manoeuvre.
    map_samples: S, map samples for the departure risk.
    *_weight: cost weights (module docstring). margin_m: added to footprints.
    lane_half_width: shift from a divider/boundary to the lane centre when no centerline.
    centerline_search_m: centerlines farther than this from the ego are not followed.
    lookahead_time_s / min_lookahead_m: pure pursuit look-ahead. speed_gain: 1/s.
    max_jerk: rate limit of the commanded acceleration, m/s³; max_brake_jerk replaces it
        for braking when the chosen candidate's collision risk exceeds emergency_risk.
        max_steer_rate: rad/s.
    wheelbase: of the ego, for pure pursuit.
    """

    lateral_offsets: tuple[float, ...] = (-0.6, -0.3, 0.0, 0.3, 0.6)
    speed_factors: tuple[float, ...] = (0.0, 0.4, 0.7, 1.0)
    max_speed: float = 15.0
    max_lat_accel: float = 2.5
    max_accel: float = 2.0
    max_decel: float = 6.0
    accel_time_s: float = 2.0
    lateral_time_s: float = 3.0
    map_samples: int = 16
    collision_weight: float = 100.0
    departure_weight: float = 30.0
    progress_weight: float = 5.0
    comfort_weight: float = 1.0
    offset_weight: float = 2.0
    switch_weight: float = 0.3
    margin_m: float = 0.1
    lane_half_width: float = 1.75
    centerline_search_m: float = 4.0
    lookahead_time_s: float = 0.6
    min_lookahead_m: float = 3.0
    speed_gain: float = 2.0
    max_jerk: float = 4.0
    max_brake_jerk: float = 10.0
    emergency_risk: float = 0.3
    max_steer_rate: float = 0.6
    wheelbase: float = 2.7

    def __post_init__(self) -> None:
        if not self.lateral_offsets or not self.speed_factors:
            raise ConfigError("planner.lateral_offsets and planner.speed_factors must be non-empty")
        for i, v in enumerate(self.lateral_offsets):
            check_range(f"planner.lateral_offsets[{i}]", v, -10.0, 10.0)
        for i, v in enumerate(self.speed_factors):
            check_range(f"planner.speed_factors[{i}]", v, 0.0, 1.5)
        check_range("planner.max_speed", self.max_speed, 0.0, 60.0, lo_open=True)
        for name in ("max_lat_accel", "max_accel", "max_decel", "accel_time_s", "lateral_time_s"):
            check_range(f"planner.{name}", getattr(self, name), 0.0, 100.0, lo_open=True)
        check_range("planner.map_samples", self.map_samples, 1, 4096)
        for name in (
            "collision_weight",
            "departure_weight",
            "progress_weight",
            "comfort_weight",
            "offset_weight",
            "switch_weight",
            "margin_m",
        ):
            check_range(f"planner.{name}", getattr(self, name), 0.0, 1e6)
        check_range("planner.lane_half_width", self.lane_half_width, 0.5, 5.0)
        check_range("planner.centerline_search_m", self.centerline_search_m, 0.5, 20.0)
        check_range("planner.lookahead_time_s", self.lookahead_time_s, 0.0, 5.0)
        check_range("planner.min_lookahead_m", self.min_lookahead_m, 0.5, 50.0)
        check_range("planner.speed_gain", self.speed_gain, 0.0, 100.0, lo_open=True)
        for name in ("max_jerk", "max_brake_jerk", "max_steer_rate"):
            check_range(f"planner.{name}", getattr(self, name), 0.0, 1000.0, lo_open=True)
        check_range("planner.emergency_risk", self.emergency_risk, 0.0, 1.0)
        check_range("planner.wheelbase", self.wheelbase, 0.5, 10.0)


@dataclass(frozen=True, eq=False)
class Plan:
    """The last decision, for inspection: candidate paths (C, T, 2) ego frame, speeds (C, T),
    target offsets and speeds (C,), the cost terms (C,) and the chosen index."""

    paths: np.ndarray
    speeds: np.ndarray
    offsets: np.ndarray
    targets: np.ndarray
    costs: dict[str, np.ndarray] = field(default_factory=dict)
    choice: int = 0
    reference: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    reference_source: str = "none"


PLANNERS: Registry[type] = Registry("planner")


@PLANNERS.register("lane")
class LanePlanner:
    """See the module docstring.

    config: a `PlannerConfig` or a dict of its keys. action_low / action_high: the action box
    (acceleration m/s², steering rad) the output is clipped to (default ±[6, 0.5] / [3, 0.5],
    the env's default box); `for_env` reads them from an env. rng: the map sampler's generator.
    """

    def __init__(
        self,
        config: PlannerConfig | dict[str, Any] | None = None,
        action_low: np.ndarray | None = None,
        action_high: np.ndarray | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        if isinstance(config, dict):
            config = from_dict(PlannerConfig, config, "planner")
        self.config = config or PlannerConfig()
        self.low = np.array([-6.0, -0.5] if action_low is None else action_low, np.float64)
        self.high = np.array([3.0, 0.5] if action_high is None else action_high, np.float64)
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self._previous_offset = 0.0
        self._previous_factor = 1.0
        self._previous_action: np.ndarray | None = None
        self.last_plan: Plan | None = None

    @classmethod
    def for_env(
        cls,
        env: Any,
        config: PlannerConfig | dict[str, Any] | None = None,
        rng: np.random.Generator | None = None,
    ) -> LanePlanner:
        space = env.action_space
        return cls(config, space.low, space.high, rng)

    def reset(self, rng: np.random.Generator | None = None) -> None:
        """Start a new episode (forget the previous offset), optionally with a new generator."""
        if rng is not None:
            self.rng = rng
        self._previous_offset = 0.0
        self._previous_factor = 1.0
        self._previous_action = None
        self.last_plan = None

    # --- the decision -----------------------------------------------------------------------
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """(acceleration m/s², steering rad), float32, within the action box."""
        cfg = self.config
        ego = np.asarray(obs["ego"], np.float64)
        speed, limit = float(ego[0]), float(ego[4])
        length, width = float(ego[5]), float(ego[6])
        horizon = obs["forecast_loc"].shape[2]
        mask = np.asarray(obs["map_mask"]) > 0
        classes = np.asarray(obs["map_class"])[mask]
        points = np.asarray(obs["map_points"], np.float64)[mask]
        ref, source = reference_path(points, classes, cfg, max(60.0, speed * horizon * _DT + 20.0))
        s_ref = np.arange(len(ref)) * _STEP_M
        s0, d0, heading0 = _project(ref, s_ref)
        desired = min(max(limit, 1.0), cfg.max_speed, _curve_speed(ref, s_ref, s0, speed, cfg))
        paths, speeds, offsets, targets = candidates(
            ref, s_ref, s0, d0, heading0, speed, desired, horizon, cfg
        )
        factors = np.tile(np.asarray(cfg.speed_factors, np.float64), len(cfg.lateral_offsets))
        collision = collision_risk(paths, obs, length, width, cfg.margin_m, ref)
        departure = departure_risk(
            paths,
            points,
            classes,
            obs,
            mask,
            length,
            width,
            cfg.margin_m,
            cfg.map_samples,
            self.rng,
        )
        travelled = np.linalg.norm(np.diff(paths, axis=1), axis=-1).sum(1)
        travelled += np.linalg.norm(paths[:, 0], axis=-1)
        progress = np.clip(travelled / max(desired * horizon * _DT, 1e-3), 0.0, 1.0)
        comfort = _lateral_accel(paths) / 3.0 + np.abs(_longitudinal_accel(speeds, speed)) / 3.0
        costs = {
            "collision": cfg.collision_weight * collision,
            "departure": cfg.departure_weight * departure,
            "progress": cfg.progress_weight * (1.0 - progress),
            "comfort": cfg.comfort_weight * comfort,
            "offset": cfg.offset_weight * np.abs(offsets),
            "switch": cfg.switch_weight
            * (
                (np.abs(offsets - self._previous_offset) > 1e-6).astype(np.float64)
                + (np.abs(factors - self._previous_factor) > 1e-6)
            ),
        }
        total = sum(costs.values())
        choice = int(np.argmin(total))
        self._previous_offset = float(offsets[choice])
        self._previous_factor = float(factors[choice])
        self.last_plan = Plan(
            paths, speeds, offsets, targets, costs | {"total": total}, choice, ref, source
        )
        emergency = collision[choice] > cfg.emergency_risk
        return self._track(ref, s_ref, s0, float(offsets[choice]), speeds[choice], speed, emergency)

    def _track(
        self,
        ref: np.ndarray,
        s_ref: np.ndarray,
        s0: float,
        offset: float,
        speeds: np.ndarray,
        speed: float,
        emergency: bool,
    ) -> np.ndarray:
        """Pure pursuit of the reference shifted by the chosen `offset` (the candidate path
        itself starts from the ego's drift and would carry it on), P control on the chosen
        speed profile `speeds` (T,)."""
        cfg = self.config
        lookahead = max(cfg.min_lookahead_m, cfg.lookahead_time_s * speed)
        s_target = min(s0 + lookahead, float(s_ref[-1]))
        tangent = np.gradient(ref, axis=0)
        tx, ty = (
            np.interp(s_target, s_ref, tangent[:, 0]),
            np.interp(s_target, s_ref, tangent[:, 1]),
        )
        norm = max(float(np.hypot(tx, ty)), 1e-9)
        target = np.array(
            [
                np.interp(s_target, s_ref, ref[:, 0]) - offset * ty / norm,
                np.interp(s_target, s_ref, ref[:, 1]) + offset * tx / norm,
            ]
        )
        reach = float(np.linalg.norm(target))
        steer = 0.0
        if reach > 0.5:
            alpha = np.arctan2(target[1], target[0])
            steer = float(np.arctan(2.0 * cfg.wheelbase * np.sin(alpha) / reach))
        k = min(len(speeds) - 1, 4)  # 0.5 s ahead
        accel = cfg.speed_gain * (float(speeds[k]) - speed)
        action = np.clip([accel, steer], self.low, self.high)
        prev = self._previous_action
        if prev is not None:  # jerk and steering-rate limits, for comfort
            brake = cfg.max_brake_jerk if emergency else cfg.max_jerk
            lo = prev - _DT * np.array([brake, cfg.max_steer_rate])
            hi = prev + _DT * np.array([cfg.max_jerk, cfg.max_steer_rate])
            action = np.clip(action, lo, hi)
        self._previous_action = action
        return action.astype(np.float32)


# --- reference path -------------------------------------------------------------------------
def _project_lines(lines: np.ndarray) -> dict[str, np.ndarray]:
    """The ego's projection on every line of `lines` (L, N, 2) at once: distance (L,),
    heading of the nearest segment (L,), arclength behind (L,) and ahead (L,) of it."""
    a, d = lines[:, :-1], np.diff(lines, axis=1)
    seg = np.linalg.norm(d, axis=-1)
    t = np.clip(-(a * d).sum(-1) / np.maximum(seg**2, 1e-12), 0.0, 1.0)
    dist = np.linalg.norm(a + t[..., None] * d, axis=-1)  # (L, N-1)
    j = dist.argmin(1)
    rows = np.arange(len(lines))
    cum = np.concatenate([np.zeros((len(lines), 1)), np.cumsum(seg, 1)], 1)
    behind = cum[rows, j] + t[rows, j] * seg[rows, j]
    return {
        "distance": dist[rows, j],
        "heading": np.arctan2(d[rows, j, 1], d[rows, j, 0]),
        "behind": behind,
        "ahead": cum[:, -1] - behind,
    }


def _oriented(lines: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """`lines` each reversed where it points backwards at the ego's projection (a mapper's
    lines have no reliable direction), with their projections (see `_project_lines`)."""
    proj = _project_lines(lines)
    back = np.abs(proj["heading"]) > np.pi / 2
    lines = np.where(back[:, None, None], lines[:, ::-1], lines)
    proj["heading"] = np.where(
        back, (proj["heading"] + 2 * np.pi) % (2 * np.pi) - np.pi, proj["heading"]
    )
    proj["ahead"], proj["behind"] = (
        np.where(back, proj["behind"], proj["ahead"]),
        np.where(back, proj["ahead"], proj["behind"]),
    )
    return lines, proj


def _best_line(lines: np.ndarray, search: float, waypoint: np.ndarray | None) -> np.ndarray | None:
    """The line of `lines` (L, N, 2) to follow, oriented and chained with its continuations:
    the cheapest by distance + 3 m/rad · |heading error| + 0.5 · (distance from the
    navigation waypoint to the chained path)."""
    if len(lines) == 0:
        return None
    lines, proj = _oriented(lines)
    err = np.abs(proj["heading"])
    ok = (proj["distance"] <= search) & (err <= np.pi / 3) & (proj["ahead"] >= 1.0)
    best, best_cost = None, np.inf
    ends = _line_ends(lines)
    for k in np.flatnonzero(ok):  # the few lines near the ego
        path = _chain(lines[k], ends, waypoint)
        cost = proj["distance"][k] + 3.0 * err[k]
        if waypoint is not None:
            cost += 0.5 * _polyline_distance(waypoint, path)
        if cost < best_cost:
            best, best_cost = path, cost
    return best


def _polyline_distance(p: np.ndarray, line: np.ndarray) -> float:
    return float(_point_segment_distance(p, line[:-1], line[1:]).min())


def _line_ends(lines: np.ndarray) -> dict[str, np.ndarray]:
    """Both orientations of every line (2L, N, 2) with their start points and headings."""
    both = np.concatenate([lines, lines[:, ::-1]])
    d = both[:, 1] - both[:, 0]
    return {
        "lines": both,
        "start": both[:, 0],
        "end": both[:, -1],
        "heading": np.arctan2(d[:, 1], d[:, 0]),
    }


def _chain(
    path: np.ndarray, ends: dict[str, np.ndarray], waypoint: np.ndarray | None
) -> np.ndarray:
    """Append lines that continue from the end of `path` (a start within 2.5 m of it,
    turning by less than 45°, reaching on); among several, the nearest to the navigation
    waypoint. At most four links, each one vectorised over the lines."""
    for _ in range(4):
        end = path[-1]
        end_dir = path[-1] - path[-2]
        end_heading = np.arctan2(end_dir[1], end_dir[0])
        gap = np.linalg.norm(ends["start"] - end, axis=1)
        turn = np.abs((ends["heading"] - end_heading + np.pi) % (2 * np.pi) - np.pi)
        ok = (gap <= 2.5) & (turn <= np.pi / 4) & (np.linalg.norm(ends["end"] - end, axis=1) >= 2.0)
        if not ok.any():
            break
        if waypoint is None:
            cost = gap
        else:
            cand = ends["lines"]
            cost = _point_segment_distance(waypoint, cand[:, :-1], cand[:, 1:]).min(1)
        k = int(np.argmin(np.where(ok, cost, np.inf)))
        path = np.concatenate([path, ends["lines"][k, 1:]])
    return path


def _offset_line(line: np.ndarray, shift: float) -> np.ndarray:
    """`line` (P, 2) moved by `shift` metres along its left normal (per vertex)."""
    d = np.gradient(line, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    return line + shift * np.stack([-d[:, 1], d[:, 0]], 1)


def _resample(line: np.ndarray, length: float) -> np.ndarray:
    """`line` from its first point, every `_STEP_M` metres, extended straight to `length`."""
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    line = line[keep]
    if len(line) < 2:
        return np.stack([np.arange(0.0, length, _STEP_M), np.zeros(int(np.ceil(length)))], 1)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    total = max(length, s[-1])
    grid = np.arange(0.0, total + _STEP_M, _STEP_M)
    inside = grid <= s[-1]
    out = np.empty((len(grid), 2))
    out[inside, 0] = np.interp(grid[inside], s, line[:, 0])
    out[inside, 1] = np.interp(grid[inside], s, line[:, 1])
    tail = line[-1] - line[-2]
    tail /= max(np.linalg.norm(tail), 1e-9)
    out[~inside] = line[-1] + (grid[~inside] - s[-1])[:, None] * tail
    return out


def reference_path(
    points: np.ndarray,
    classes: np.ndarray,
    cfg: PlannerConfig,
    length: float,
    waypoint: np.ndarray | None = None,
) -> tuple[np.ndarray, str]:
    """The reference path (P, 2) every metre in the ego frame, starting behind the ego, and
    what it was made from ("centerline", "divider", "boundary" or "none"). `waypoint` (2,),
    the navigation waypoint, picks the branch at junctions."""
    centerlines = points[classes == MapClass.CENTERLINE]
    line = _best_line(centerlines, cfg.centerline_search_m, waypoint)
    source = "centerline"
    if line is None:
        line, source = _lane_from_lines(points, classes, cfg)
    if line is None:
        xs = np.arange(-5.0, length + _STEP_M, _STEP_M)
        return np.stack([xs, np.zeros_like(xs)], 1), "none"
    # Start a few metres behind the ego's projection, so the projection is interior.
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    d = np.linalg.norm(line, axis=1)
    s_ego = s[int(np.argmin(d))]
    start = max(0.0, s_ego - 5.0)
    x = np.interp(start, s, line[:, 0]), np.interp(start, s, line[:, 1])
    line = np.concatenate([np.array([x]), line[s > start]])
    return _resample(line, length + 5.0), source


def _lane_from_lines(
    points: np.ndarray, classes: np.ndarray, cfg: PlannerConfig
) -> tuple[np.ndarray | None, str]:
    """A lane centre from the nearest aligned divider or boundary (right-hand traffic)."""
    keep = (classes == MapClass.DIVIDER) | (classes == MapClass.BOUNDARY)
    if not keep.any():
        return None, "none"
    lines, proj = _oriented(points[keep])
    ok = (
        (proj["distance"] <= 3.0 * cfg.lane_half_width)
        & (np.abs(proj["heading"]) <= np.pi / 3)
        & (proj["ahead"] >= 1.0)
    )
    if not ok.any():
        return None, "none"
    k = int(np.argmin(np.where(ok, proj["distance"], np.inf)))
    line = lines[k]
    j = int(np.argmin(np.linalg.norm(line, axis=1)))
    side = 1.0 if line[j, 1] > 0 else -1.0  # which side of the ego the line is on
    name = "divider" if classes[keep][k] == MapClass.DIVIDER else "boundary"
    return _offset_line(line, -side * cfg.lane_half_width), name


def _project(ref: np.ndarray, s_ref: np.ndarray) -> tuple[float, float, float]:
    """Arclength s0, signed lateral offset d0 (left > 0) and heading of the reference at the
    ego's projection (the ego is the origin, heading 0)."""
    a, d = ref[:-1], np.diff(ref, axis=0)
    dd = np.maximum((d * d).sum(1), 1e-12)
    t = np.clip(-(a * d).sum(1) / dd, 0.0, 1.0)
    proj = a + t[:, None] * d
    j = int(np.argmin(np.linalg.norm(proj, axis=1)))
    heading = float(np.arctan2(d[j, 1], d[j, 0]))
    rel = -proj[j]  # origin relative to its projection
    normal = np.array([-np.sin(heading), np.cos(heading)])
    return float(s_ref[j] + t[j] * _STEP_M), float(rel @ normal), heading


def _curve_speed(
    ref: np.ndarray, s_ref: np.ndarray, s0: float, speed: float, cfg: PlannerConfig
) -> float:
    """√(a_lat,max / κ_max) over the reference from the ego to 3 s (at least 20 m) ahead."""
    heading = np.unwrap(np.arctan2(np.diff(ref[:, 1]), np.diff(ref[:, 0])))
    # Curvature over 5 m baselines (smooths the mapper's point noise).
    kappa = np.abs(heading[5:] - heading[:-5]) / (5.0 * _STEP_M)
    s_mid = s_ref[:-1][:-5] + 2.5 * _STEP_M
    ahead = (s_mid >= s0) & (s_mid <= s0 + max(20.0, 3.0 * speed))
    if not ahead.any():
        return np.inf
    k = float(kappa[ahead].max())
    return float(np.sqrt(cfg.max_lat_accel / k)) if k > 1e-6 else np.inf


# --- candidates ------------------------------------------------------------------------------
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
    target offsets (C,), target speeds (C,); C = offsets × speed factors."""
    offsets = np.repeat(np.asarray(cfg.lateral_offsets, np.float64), len(cfg.speed_factors))
    targets = np.tile(np.asarray(cfg.speed_factors, np.float64), len(cfg.lateral_offsets))
    targets = targets * desired
    t = np.arange(1, horizon + 1) * _DT
    rate = np.clip((targets - speed) / cfg.accel_time_s, -cfg.max_decel, cfg.max_accel)
    v = speed + rate[:, None] * t
    v = np.where(
        rate[:, None] >= 0, np.minimum(v, targets[:, None]), np.maximum(v, targets[:, None])
    )
    v = np.maximum(v, 0.0)
    s = s0 + np.cumsum(
        0.5 * (np.concatenate([np.full((len(v), 1), speed), v[:, :-1]], 1) + v) * _DT, 1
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
    vel = np.diff(p, axis=1) / _DT
    acc = np.diff(vel, axis=1) / _DT
    v = vel[:, 1:]
    speed = np.maximum(np.linalg.norm(v, axis=-1), 1e-6)
    normal = np.abs(v[..., 0] * acc[..., 1] - v[..., 1] * acc[..., 0]) / speed
    return normal.max(1) if normal.shape[1] else np.zeros(len(paths))


def _longitudinal_accel(speeds: np.ndarray, speed: float) -> np.ndarray:
    """Peak |dv/dt| (C,) of the speed profiles."""
    v = np.concatenate([np.full((len(speeds), 1), speed), speeds], 1)
    return np.abs(np.diff(v, axis=1)).max(1) / _DT


# --- risks -------------------------------------------------------------------------------------
def _cover_radius(length: np.ndarray | float, width: np.ndarray | float) -> np.ndarray:
    """Radius of three equal discs at −L/3, 0, +L/3 that cover an L × W box."""
    return np.hypot(np.asarray(length) / 6.0, np.asarray(width) / 2.0)


def _discs(centres: np.ndarray, direction: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Three disc centres (..., 3, 2) at −L/3, 0, +L/3 along unit `direction` (..., 2)."""
    offsets = np.array([-1.0, 0.0, 1.0]) / 3.0
    along = offsets[:, None] * (length[..., None, None] * direction[..., None, :])
    return centres[..., None, :] + along


def _directions(paths: np.ndarray) -> np.ndarray:
    """Unit heading (..., T, 2) along paths (..., T, 2) from the previous point (the first
    from the second step), (1, 0) where the path stands still."""
    d = np.diff(paths, axis=-2)
    d = np.concatenate([d[..., :1, :], d], axis=-2)
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    unit = np.where(n > 1e-6, d / np.maximum(n, 1e-12), np.array([1.0, 0.0]))
    return unit


def collision_risk(
    paths: np.ndarray,
    obs: dict[str, np.ndarray],
    length: float,
    width: float,
    margin: float,
    reference: np.ndarray | None = None,
) -> np.ndarray:
    """Risk (C,) of the candidates `paths` (C, T, 2) against the forecast mixture in `obs`.

    An agent that stays put has no direction in its forecast: its heading is taken from
    ``obs["agent_state"]`` when the observation has it, else from the `reference` path (P, 2)
    at its nearest point (vehicles stand along the road), else it is one disc of half its
    diagonal."""
    mask = np.asarray(obs["agent_mask"]) > 0
    c, t = paths.shape[:2]
    if not mask.any():
        return np.zeros(c)
    loc = np.asarray(obs["forecast_loc"], np.float64)[mask][:, :, :t]  # (A, K, T, 2)
    prob = np.asarray(obs["forecast_prob"], np.float64)[mask]  # (A, K)
    scale = np.asarray(obs["forecast_scale"], np.float64)[mask][:, :, :t]
    size = np.asarray(obs["agent_size"], np.float64)[mask]  # (A, 2)
    # Agents that never come near any candidate (at 10 scales) cannot matter.
    reach = np.linalg.norm(paths[None, None] - loc[:, :, None], axis=-1)  # (A, K, C, T)
    near = (
        reach
        - 10.0 * np.linalg.norm(scale, axis=-1)[:, :, None]
        - length
        - size[:, None, None, None, 0]
    ).min(axis=(1, 2, 3)) < 0.0
    if not near.any():
        return np.zeros(c)
    loc, prob, scale, size = loc[near], prob[near], scale[near], size[near]
    # Modes of negligible probability (constant velocity pads K with zero-probability
    # copies) are dropped: one flat axis of (agent, mode) pairs.
    a_idx, k_idx = np.nonzero(prob > 1e-3)
    loc, scale = loc[a_idx, k_idx][:, None], scale[a_idx, k_idx][:, None]
    prob, size = prob[a_idx, k_idx][:, None], size[a_idx]
    near = near.nonzero()[0][a_idx]
    ego_dir = _directions(paths)  # (C, T, 2)
    ego = _discs(paths, ego_dir, np.full((c, t), length))  # (C, T, 3, 2)
    moved = np.linalg.norm(loc[:, :, -1] - loc[:, :, 0], axis=-1) > 0.5  # (A, K)
    agent_dir = _directions(loc)  # (A, K, T, 2)
    known = moved.copy()
    still = _still_heading(obs, mask, near, loc, reference)  # (A', 2) or None
    if still is not None:
        agent_dir = np.where(moved[..., None, None], agent_dir, still[:, None, None])
        known[:] = True
    agent_len = np.where(known[..., None], size[:, None, None, 0], 0.0) * np.ones((1, 1, t))
    other = _discs(loc, agent_dir, agent_len)  # (A, K, T, 3, 2)
    radius = np.where(
        known,
        _cover_radius(size[:, None, 0], size[:, None, 1]),
        0.5 * np.hypot(size[:, None, 0], size[:, None, 1]),
    )
    # Gaps between all disc pairs: (C, A, K, T, 3, 3).
    diff = ego[:, None, None, :, :, None, :] - other[None, :, :, :, None, :, :]
    dist = np.linalg.norm(diff, axis=-1).min(axis=(-1, -2))  # (C, A, K, T)
    gap = dist - _cover_radius(length, width) - radius[None, :, :, None] - margin
    centre = paths[:, None, None] - loc[None]  # (C, A, K, T, 2)
    u = centre / np.maximum(np.linalg.norm(centre, axis=-1, keepdims=True), 1e-6)
    b = np.sqrt(((u * scale[None]) ** 2).sum(-1)) + 1e-3
    p = np.where(gap <= 0.0, 1.0, np.exp(-np.maximum(gap, 0.0) / b))
    risk = (p * prob[None, :, :, None]).sum(axis=(1, 2))  # (C, T)
    return np.minimum(risk.max(1), 1.0)


def _still_heading(
    obs: dict[str, np.ndarray],
    mask: np.ndarray,
    near: np.ndarray,
    loc: np.ndarray,
    reference: np.ndarray | None,
) -> np.ndarray | None:
    """Unit headings (A, 2) for agents whose forecast does not move (see `collision_risk`)."""
    if "agent_state" in obs:
        yaw = np.asarray(obs["agent_state"], np.float64)[mask][near, 2]
        return np.stack([np.cos(yaw), np.sin(yaw)], -1)
    if reference is None or len(reference) < 2:
        return None
    tangent = np.gradient(reference, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    j = np.linalg.norm(loc[:, 0, :1] - reference[None], axis=-1).argmin(1)  # (A,)
    return tangent[j]


def departure_risk(
    paths: np.ndarray,
    points: np.ndarray,
    classes: np.ndarray,
    obs: dict[str, np.ndarray],
    mask: np.ndarray,
    length: float,
    width: float,
    margin: float,
    samples: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """Departure risk (C,) in [0, 1]: over map samples, the mean of 1 − t/T for the first time
    t at which a candidate's discs touch a sampled boundary (0 where they never do)."""
    c = len(paths)
    keep = classes == MapClass.BOUNDARY
    if not keep.any():
        return np.zeros(c)
    mean = points[keep]  # (B, N, 2)
    cov = np.asarray(obs["map_point_cov"], np.float64)[mask][keep]  # (B, N, 2, 2)
    lowrank = np.asarray(obs["map_lowrank"], np.float64)[mask][keep]  # (B, N, 2, R)
    var = np.stack([cov[..., 0, 0], cov[..., 1, 1]], -1)
    diag = np.maximum(var - (lowrank**2).sum(-1), 0.0)  # D per coordinate (B, N, 2)
    std = np.sqrt(np.maximum(var, 0.0))
    # Every other 0.1 s step: the three covering discs span 5.7 m along the path, more than
    # the ego moves in 0.2 s, so no crossing of a boundary falls between two samples.
    sub = paths[:, 1::2]
    ego = _discs(sub, _directions(sub), np.full(sub.shape[:2], length)).reshape(-1, 2)
    threshold = float(_cover_radius(length, width)) + margin
    # Prune: segments out of reach even 4 sigma away (mean map, all candidates).
    a, b = mean[:, :-1], mean[:, 1:]  # (B, N-1, 2)
    seg_sigma = np.maximum(std[:, :-1].max(-1), std[:, 1:].max(-1))
    d_mean = _point_segment_distance(ego[:, None, None], a[None], b[None]).min(0)  # (B, N-1)
    live = d_mean < threshold + 4.0 * seg_sigma + 0.5
    if not live.any():
        return np.zeros(c)
    steps = sub.shape[1]
    if not std.any():  # a deterministic map: one "sample", the mean
        dist = _point_segment_distance(ego[:, None], a[live][None], b[live][None])[None]
    else:
        el, seg = np.nonzero(live)
        rank = lowrank.shape[-1]
        z1 = rng.standard_normal((samples, *mean.shape))
        z2 = rng.standard_normal((samples, len(mean), rank))
        x = mean + np.sqrt(diag) * z1 + np.einsum("bnkr,sbr->sbnk", lowrank, z2)  # (S, B, N, 2)
        sa, sb = x[:, el, seg], x[:, el, seg + 1]  # (S, G, 2)
        dist = _point_segment_distance(ego[None, :, None], sa[:, None], sb[:, None])  # (S, P, G)
    hit = (dist < threshold).reshape(len(dist), c, steps, -1).any(-1)  # (S, C, T')
    # Weighted by how early the road is left: 1 at once, → 0 at the horizon, so that where
    # leaving is unavoidable (a dead end ahead) braking still lowers the risk.
    first = hit.argmax(-1)
    return np.where(hit.any(-1), 1.0 - first / steps, 0.0).mean(0)


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points p to segments [a, b] (broadcast over leading dims, last dim 2)."""
    d = b - a
    dd = np.maximum((d * d).sum(-1), 1e-12)
    t = np.clip(((p - a) * d).sum(-1) / dd, 0.0, 1.0)
    return np.linalg.norm(p - a - t[..., None] * d, axis=-1)


__all__ = [
    "PLANNERS",
    "LanePlanner",
    "Plan",
    "PlannerConfig",
    "candidates",
    "collision_risk",
    "departure_risk",
    "reference_path",
]
