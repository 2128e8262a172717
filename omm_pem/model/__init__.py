"""The reference two-stage forecaster: reconstruction, then forecasting."""

from .output import ForecastOutput, StageOutput

__all__ = ["ForecastOutput", "StageOutput"]
