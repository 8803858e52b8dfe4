"""The Wax Melting study (``lerobot-safety reproduce wax_melting``): stages in :mod:`.study`."""

from lerobot_safety.registry import register_study
from lerobot_safety.reproduce.base import ReportSection, StudySpec
from lerobot_safety.reproduce.studies.wax_melting.study import CONFIGS, PROFILES, WaxMeltingStudy

SECTIONS = (
    ReportSection("Must hold: the method's findings", "must_hold/must_hold.md"),
    ReportSection("Observation signals: can the sensor see the wax temperature?",
                  "diagnostics/observability_raw/observability.md",
                  "Estimation gap: RGB's normalised MI far below IR's (RGB shows only melting, never temperature)."),
    ReportSection("World-model encoders: RGB", "diagnostics/observability_rgb/observability.md"),
    ReportSection("World-model encoders: MM (RGB+IR in)", "diagnostics/observability_mm/observability.md"),
    ReportSection("World-model encoders: RGB-MM (RGB in, RGB+IR reconstructed)",
                  "diagnostics/observability_rgb_mm/observability.md",
                  "RGB-MM's encoder mutual information stays near RGB's."),
    ReportSection("Latent-state and 16-step open-loop classification: MM vs RGB, and where they disagree",
                  "diagnostics/rollout/rollout.md", "MM's open-loop F1 above RGB's, most clearly where they disagree."),
    ReportSection("Latent-state and 16-step open-loop classification: RGB-MM", "diagnostics/rollout_rgb_mm/rollout.md",
                  "RGB-MM's open-loop prediction approaches MM's."),
    ReportSection("Closed loop: least-restrictive HJ filters around the hold-on-the-plate nominal",
                  "closed_loop/comparison/comparison.md",
                  "The RGB filter mostly fails to lift; MM always lifts, just before the threshold; RGB-MM always "
                  "lifts, but earlier and more variably."),
)

STUDY_SPEC = register_study(StudySpec(
    name="wax_melting",
    env="wax_melting",
    title="Wax Melting",
    description="estimation gap on the FR3: RGB / MM / RGB-MM RSSMs from teleop-style lifts, HJ filters, lift test",
    profiles=tuple(PROFILES),
    build=WaxMeltingStudy,
    sections=SECTIONS,
    result_files={"dataset": "dataset/manifest.json", "diagnostics": "diagnostics/diagnostics.json",
                  "closed_loop": "closed_loop/closed_loop.json", "must_hold": "must_hold/must_hold.json"},
))

__all__ = ["CONFIGS", "PROFILES", "STUDY_SPEC", "WaxMeltingStudy"]
