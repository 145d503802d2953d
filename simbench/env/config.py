"""The closed-loop env's configuration: one frozen, validated dataclass.

Pass it as a plain dict, ``gym.make("simbench/ClosedLoop-v0", config={...})``; unknown keys,
wrong types and out-of-range values raise `ConfigError` naming the key, and options that
would have no effect (a mapper run without the mapper estimator, ...) are errors too.
`ClosedLoopEnv.default_config()` returns the defaults as a dict.

The observation and action spaces are fixed by the config (max_agents, max_map_elements,
map_rank R, num_modes K, horizon_s → F steps, the scenario's N) and never change between
episodes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from simbench.config import ADDED_FIELD, check_choice, check_range
from simbench.env.backends import ENV_BACKENDS
from simbench.env.kinematics import BicycleModel
from simbench.env.perception.forecasters import FORECASTERS
from simbench.env.perception.map_estimators import MAP_ESTIMATORS
from simbench.errors import ConfigError

MAP_UNCERTAINTY = ("full", "diag", "none")
STEP_S = 0.1


@dataclass(frozen=True)
class ActionConfig:
    """The action box: acceleration in [−max_brake, max_accel] m/s², steering in
    [−max_steer, max_steer] rad. Out-of-box actions are clipped to it; NaN is an error."""

    max_accel: float = 3.0
    max_brake: float = 6.0
    max_steer: float = 0.5

    def __post_init__(self) -> None:
        check_range("action.max_accel", self.max_accel, 0.0, 20.0, lo_open=True)
        check_range("action.max_brake", self.max_brake, 0.0, 20.0, lo_open=True)
        check_range("action.max_steer", self.max_steer, 0.0, 1.2, lo_open=True)


@dataclass(frozen=True)
class RewardConfig:
    """reward = progress · (metres along the lane / (speed limit · dt)) − collision · [hit]
    − offroad · [a corner off the drivable area]."""

    progress: float = 1.0
    collision: float = 10.0
    offroad: float = 1.0

    def __post_init__(self) -> None:
        for name in ("progress", "collision", "offroad"):
            check_range(f"reward.{name}", getattr(self, name), 0.0, 1e6)


@dataclass(frozen=True)
class ClosedLoopConfig:
    """Closed-loop env configuration.

    backend: "sumo" or "highway" (a name in `simbench.env.backends.ENV_BACKENDS`).
    scenario: a built-in scenario name or a TOML path; gives the road source, the noise
        profile, the BEV range and N, the points per polyline.
    road_source / road_params: replace the scenario's road (e.g. "highway" with
        ``{"env": "highway-v0"}``); road_params needs road_source.
    noise: replaces the scenario's [noise] table.
    road_seed: one fixed road for every episode (otherwise each episode draws its own).
    traffic: the backend's table (`SumoEnvConfig`, `HighwayEnvConfig`).
    episode_s: episode length, seconds (truncation).
    history_s / horizon_s: agent history given to the forecaster and forecast horizon (F
        steps of 0.1 s), seconds.
    max_agents / max_map_elements: padding sizes of the observation (nearest first); a patch
        with more map elements than max_map_elements keeps the nearest and warns (once).
    max_signals: traffic-light stop lines on the route ahead in the observation.
    map_rank: R, low-rank columns per map element in the observation.
    num_modes: K forecast modes.
    agent_radius_m: other vehicles farther than this from the ego are not observed.
    map_estimator: a name in `MAP_ESTIMATORS` (`simbench.env.perception.map_estimators`); built
        in: "oracle" (ground-truth patch), "observation" (the corrupted observation with its
        exact covariance) and "mapper" (a trained mapper, `mapper_run`).
    map_uncertainty: what reaches the observation of the estimate's uncertainty: "full"
        (low-rank + diagonal), "diag" (the diagonal only) or "none" (means only).
    map_update_s: perception and map estimation run every map_update_s seconds (a whole
        number of 0.1 s steps; 0.1 = every step); in between, the last estimate is carried
        into the current ego frame by the ego's own motion (exact odometry), as an onboard
        stack propagates its map between sensor frames. The corruptor's AR(1) ρ is per
        perception frame, so 0.5 s gives the datasets' temporal correlation (keyframes at
        2 Hz) and a mapper's cost per simulated second falls by the same factor.
    mapper_run: a trained mapper run directory (map_estimator = "mapper" only).
    min_score: mapper queries scoring below this are dropped (map_estimator = "mapper" only;
        default 0.3).
    forecaster: a name in `FORECASTERS` (`simbench.env.perception.forecasters`); built in:
        "oracle" (constant velocity of the true states), "constant_velocity" (from the last two
        history positions) and "predictor" (a trained predictor, `predictor_run`).
    predictor_run: a finished predictor run directory (forecaster = "predictor" only).
    trust_unverified: load a mapper_run / predictor_run whose weights have no recorded sha256
        (a recorded one that differs is refused all the same).
    include_agent_states: add the agents' current [x, y, yaw, vx, vy] to the observation.
    terminate_on_collision / terminate_on_offroad: end the episode when the ego hits a
        vehicle / its centre leaves the drivable area.
    truncate_on_simulator_error: a simulator failure in `step` (`SimulatorError`, e.g. the
        SUMO child of ``traffic.interface = "traci"`` crashed) ends the episode as truncated
        (info ``reason`` "simulator_error") instead of raising, so that an RL trainer resets
        and goes on; the next reset starts a fresh simulation.
    """

    backend: str = "sumo"
    scenario: str = "correlated"
    road_source: str | None = None
    road_params: dict[str, Any] | None = None
    noise: dict[str, Any] | None = None
    road_seed: int | None = None
    traffic: dict[str, Any] = field(default_factory=dict)
    episode_s: float = 20.0
    history_s: float = 2.0
    horizon_s: float = 3.0
    max_agents: int = 16
    max_map_elements: int = 128
    max_signals: int = 4
    map_rank: int = 16
    num_modes: int = 6
    agent_radius_m: float = 50.0
    map_estimator: str = "observation"
    map_uncertainty: str = "full"
    map_update_s: float = STEP_S
    mapper_run: str | None = None
    min_score: float | None = None
    forecaster: str = "constant_velocity"
    predictor_run: str | None = None
    trust_unverified: bool = field(default=False, metadata=ADDED_FIELD)
    include_agent_states: bool = False
    terminate_on_collision: bool = True
    terminate_on_offroad: bool = True
    truncate_on_simulator_error: bool = False
    action: ActionConfig = field(default_factory=ActionConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    kinematics: BicycleModel = field(default_factory=BicycleModel)

    def __post_init__(self) -> None:
        check_choice("backend", self.backend, ENV_BACKENDS.names())
        check_range("episode_s", self.episode_s, STEP_S, 3600.0)
        for name in ("history_s", "horizon_s", "map_update_s"):
            value = getattr(self, name)
            check_range(name, value, STEP_S, 60.0)
            if abs(value / STEP_S - round(value / STEP_S)) > 1e-6:
                raise ConfigError(f"{name} = {value} must be a whole number of 0.1 s steps")
        check_range("max_agents", self.max_agents, 1, 256)
        check_range("max_map_elements", self.max_map_elements, 1, 1024)
        check_range("max_signals", self.max_signals, 1, 64)
        check_range("map_rank", self.map_rank, 1, 256)
        check_range("num_modes", self.num_modes, 1, 64)
        check_range("agent_radius_m", self.agent_radius_m, 0.0, 1000.0, lo_open=True)
        if self.min_score is not None:
            check_range("min_score", self.min_score, 0.0, 1.0)
            if self.map_estimator != "mapper":
                raise ConfigError(
                    f"min_score is only used with map_estimator = 'mapper' "
                    f"(got {self.map_estimator!r})"
                )
        check_choice("map_estimator", self.map_estimator, MAP_ESTIMATORS.names())
        check_choice("map_uncertainty", self.map_uncertainty, MAP_UNCERTAINTY)
        check_choice("forecaster", self.forecaster, FORECASTERS.names())
        if self.road_seed is not None:
            check_range("road_seed", self.road_seed, 0, 2**63 - 1)
        if self.road_params is not None and self.road_source is None:
            raise ConfigError("road_params needs road_source (the source the params are for)")
        _needs("mapper_run", self.mapper_run, "map_estimator", self.map_estimator, "mapper")
        _needs("predictor_run", self.predictor_run, "forecaster", self.forecaster, "predictor")

    @property
    def history_steps(self) -> int:
        return round(self.history_s / STEP_S)

    @property
    def future_steps(self) -> int:
        return round(self.horizon_s / STEP_S)

    @property
    def max_steps(self) -> int:
        return round(self.episode_s / STEP_S)

    @property
    def map_update_steps(self) -> int:
        return round(self.map_update_s / STEP_S)


def _needs(key: str, value: str | None, switch: str, chosen: str, wanted: str) -> None:
    if chosen == wanted and not value:
        raise ConfigError(f"{switch} = {wanted!r} needs {key}")
    if chosen != wanted and value:
        raise ConfigError(f"{key} is only used with {switch} = {wanted!r} (got {chosen!r})")


__all__ = ["ActionConfig", "ClosedLoopConfig", "RewardConfig"]
