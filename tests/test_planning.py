"""Planners are plug-ins: the `Planner` protocol and the `PLANNERS` registry that rollouts and
``simbench rollout --planner`` read."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import pytest

from simbench.cli import main
from simbench.config import check_range, from_dict
from simbench.env.rollouts.journal import rollout_fingerprint
from simbench.env.rollouts.rollout import RolloutSpec, run_episode, validate, variant_config
from simbench.errors import ConfigError
from simbench.planning import DEFAULT_PLANNER, PLANNERS, LanePlanner, PlannerConfig
from tests.test_env_rollout import TINY

BRAKE = "test-brake"


@dataclass(frozen=True)
class BrakeConfig:
    decel: float = 6.0

    def __post_init__(self) -> None:
        check_range("planner.decel", self.decel, 0.0, 20.0, lo_open=True)


class Brake:
    """A planner in one class: brake at `decel`, wheels straight (it stands still at once)."""

    Config: ClassVar[type] = BrakeConfig

    def __init__(self, config: BrakeConfig) -> None:
        self.config = config

    @classmethod
    def for_env(cls, env: Any, config: Any = None, rng: np.random.Generator | None = None) -> Brake:
        if not isinstance(config, BrakeConfig):
            config = from_dict(BrakeConfig, config or {}, "planner")
        return cls(config)

    def reset(self, rng: np.random.Generator | None = None) -> None:
        pass

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.array([-self.config.decel, 0.0], np.float32)


PLANNERS.add(BRAKE, Brake)  # this test module is imported once per session


def _spec(**changes: Any) -> RolloutSpec:
    return RolloutSpec(
        variants=(("oracle", variant_config("oracle")),),
        env_config={"scenario": "correlated", **TINY},
        episodes=1,
        **changes,
    )


def test_the_built_in_planner_is_registered_with_its_config() -> None:
    assert DEFAULT_PLANNER in PLANNERS and PLANNERS.get(DEFAULT_PLANNER) is LanePlanner
    assert LanePlanner.Config is PlannerConfig
    assert _spec().planner_name == DEFAULT_PLANNER
    with pytest.raises(ConfigError, match="planner_name = 'psychic' is not one of"):
        _spec(planner_name="psychic")


def test_rollouts_validate_the_chosen_planners_own_config() -> None:
    with pytest.raises(ConfigError, match="planner.map_samples"):
        validate(_spec(planner={"map_samples": 0}))
    with pytest.raises(ConfigError, match="planner.decel"):
        validate(_spec(planner_name=BRAKE, planner={"decel": -1.0}))
    with pytest.raises(ConfigError, match="unknown key"):
        validate(_spec(planner_name=BRAKE, planner={"map_samples": 4}))


def test_the_fingerprint_names_a_planner_other_than_the_built_in_one() -> None:
    assert "planner_name" not in rollout_fingerprint(_spec())
    assert rollout_fingerprint(_spec(planner_name=BRAKE))["planner_name"] == BRAKE


def test_a_registered_planner_drives_the_rollout_and_the_cli(capsys) -> None:
    lane = run_episode(_spec(), 0)[0]
    brake = run_episode(_spec(planner_name=BRAKE), 0)[0]
    assert lane["env_seed"] == brake["env_seed"]  # the same episode, another driver
    assert brake["progress_m"] < lane["progress_m"]
    params = [  # TINY as TOML values
        'road_source="procedural"',
        "road_params={num_blocks = 2}",
        "traffic={warmup_s = 3.5, insertion_rate = 1.0}",
        "max_agents=4",
        "max_map_elements=12",
        "map_rank=4",
        "num_modes=2",
    ]
    argv = ["rollout", "--episodes", "1", "--map-source", "oracle", "--episode-s", "1.5"]
    for p in params:
        argv += ["--param", p]
    assert main([*argv, "--planner", BRAKE, "--planner-param", "decel=6.0", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["planner"] == BRAKE
    assert printed["variants"]["oracle"]["metrics"]["progress_m"]["mean"] == pytest.approx(
        brake["progress_m"]
    )
    assert main([*argv, "--planner", "psychic"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("simbench: error: planner_name = 'psychic'") and "\n" not in err
