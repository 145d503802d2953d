"""What a planner is and how the built-in one is set: the `Planner` protocol, the `PLANNERS`
registry (name -> planner class) that rollouts and the CLI read, and the built-in lane
planner's `PlannerConfig` and last decision `Plan` (`simbench.planning.lane`).

A planner is a policy on the closed-loop env's observation dict alone (ego frame, see
`simbench.env.spaces`), so it runs on any env with the same spaces. A new planner is one
module with a class that satisfies `Planner`, registered with
``@PLANNERS.register(name)``, and imported by `simbench.planning` (which registers the
built-in ones); ``simbench rollout --planner NAME`` and `RolloutSpec.planner_name` then run
it, with ``--planner-param KEY=VALUE`` / `RolloutSpec.planner` as its `Config`'s keys.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np

from simbench.config import check_range
from simbench.errors import ConfigError
from simbench.registry import Registry


class Planner(Protocol):
    """A closed-loop policy: ``for_env(env, config, rng).act(obs) -> action``.

    Config: the frozen dataclass of its settings (validated in ``__post_init__``, errors naming
    the key); `for_env` takes it or a dict of its keys. rng: the only source of the planner's
    randomness. `act` returns the action (acceleration m/s², steering rad), float32, within
    the env's action box; `reset` starts a new episode.
    """

    Config: ClassVar[type]

    @classmethod
    def for_env(
        cls, env: Any, config: Any = None, rng: np.random.Generator | None = None
    ) -> Planner: ...

    def reset(self, rng: np.random.Generator | None = None) -> None: ...

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...


PLANNERS: Registry[type[Planner]] = Registry("planner")
DEFAULT_PLANNER = "lane"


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
        for braking when the chosen candidate's collision risk exceeds emergency_risk or it
        is a hard stop.
        max_steer_rate: rad/s.
    wheelbase: of the ego, for pure pursuit.
    obey_signals: stop at red (and yellow) lights, module docstring.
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
    obey_signals: bool = True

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


__all__ = ["DEFAULT_PLANNER", "PLANNERS", "Plan", "Planner", "PlannerConfig"]
