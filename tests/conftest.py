"""Shared fixtures."""

import pytest
import torch

from simbench.models.mapper.config import mapper_config_from_dict
from simbench.models.mapper.run import build_mapper
from simbench.models.predictor.config import PredictorConfig
from simbench.models.predictor.run import PredictorRunConfig, write_untrained_run
from simbench.train.mapper import RunSpec, write_final


@pytest.fixture
def one_torch_thread():
    """One torch thread: the tests are small, and oversubscribed cores slow them badly."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def mapper_run(tmp_path_factory):
    """A tiny untrained LRPD mapper run on disk."""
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


@pytest.fixture(scope="session")
def predictor_run(tmp_path_factory):
    """A tiny untrained predictor run on disk (K = 2 modes, R = 4)."""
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
    return write_untrained_run(cfg, tmp_path_factory.mktemp("predictor"))
