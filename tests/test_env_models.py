"""The env with learned components: a (tiny, untrained) mapper run and predictor run on disk
(fixtures `mapper_run`, `predictor_run` in conftest)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import simbench.env  # noqa: F401
from simbench.errors import ConfigError, InputFileError

SMALL = {
    "road_source": "procedural",
    "road_params": {"num_blocks": 2},
    "road_seed": 0,
    "episode_s": 1.0,
    "traffic": {"warmup_s": 3.5, "insertion_rate": 1.0},
    "max_agents": 4,
    "max_map_elements": 8,
    "map_rank": 4,
    "num_modes": 2,
}


def test_mapper_estimate_and_predictor_forecasts_reach_the_observation(mapper_run, predictor_run):
    config = {
        **SMALL,
        "map_estimator": "mapper",
        "mapper_run": str(mapper_run),
        "min_score": 0.0,  # an untrained mapper scores about 0.01 (focal prior)
        "forecaster": "predictor",
        "predictor_run": str(predictor_run),
    }
    env = gym.make("simbench/ClosedLoop-v0", config=config)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    m = obs["map_mask"] > 0
    assert m.sum() == 6  # every query of the run, min_score 0
    # LRPD head: a low-rank factor (rank 2 of the env's 4 columns) and positive marginals.
    assert obs["map_lowrank"][m][..., :2].any() and not obs["map_lowrank"][m][..., 2:].any()
    assert (np.diagonal(obs["map_point_cov"][m], axis1=-2, axis2=-1) > 0).all()
    a = obs["agent_mask"] > 0
    np.testing.assert_allclose(obs["forecast_prob"][a].sum(-1), 1.0, atol=1e-5)
    assert (obs["forecast_scale"][a] > 0).all()
    for _ in range(3):
        obs, *_ = env.step(np.zeros(2))
    assert env.observation_space.contains(obs)
    env.close()


def test_learned_runs_must_fit_the_env(mapper_run, predictor_run):
    with pytest.raises(ConfigError, match="K = 2 modes"):
        gym.make(
            "simbench/ClosedLoop-v0",
            config={
                **SMALL,
                "num_modes": 6,
                "forecaster": "predictor",
                "predictor_run": str(predictor_run),
            },
        )
    with pytest.raises(InputFileError, match="not a finished predictor run"):
        gym.make(
            "simbench/ClosedLoop-v0",
            config={**SMALL, "forecaster": "predictor", "predictor_run": str(mapper_run)},
        )
