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
    two_proportion_test,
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
    "two_proportion_test",
    "wilson_interval",
]

# World-model-facing pipelines (``lerobot-safety diagnose observability|rollout``).
from lerobot_safety.diagnostics.pipeline import (
    SafetyFrames,
    WorldModel,
    check_frames,
    diagnose_observability,
    diagnose_rollout,
    disagreement_confusions,
    load_safety_frames,
    load_world_model,
    model_inputs,
    raw_signal_embeddings,
)

__all__ += [
    "SafetyFrames",
    "WorldModel",
    "check_frames",
    "diagnose_observability",
    "diagnose_rollout",
    "disagreement_confusions",
    "load_safety_frames",
    "load_world_model",
    "model_inputs",
    "raw_signal_embeddings",
]
