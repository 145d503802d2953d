"""The MapTR-style mapper: BEV raster -> polylines with class scores and structured uncertainty.

Modules: `config` (TOML schema), `model` (encoder, hierarchical-query decoder, heads), `heads`
(adapter to `simbench.uncertainty.HEADS`), `matching` (ordering-invariant Hungarian matching),
`losses`, `predict` (inference and MapTR post-processing), `evaluate` (mAP + calibration),
`export` (frozen predictions for the predictor) and `plot`.
"""

from simbench.models.mapper.config import MapperConfig, ModelConfig, load_mapper_config
from simbench.models.mapper.model import Mapper, MapperOutput

__all__ = ["Mapper", "MapperConfig", "MapperOutput", "ModelConfig", "load_mapper_config"]
