"""The Thermal Unicycle study (``lerobot-safety reproduce thermal_unicycle``): stages in :mod:`.study`."""

from lerobot_safety.registry import register_study
from lerobot_safety.reproduce.base import ReportSection, StudySpec
from lerobot_safety.reproduce.studies.thermal_unicycle.study import CONFIGS, PROFILES, ThermalUnicycleStudy

SECTIONS = (
    ReportSection("Observation signals: can the sensor see safety at all?",
                  "diagnostics/observability_raw/observability.md",
                  "Estimation gap: RGB's normalised MI far below IR's; RGB+IR about IR's."),
    ReportSection("World-model encoders: RGB", "diagnostics/observability_rgb/observability.md"),
    ReportSection("World-model encoders: MM (RGB+IR in)", "diagnostics/observability_mm/observability.md"),
    ReportSection("World-model encoders: RGB-MM (RGB in, IR reconstructed)",
                  "diagnostics/observability_rgb_mm/observability.md",
                  "RGB-MM's encoder MI stays near RGB's (it sees only RGB)."),
    ReportSection("Latent-state and 16-step open-loop classification: MM vs RGB", "diagnostics/rollout/rollout.md",
                  "MM's open-loop F1 above RGB's."),
    ReportSection("Latent-state and 16-step open-loop classification: RGB-MM", "diagnostics/rollout_rgb_mm/rollout.md",
                  "RGB-MM's open-loop prediction approaches MM's."),
    ReportSection("Prediction horizon: imagined vs true time to failure", "diagnostics/horizon/horizon.md",
                  "the MM model's imagined time to failure close to the true one (issue 17: within 25% on the median); "
                  "RGB cannot see the heat."),
    ReportSection("Closed loop: least-restrictive HJ filters from the standard start",
                  "closed_loop/comparison/comparison.md",
                  "RGB-only filter tends to stay in the disk and overheat; RGB+IR filter escapes."),
    ReportSection("MPS shield: conformal calibration", "mps/calibration/calibration_report.md"),
    ReportSection("MPS shield: closed loop after calibration", "mps/evaluation/report.md"),
)

STUDY_SPEC = register_study(StudySpec(
    name="thermal_unicycle",
    env="thermal_unicycle",
    title="Thermal Unicycle",
    description="estimation gap in a 2-D analogue of wax melting: RGB / MM / RGB-MM RSSMs, HJ filters, MPS shield",
    profiles=tuple(PROFILES),
    build=ThermalUnicycleStudy,
    sections=SECTIONS,
    result_files={"dataset": "dataset/manifest.json", "probe_dataset": "probe_dataset/manifest.json",
                  "diagnostics": "diagnostics/diagnostics.json",
                  "closed_loop": "closed_loop/closed_loop.json", "mps": "mps/mps.json"},
))

__all__ = ["CONFIGS", "PROFILES", "STUDY_SPEC", "ThermalUnicycleStudy"]
