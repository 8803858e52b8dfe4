"""Diagnostics: observability probe, safety confusion table, Wilson intervals and plots."""

from lerobot_safety.diagnostics.plots import (
    plot_failure_probability_histogram,
    plot_frame_strips,
    plot_intervention_histogram,
    plot_rate_bars,
)
from lerobot_safety.diagnostics.stats import (
    ProbeResult,
    SafetyConfusion,
    observability_probe,
    safety_confusion,
    wilson_interval,
)

__all__ = [
    "ProbeResult",
    "SafetyConfusion",
    "observability_probe",
    "plot_failure_probability_histogram",
    "plot_frame_strips",
    "plot_intervention_histogram",
    "plot_rate_bars",
    "safety_confusion",
    "wilson_interval",
]
