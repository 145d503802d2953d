"""The env with learned components: a (tiny, untrained) mapper run and predictor run on disk."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from safetensors.torch import save_file

import simbench.env  # noqa: F401
from simbench.config import to_dict
from simbench.errors import ConfigError, InputFileError
from simbench.io import atomic_write_json
from simbench.models.mapper.config import mapper_config_from_dict
from simbench.models.predictor.config import PredictorConfig
from simbench.models.predictor.model import HiVTPredictor
from simbench.train.mapper import RunSpec, build_mapper, write_final
from simbench.train.predictor import PredictorRunConfig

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


@pytest.fixture(scope="module")
def mapper_run(tmp_path_factory):
    cfg = mapper_config_from_dict(
        {
            "model": {
                "head": "lrpd",
                "rank": 2,
                "num_queries": 6,
                "encoder_channels": [4, 4, 4],
                "d_model": 16,
                "num_heads": 2,
                "num_layers": 1,
                "dim_feedforward": 16,
            }
        }
    )
    out = tmp_path_factory.mktemp("mapper")
    write_final(build_mapper(cfg.model, 0), RunSpec(cfg, (), None, 0, 1), out, step=0)
    return out


@pytest.fixture(scope="module")
def predictor_run(tmp_path_factory):
    cfg = PredictorRunConfig(
        model=PredictorConfig(
            embed_dim=16,
            num_heads=2,
            temporal_layers=1,
            global_layers=1,
            num_modes=2,
            map_rank=4,
            map_embed_dim=16,
        )
    )
    out = tmp_path_factory.mktemp("predictor")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = HiVTPredictor(cfg.model)
    save_file(model.state_dict(), str(out / "model.safetensors"))
    atomic_write_json(out / "config.json", {"config": to_dict(cfg), "data": "", "maps": "gt"})
    return out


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
