"""Simulated perception: the noise world (corruptor with exact covariance) and the BEV raster.

Usage::

    config = from_dict(NoiseConfig, scenario.noise, "noise")
    corruptor = Corruptor(config, num_points, bev)
    corruptor.reset(rng, road_map)            # once per scene
    obs = corruptor.corrupt(patch, rng, agents)  # once per frame
    image = rasterize(obs, bev)                # (5, H, W) uint8
"""

from simbench.perception.config import (
    AlongLineNoise,
    Effects,
    NoiseConfig,
    RigidNoise,
    TemporalNoise,
    WhiteNoise,
)
from simbench.perception.corruptor import Corruptor
from simbench.perception.kernels import KERNELS
from simbench.perception.observation import Observation
from simbench.perception.raster import NUM_CHANNELS, raster_shape, rasterize

__all__ = [
    "KERNELS",
    "NUM_CHANNELS",
    "AlongLineNoise",
    "Corruptor",
    "Effects",
    "NoiseConfig",
    "Observation",
    "RigidNoise",
    "TemporalNoise",
    "WhiteNoise",
    "raster_shape",
    "rasterize",
]
