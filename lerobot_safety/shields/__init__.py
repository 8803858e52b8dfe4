"""Safety shields: conformal calibration of the model-predictive shield threshold."""

from lerobot_safety.shields.conformal import (
    conformal_rank,
    conformal_report,
    conformal_threshold,
    minimum_calibration_samples,
)

__all__ = ["conformal_rank", "conformal_report", "conformal_threshold", "minimum_calibration_samples"]
