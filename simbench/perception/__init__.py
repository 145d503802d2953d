"""Simulated perception: the noise world (corruptor with exact covariance) and the BEV raster.

Usage::

    config = from_dict(NoiseConfig, scenario.noise, "noise")
    corruptor = Corruptor(config, num_points, bev)
    corruptor.reset(rng, road_map)            # once per scene
    obs = corruptor.corrupt(patch, rng, agents)  # once per frame
    image = rasterize(obs, bev)                # (5, H, W) uint8; (6, H, W) with [noise.cue]
"""

from simbench.perception.config import (
    AlongLineNoise,
    Effects,
    NoiseConfig,
    RigidNoise,
    SensorCue,
    TemporalNoise,
    VaryNoise,
    WhiteNoise,
)
from simbench.perception.corruptor import Corruptor
from simbench.perception.kernels import KERNELS
from simbench.perception.law import LAW_COLUMNS
from simbench.perception.observation import Observation
from simbench.perception.raster import NUM_CHANNELS, raster_channels, raster_shape, rasterize

__all__ = [
    "KERNELS",
    "LAW_COLUMNS",
    "NUM_CHANNELS",
    "AlongLineNoise",
    "Corruptor",
    "Effects",
    "NoiseConfig",
    "Observation",
    "RigidNoise",
    "SensorCue",
    "TemporalNoise",
    "VaryNoise",
    "WhiteNoise",
    "raster_channels",
    "raster_shape",
    "rasterize",
]
