"""HiVT-style, uncertainty-aware trajectory predictor."""

from simbench.models.predictor.config import PredictorConfig
from simbench.models.predictor.inputs import PredictorInput
from simbench.models.predictor.loss import prediction_loss
from simbench.models.predictor.model import Forecast, HiVTPredictor

__all__ = ["Forecast", "HiVTPredictor", "PredictorConfig", "PredictorInput", "prediction_loss"]
