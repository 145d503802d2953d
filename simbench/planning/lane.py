"""The built-in planner: follow the *estimated* lane, avoid the *forecast* agents, and weigh
both by their uncertainty. A policy object: ``LanePlanner(...).act(obs) -> action`` works on
the env's observation dict alone (ego frame), so it runs on any env with the same spaces.

Each call:

1. **Reference path** from the estimated map: the centerline whose projection of the ego is
   nearest and best aligned, chained with centerlines that continue from its end (cost =
   distance + 3 m/rad · |heading error|, and, where a waypoint is given to
   `reference_path`, + 0.5 · the chain's distance from it; `act` does not pass the
   navigation waypoint ``obs["route"]`` yet, so at junctions the branch is chosen by geometry
   (docs/closed_loop.md, known limits); lines are treated as undirected, since a mapper's
   polylines have no reliable direction), extended straight beyond the patch. Without a
   centerline: the nearest aligned divider or boundary, shifted by `lane_half_width` to the
   lane's centre (right-hand traffic: a line on the right is shifted left); without any line:
   straight ahead.
2. **Candidates**: every lateral offset from the reference × every target speed (a fraction
   of min(speed limit, `max_speed`, the curve speed √(a_lat,max / κ) of the path ahead)),
   and per offset a hard stop at `max_decel`.
   Lateral motion is a quintic from the ego's current offset and lateral velocity to the
   target offset over `lateral_time_s`; speed changes at a constant rate clipped to
   [−max_decel, max_accel] until the target is reached; positions every 0.1 s for the
   forecast horizon F (Frenet → ego frame along the reference).
3. **Traffic lights**: a red light on the route ahead (``obs["signal_*"]``) is a virtual
   obstacle at its stop line — a standing 1 m × 2 m box just beyond the line, forecast with
   certainty — so the collision risk below stops the ego before it; unless the ego can no
   longer stop (front beyond the braking distance at `max_decel`), when it goes on. A yellow
   light is an obstacle only while the ego can stop comfortably (at `STOP_DECEL`).
4. **Collision risk** against the forecast mixture: the ego and every agent are three discs
   along their axes that cover their boxes (an agent that stays put, whose heading its
   forecast does not tell, is taken parallel to the reference path, or to its reported yaw
   when the observation has agent states); for each candidate, agent,
   mode and time, the gap between the nearest discs is turned into an overlap probability
   with the mode's Laplace scales — 1 plus the overlap depth (m) when the discs overlap, so
   that deeper is worse, else exp(−gap / b), b the
   scale projected on the ego–agent direction (the Laplace tail mass beyond the gap,
   doubled) — and the risk is max over time of Σ_agents Σ_modes π·p: an expected count of
   overlaps, not clipped, since in a queue many agents alongside sum to 1 for every
   candidate and a clipped risk could not tell braking for the car ahead from driving on.
   Agents whose centre is behind the ego's rear are followers and not counted.
5. **Lane-departure risk** under the map distribution: S samples of every estimated boundary
   x = μ + √D ⊙ z₁ + L z₂ (low-rank + diagonal where the estimate has a factor, the diagonal
   alone otherwise, D = diag(marginal) − rowsum(L²)); a candidate leaves the road in a sample
   when one of its covering discs (+ margin) touches a sampled boundary segment; the risk is
   the mean over samples of 1 − t/T, t the first such time (so leaving sooner is worse, and
   where leaving is unavoidable — a dead end — braking still helps). Boundary segments that
   cannot be reached even at 4σ are pruned first.
6. **Cost** = w_col·collision + w_road·departure + w_prog·(1 − progress) + w_comf·comfort +
   w_off·|offset| / 1 m + w_switch·([offset ≠ previous] + [speed ≠ previous]), progress =
   distance along the reference / (target speed · horizon), comfort = peak lateral
   acceleration / 3 m/s² + |longitudinal acceleration| / 3 m/s².
7. **Tracking**: pure pursuit of the reference shifted by the chosen offset (look-ahead
   max(3 m, 0.6 s · v) along it) gives the steering; a P controller on the chosen candidate's
   speed 0.5 s ahead gives the acceleration; both are rate-limited (jerk, steering rate) and
   clipped to the action box.

Randomness (the map samples) comes only from the generator given to the constructor or
`reset`.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from simbench.config import from_dict
from simbench.planning import kernels
from simbench.planning.candidates import DT as _DT
from simbench.planning.candidates import (
    _lateral_accel,
    _longitudinal_accel,
    candidate_factors,
    candidates,
)
from simbench.planning.config import PLANNERS, Plan, PlannerConfig
from simbench.planning.path import STEP_M as _STEP_M
from simbench.planning.path import _curve_speed, _project, reference_path
from simbench.planning.risk import collision_risk, departure_risk
from simbench.traffic.signals import RED, YELLOW

# A yellow light stops the ego only where it can brake to the line at this rate (m/s²).
STOP_DECEL = 3.0
STOP_BOX = (1.0, 2.0)  # length, width (m) of a red light's virtual obstacle


def with_stop_lines(
    obs: dict[str, np.ndarray], ref: np.ndarray, speed: float, length: float, max_decel: float
) -> dict[str, np.ndarray]:
    """`obs` with one more agent: a standing box just beyond the stop line of the nearest red
    (or stoppable yellow) light ahead, when the ego can still stop before it (see the module
    docstring); `obs` itself when there is none. `ref` (P, 2) orients the box."""
    if "signal_mask" not in obs:
        return obs
    for k in np.flatnonzero(np.asarray(obs["signal_mask"]) > 0):
        state = int(obs["signal_state"][k])
        front = float(obs["signal_distance"][k]) - 0.5 * length
        if state == RED and front >= speed**2 / (2.0 * max_decel):
            break
        if state == YELLOW and front >= speed**2 / (2.0 * STOP_DECEL):
            break
        if front >= 0.0 and state in (RED, YELLOW):
            return obs  # too late to stop for the nearest: it is crossed, and nothing beyond
    else:
        return obs
    point = np.asarray(obs["signal_points"][k], np.float64)
    tangent = np.array([1.0, 0.0])
    if len(ref) >= 2:
        j = int(np.clip(np.linalg.norm(ref - point, axis=1).argmin(), 0, len(ref) - 2))
        tangent = (ref[j + 1] - ref[j]) / max(float(np.linalg.norm(ref[j + 1] - ref[j])), 1e-9)
    centre = point + 0.5 * STOP_BOX[0] * tangent
    out = dict(obs)
    horizon = obs["forecast_loc"].shape[2]
    modes = obs["forecast_prob"].shape[1]

    def add(key: str, row: np.ndarray) -> None:
        out[key] = np.concatenate([np.asarray(obs[key]), row[None].astype(obs[key].dtype)])

    add("agent_mask", np.array(1))
    add("agent_size", np.array(STOP_BOX))
    add("forecast_loc", np.broadcast_to(centre, (modes, horizon, 2)))
    add("forecast_prob", np.eye(1, modes)[0])
    add("forecast_scale", np.full((modes, horizon, 2), 0.05))
    if "agent_state" in obs:
        add("agent_state", np.array([*centre, np.arctan2(tangent[1], tangent[0]), 0.0, 0.0]))
    return out


@PLANNERS.register("lane")
class LanePlanner:
    """See the module docstring.

    config: a `PlannerConfig` or a dict of its keys. action_low / action_high: the action box
    (acceleration m/s², steering rad) the output is clipped to (default ±[6, 0.5] / [3, 0.5],
    the env's default box); `for_env` reads them from an env. rng: the map sampler's generator.
    """

    Config: ClassVar[type] = PlannerConfig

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
        factors = np.tile(candidate_factors(cfg), len(cfg.lateral_offsets))
        agents = obs
        if cfg.obey_signals:
            agents = with_stop_lines(obs, ref, speed, length, cfg.max_decel)
        collision = collision_risk(paths, agents, length, width, cfg.margin_m, ref)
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
        # The hard stop (last of an offset's candidates) needs the braking jerk to be one.
        per_offset = len(cfg.speed_factors) + 1
        hard_stop = choice % per_offset == per_offset - 1
        emergency = collision[choice] > cfg.emergency_risk or hard_stop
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
        tangent = kernels.gradient(ref)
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


__all__ = ["STOP_BOX", "STOP_DECEL", "LanePlanner", "with_stop_lines"]
