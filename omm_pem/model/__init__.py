"""The reference two-stage forecaster: reconstruction, then forecasting."""

from .compiled import CompiledForecaster, shared_equal_constants
from .config import ForecasterConfig
from .forecaster import BimanualForecaster
from .output import ForecastOutput, StageOutput

__all__ = ["BimanualForecaster", "CompiledForecaster", "ForecasterConfig", "ForecastOutput", "StageOutput",
           "shared_equal_constants"]
