"""The closed-loop gymnasium env: traffic + ego + perception + map estimate + forecasts.

Every 0.1 s step: the action (acceleration m/s², steering rad; clipped to the action box, NaN
is an error) drives the ego's bicycle model; the backend places the ego and advances the
traffic; the ground-truth patch around the ego is corrupted (temporally correlated noise, one
`Corruptor.reset` per episode), turned into a map estimate (oracle, observation or mapper),
reduced to the configured uncertainty (full, diag, none), and the nearest other vehicles are
forecast (oracle, constant velocity or a predictor). The observation holds the ego state, the
padded map estimate with its uncertainty, and the padded forecasts (`simbench.env.spaces`).
`info["metrics"]` has the step's safety values; the final step's `info["episode"]` has the
episode summary with the composite score (`simbench.metrics.safety`).

Navigation: at reset a route is planned on the ground-truth lane graph (avoiding dead ends
and turnarounds, `simbench.env.backends.route`); the observation's ``route`` is the point 25 m
ahead on it, the only ground truth the ego gets besides the lane's speed limit and the traffic
lights' stop lines on the route ahead with their states (``signal_*``, SUMO backend,
`simbench.env.backends.signals`). If the ego strays more than 3 m from the route, a new one is
planned from where it is. Entering a connection on red counts as a red-light violation.

Episode end: terminated on a collision, on the ego's centre leaving the drivable area (both
switchable), or at the end of a dead-end lane (no successor but turnarounds; "end_of_road":
when the next step would take its front past the lane's end, or standing within 20 m of it);
truncated after `episode_s`.
`step` after the end raises `EpisodeStateError`; `reset` starts a new episode.

Model calls: `step_requests` is `step` as a generator that yields its map-estimate and
forecast calls as requests (`simbench.env.perception.requests`); `step` answers them one by one, the
vector env (`simbench.env.vector`) batches them across its envs.

Seeds: ``reset(seed=s)`` spawns independent road, traffic and noise seeds from
``SeedSequence(s)``, so equal seeds give equal episodes whatever ran before. ``reset`` options
(none changes the spaces): ``road_seed``, ``traffic_seed``, ``noise_seed`` (ints ≥ 0) replace
the spawned ones, e.g. to run many traffic draws on one road.
"""

from __future__ import annotations

import warnings
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from simbench.config import from_dict, to_dict
from simbench.data.map_estimate import MapEstimate
from simbench.data.pipeline import check_scenario
from simbench.env.backends.base import DT, Frame, SimulatorError, make_backend, scenario_traffic
from simbench.env.backends.roads import cached_build
from simbench.env.backends.route import Route, RouteGraph
from simbench.env.backends.signals import CrossingWatch, NetworkLinks, observe_signals
from simbench.env.config import ClosedLoopConfig
from simbench.env.errors import EpisodeStateError, InvalidActionError
from simbench.env.history import TrackHistory
from simbench.env.perception.forecasters import FORECASTERS, ForecastArrays, Forecaster
from simbench.env.perception.map_estimators import MAP_ESTIMATORS, MapEstimator, carry_map
from simbench.env.perception.requests import ForecastRequest, MapRequest, Requests, serve
from simbench.env.spaces import (
    action_space,
    clip_observation,
    empty_observation,
    float_bounds,
    observation_space,
)
from simbench.errors import ConfigError
from simbench.geometry import ego_to_world, rotation, wrap_angle
from simbench.metrics.road_context import LaneMatch, RoadContext
from simbench.metrics.safety.base import ForecastRecord, SafetyFrame
from simbench.metrics.safety.scorer import EpisodeScorer
from simbench.metrics.safety.traffic import TrafficNearby
from simbench.perception.config import NoiseConfig
from simbench.perception.corruptor import Corruptor
from simbench.roads.patch import PatchExtractor
from simbench.roads.source import RoadBuild, make_road_source
from simbench.scenario import load_scenario

RESET_OPTIONS = ("road_seed", "traffic_seed", "noise_seed")
# The ego standing this close to the end of a dead-end lane has reached the end of its road.
END_OF_ROAD_M = 20.0
END_OF_ROAD_SPEED = 0.5  # m/s
ROUTE_MARGIN_M = 200.0
OFF_ROUTE_M = 3.0


class ClosedLoopEnv(gym.Env):
    """The closed-loop env; see the module docstring and `ClosedLoopConfig`."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": [], "render_fps": 10}
    # Config defaults of the registered id; `fixed_backend` ids refuse another backend.
    id_defaults: ClassVar[dict[str, Any]] = {}
    fixed_backend: ClassVar[str | None] = None

    def __init__(self, config: dict[str, Any] | None = None, render_mode: str | None = None):
        super().__init__()
        if render_mode is not None:
            raise ConfigError(f"the closed-loop env does not render (render_mode={render_mode!r})")
        self.config = cfg = self.resolve_config(config)
        # The whole scenario is checked, also the tables the env does not read. An empty file
        # is the default scenario here: `simbench rollout` refuses one without --defaults.
        scenario = check_scenario(load_scenario(cfg.scenario, allow_empty=True))
        road_source = cfg.road_source or scenario.road.source
        road_params = cfg.road_params if cfg.road_source else scenario.road.params
        traffic = scenario_traffic(
            cfg.backend, scenario.traffic.backend, scenario.traffic.params, cfg.traffic
        )
        self._backend = make_backend(cfg.backend, traffic)
        if road_source not in self._backend.road_sources:
            raise ConfigError(
                f"backend {cfg.backend!r} runs on road sources "
                f"{', '.join(self._backend.road_sources)}; the road is {road_source!r} "
                "(set road_source)"
            )
        self._road_source = make_road_source(road_source, road_params or {})
        noise = scenario.noise if cfg.noise is None else cfg.noise
        self.noise = from_dict(NoiseConfig, noise, "noise")
        self.bev = scenario.patch.bev
        self.num_points = scenario.patch.num_points
        if cfg.map_rank > 2 * self.num_points:  # a 2N-dim covariance has rank <= 2N
            raise ConfigError(
                f"map_rank = {cfg.map_rank} exceeds 2N = {2 * self.num_points}, the dimension "
                "of an element's covariance (N points per polyline in the scenario)"
            )
        self._estimator = self._make_estimator()
        self._forecaster = self._make_forecaster()
        self.observation_space = observation_space(cfg, self.num_points)
        self._bounds = float_bounds(self.observation_space)
        self.action_space = action_space(cfg)
        self._low = self.action_space.low.astype(np.float64)
        self._high = self.action_space.high.astype(np.float64)
        self._corruptor = Corruptor(self.noise, self.num_points, self.bev)
        self._history = TrackHistory(cfg.history_steps + 1)
        self._scorer = EpisodeScorer()
        advice = self._backend.demand_advice()
        for metric in self._scorer.metrics:  # the sparse-traffic warning says what is set
            if isinstance(metric, TrafficNearby) and advice:
                metric.advice = advice
        self._build: RoadBuild | None = None
        self._links: NetworkLinks | None = None
        self._road: RoadContext | None = None
        self._extractor: PatchExtractor | None = None
        self._state = "idle"  # idle (no episode) | running | done
        self._warned_truncation = False

    # --- configuration ----------------------------------------------------------------------
    @classmethod
    def resolve_config(cls, config: dict[str, Any] | None) -> ClosedLoopConfig:
        """The id's defaults updated with `config` (top-level keys), validated."""
        if config is not None and not isinstance(config, dict):
            raise ConfigError(f"config must be a dict, got {type(config).__name__}")
        merged = {**cls.id_defaults, **(config or {})}
        resolved = from_dict(ClosedLoopConfig, merged)
        if cls.fixed_backend is not None and resolved.backend != cls.fixed_backend:
            raise ConfigError(
                f"this env id runs backend {cls.fixed_backend!r}, config asks for "
                f"{resolved.backend!r}; use simbench/ClosedLoop-v0 to choose"
            )
        return resolved

    @classmethod
    def default_config(cls) -> dict[str, Any]:
        """The defaults of this env id as a plain dict (highway-env style)."""
        return to_dict(cls.resolve_config(None))

    def _make_estimator(self) -> MapEstimator:
        cls = MAP_ESTIMATORS.get(self.config.map_estimator)
        return cls.create(self.config, self.noise, self.bev, self.num_points)

    def _make_forecaster(self) -> Forecaster:
        return FORECASTERS.get(self.config.forecaster).create(self.config, DT)

    # --- gymnasium API ----------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        opts = _reset_options(options)
        cfg = self.config
        if seed is None:
            seed = int(self.np_random.integers(0, 2**63 - 1))
        road_ss, traffic_ss, noise_ss, route_ss = np.random.SeedSequence(seed).spawn(4)
        road_seed = opts.get("road_seed", cfg.road_seed)
        if road_seed is None:
            road_seed = int(road_ss.generate_state(1, np.uint64)[0] >> np.uint64(1))
        traffic_rng = np.random.default_rng(opts.get("traffic_seed", traffic_ss))
        self._noise_rng = np.random.default_rng(opts.get("noise_seed", noise_ss))
        self._state = "idle"
        build = cached_build(self._road_source, road_seed)
        frames = self._backend.start(build, traffic_rng, cfg.history_steps, cfg.episode_s)
        links = self._backend.links  # known once the simulator has loaded the network
        if build is not self._build or links is not self._links:
            self._road = RoadContext(build.road_map, turnarounds=links.turnarounds)
            self._extractor = PatchExtractor(build.road_map, self.bev, self.num_points)
            self._routes = RouteGraph(build.road_map, links.turnarounds)
            self._build, self._links = build, links
        self._crossings = CrossingWatch(links)
        self._history.reset(frames)
        self._corruptor.reset(self._noise_rng, build.road_map)
        current = frames[-1]
        self._ego = current.ego.copy()
        self._ego_size = current.ego_size.copy()
        self._steer = 0.0
        self._accel = 0.0
        self._steps = 0
        self._scorer.reset(self._road, DT)
        lane = self._match(self._ego)
        self._route_rng = np.random.default_rng(route_ss)
        self._route = self._plan_route(lane)
        obs, _ = serve(self._observe(current, lane))
        self._last_obs = obs
        self._state = "running"
        return obs, {"time_s": 0.0, "road_seed": road_seed, **self._backend.start_info}

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        return serve(self.step_requests(action))

    def step_requests(
        self, action: Any
    ) -> Requests[tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]]:
        """`step` as a generator of its model requests (module docstring)."""
        if self._state != "running":
            what = "the episode has ended" if self._state == "done" else "no episode is running"
            raise EpisodeStateError(f"step() called but {what}; call reset() first")
        accel, steer = self._check_action(action)
        cfg = self.config
        ego = cfg.kinematics.step(self._ego, accel, steer, DT)
        try:
            frame = self._backend.step(ego)
        except SimulatorError as exc:
            self._state = "idle"
            if not cfg.truncate_on_simulator_error:
                raise
            return self._simulator_failed(exc)
        self._accel = (ego[3] - self._ego[3]) / DT
        self._ego, self._steer = ego, steer
        self._steps += 1
        self._history.push(frame)
        lane = self._match(ego)
        ran_red = self._crossings.ran_red(self._road.lane_ids[lane.lane], frame.signals)
        obs, record = yield from self._observe(frame, lane)
        self._last_obs = obs
        velocity = cfg.kinematics.velocity(ego, steer)
        metrics = self._scorer.update(
            SafetyFrame(
                time=self._steps * DT,
                ego_box=frame.ego_box,
                ego_velocity=velocity,
                ego_speed=float(ego[3]),
                agent_ids=frame.ids,
                agent_boxes=frame.boxes,
                agent_velocity=frame.velocity,
                lane=lane,
                forecast=record,
                ran_red_light=ran_red,
            )
        )
        assert self._road is not None
        reason = ""
        if cfg.terminate_on_collision and metrics["collision"]:
            reason = "collision"
        elif cfg.terminate_on_offroad and not self._road.on_road(ego[:2]):
            reason = "offroad"
        elif lane.dead_end and (
            lane.remaining < 0.5 * self._ego_size[0] + ego[3] * DT
            or (lane.remaining < END_OF_ROAD_M and ego[3] < END_OF_ROAD_SPEED)
        ):
            reason = "end_of_road"  # before the next step would take the front past the end
        terminated = bool(reason)
        truncated = not terminated and self._steps >= cfg.max_steps
        w = cfg.reward
        reward = (
            w.progress * metrics["progress_step_m"] / max(lane.speed_limit * DT, 1e-6)
            - w.collision * metrics["collision"]
            - w.offroad * metrics["offroad"]
        )
        info: dict[str, Any] = {"time_s": self._steps * DT, "metrics": metrics, "reason": reason}
        if terminated or truncated:
            self._state = "done"
            info["episode"] = {
                **self._scorer.summary(),
                "steps": self._steps,
                "reason": reason or "time_limit",
            }
        return obs, float(reward), terminated, truncated, info

    def _simulator_failed(
        self, exc: SimulatorError
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """The episode ends as truncated at the last observation (truncate_on_simulator_error):
        a trainer resets, and the backend starts a fresh simulation."""
        self._state = "done"
        summary = {**self._scorer.summary(), "steps": self._steps, "reason": "simulator_error"}
        info = {
            "time_s": self._steps * DT,
            "reason": "simulator_error",
            "simulator_error": str(exc),
            "episode": summary,
        }
        return self._last_obs, 0.0, False, True, info

    def close(self) -> None:
        """Release the simulator; a later `reset` starts a new one. Safe to call twice."""
        self._backend.close()
        self._state = "idle"
        super().close()

    # --- internals --------------------------------------------------------------------------
    def _check_action(self, action: Any) -> tuple[float, float]:
        try:
            a = np.asarray(action, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise InvalidActionError(f"action must be two numbers, got {action!r}") from None
        if a.shape != (2,):
            raise InvalidActionError(
                f"action must be (acceleration, steering), got {a.size} values"
            )
        if not np.isfinite(a).all():
            raise InvalidActionError(f"action must be finite, got {a.tolist()}")
        a = np.clip(a, self._low, self._high)
        return float(a[0]), float(a[1])

    def _plan_route(self, lane: LaneMatch) -> Route:
        length = lane.speed_limit * self.config.episode_s + ROUTE_MARGIN_M
        lanes = self._routes.plan(lane.lane, self._route_rng, length)
        return Route(self._routes, lanes, self._links)

    def _match(self, ego: np.ndarray) -> LaneMatch:
        assert self._road is not None
        return self._road.match(ego[:2], float(ego[2]))

    def _observe(
        self, frame: Frame, lane: LaneMatch
    ) -> Requests[tuple[dict[str, np.ndarray], ForecastRecord]]:
        cfg = self.config
        assert self._extractor is not None
        pose = frame.ego[:3]
        rot = rotation(float(pose[2]))
        rel = (frame.position - pose[:2]) @ rot
        dist = np.linalg.norm(rel, axis=1)
        near = np.flatnonzero(dist <= cfg.agent_radius_m)
        near = near[np.argsort(dist[near], kind="stable")]
        target, off_route = self._route.waypoint(pose[:2])
        if off_route > OFF_ROUTE_M:  # the ego took another branch: re-plan from here
            self._route = self._plan_route(lane)
            target, _ = self._route.waypoint(pose[:2])
        waypoint = (target - pose[:2]) @ rot
        if self._steps % cfg.map_update_steps == 0:  # a perception frame
            patch = self._extractor.extract(pose)
            observation = None
            if self._estimator.needs_observation:
                boxes = np.concatenate(
                    [
                        rel[near],
                        wrap_angle(frame.heading[near] - pose[2])[:, None],
                        frame.size[near],
                    ],
                    axis=1,
                )
                observation = self._corruptor.corrupt(patch, self._noise_rng, boxes)
            rank = cfg.map_rank if cfg.map_uncertainty == "full" else 0
            estimate = yield MapRequest(self._estimator, patch, observation, rank)
            self._map = (estimate, pose.copy())
        estimate = self._select_map(carry_map(*self._map, pose))
        chosen = near[: cfg.max_agents]
        ids = frame.ids[chosen]
        forecast = yield ForecastRequest(
            self._forecaster, self._history.tracks(ids, pose), estimate
        )
        obs = self._pack(frame, lane, estimate, chosen, rel, rot, forecast)
        obs["route"][:] = waypoint
        s_ego, _ = self._route.locate(pose[:2])
        observe_signals(obs, self._route.signals, s_ego, self._links, frame.signals, pose)
        clip_observation(obs, self._bounds)
        world = ego_to_world(forecast.loc, pose) if len(ids) else forecast.loc
        return obs, ForecastRecord(ids=ids, loc=world)

    def _select_map(self, est: MapEstimate) -> MapEstimate:
        """The nearest `max_map_elements` elements, with the configured uncertainty and R."""
        cfg = self.config
        e = len(est.classes)
        order = np.argsort(np.linalg.norm(est.mean, axis=-1).min(-1), kind="stable") if e else []
        keep = np.asarray(order, np.int64)[: cfg.max_map_elements]
        if e > cfg.max_map_elements and not self._warned_truncation:
            self._warned_truncation = True
            warnings.warn(
                f"a map estimate has {e} elements, more than max_map_elements = "
                f"{cfg.max_map_elements}: the farthest are left out of the observation (raise "
                "max_map_elements to keep them)",
                RuntimeWarning,
                stacklevel=2,
            )
        cov = est.point_cov[keep]
        same_rank = est.lowrank.shape[-1] == cfg.map_rank and est.lowrank.dtype == np.float32
        if cfg.map_uncertainty == "full" and same_rank:
            lowrank = est.lowrank[keep]  # a fresh array already, no padding needed
        else:
            lowrank = np.zeros((len(keep), self.num_points, 2, cfg.map_rank), np.float32)
        if cfg.map_uncertainty == "full":
            if not same_rank:
                r = min(cfg.map_rank, est.lowrank.shape[-1])
                lowrank[..., :r] = est.lowrank[keep][..., :r]
        elif cfg.map_uncertainty == "diag":
            cov = cov * np.eye(2, dtype=cov.dtype)
        else:
            cov = np.zeros_like(cov)
        return MapEstimate(
            classes=est.classes[keep],
            scores=np.clip(est.scores[keep], 0.0, 1.0),
            mean=est.mean[keep],
            point_cov=cov,
            lowrank=lowrank,
        )

    def _pack(
        self,
        frame: Frame,
        lane: LaneMatch,
        est: MapEstimate,
        chosen: np.ndarray,
        rel: np.ndarray,
        rot: np.ndarray,
        fc: ForecastArrays,
    ) -> dict[str, np.ndarray]:
        cfg = self.config
        obs = empty_observation(self.observation_space)
        yaw_rate = float(cfg.kinematics.yaw_rate(self._ego[3], self._steer))
        obs["ego"][:] = [
            self._ego[3],
            self._accel,
            self._steer,
            yaw_rate,
            lane.speed_limit,
            *self._ego_size,
        ]
        e = len(est.classes)
        obs["map_class"][:e] = est.classes
        obs["map_score"][:e] = est.scores
        obs["map_mask"][:e] = 1
        obs["map_points"][:e] = est.mean
        obs["map_point_cov"][:e] = est.point_cov
        obs["map_lowrank"][:e] = est.lowrank
        a = len(chosen)
        obs["agent_mask"][:a] = 1
        obs["agent_size"][:a] = frame.size[chosen]
        obs["forecast_loc"][:a] = fc.loc
        obs["forecast_prob"][:a] = fc.prob
        obs["forecast_scale"][:a] = fc.scale
        if "agent_state" in obs:
            obs["agent_state"][:a, :2] = rel[chosen]
            obs["agent_state"][:a, 2] = wrap_angle(frame.heading[chosen] - frame.ego[2])
            obs["agent_state"][:a, 3:] = frame.velocity[chosen] @ rot
        return obs


def _reset_options(options: dict[str, Any] | None) -> dict[str, int]:
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise ConfigError(f"reset options must be a dict, got {type(options).__name__}")
    unknown = sorted(set(options) - set(RESET_OPTIONS))
    if unknown:
        raise ConfigError(
            f"unknown reset option {unknown[0]!r}; allowed: {', '.join(RESET_OPTIONS)}"
        )
    out = {}
    for key, value in options.items():
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
            raise ConfigError(f"reset option {key} must be an integer >= 0, got {value!r}")
        out[key] = int(value)
    return out


class SumoClosedLoopEnv(ClosedLoopEnv):
    """simbench/ClosedLoop-SUMO-v0: the SUMO backend on the scenario's road."""

    id_defaults: ClassVar[dict[str, Any]] = {"backend": "sumo"}
    fixed_backend = "sumo"


class HighwayClosedLoopEnv(ClosedLoopEnv):
    """simbench/ClosedLoop-Highway-v0: highway-env's highway-v0 road (3 lanes) and traffic."""

    id_defaults: ClassVar[dict[str, Any]] = {
        "backend": "highway",
        "road_source": "highway",
        "road_params": {"env": "highway-v0", "env_config": {"lanes_count": 3}},
        "traffic": {"env_config": {"vehicles_count": 20}},
    }
    fixed_backend = "highway"


__all__ = ["RESET_OPTIONS", "ClosedLoopEnv", "HighwayClosedLoopEnv", "SumoClosedLoopEnv"]
