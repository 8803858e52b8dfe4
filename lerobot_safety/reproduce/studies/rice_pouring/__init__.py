"""The Rice Pouring study (``lerobot-safety reproduce rice_pouring``): stages in :mod:`.study`."""

from lerobot_safety.registry import register_study
from lerobot_safety.reproduce.base import ReportSection, StudySpec
from lerobot_safety.reproduce.studies.rice_pouring.study import CONFIGS, PROFILES, RicePouringStudy

SECTIONS = (
    ReportSection("Must hold", "comparison/must_hold.md",
                  "Full bottle: both shields accept a spilling chunk at most at rate alpha; empty bottle: the "
                  "RGB+tactile shield pours significantly more often than the RGB one; eps(RGB) < eps(RGB+tactile)."),
    ReportSection("Observation signals: can a sensor tell a full bottle from an empty one before the spill?",
                  "diagnostics/observability_raw/observability.md",
                  "RGB sees a spill once it happens; tactile reveals the load (full vs empty) before it."),
    ReportSection("World-model encoders: RGB", "diagnostics/observability_rgb/observability.md"),
    ReportSection("World-model encoders: RGB+tactile", "diagnostics/observability_rgbt/observability.md"),
    ReportSection("Open-loop failure classification at the world model's clock: RGB+tactile vs RGB",
                  "diagnostics/rollout/rollout.md",
                  "RGB cannot predict a spill (prediction gap); RGB+tactile predicts it better."),
    ReportSection("MPS shield, RGB: conformal calibration on full-bottle pours", "mps_rgb/calibration/calibration_report.md",
                  "After calibration the RGB shield is far more conservative (much lower eps)."),
    ReportSection("MPS shield, RGB+tactile: conformal calibration on full-bottle pours",
                  "mps_rgbt/calibration/calibration_report.md"),
    ReportSection("MPS shields in closed loop: pour and fallback rates", "comparison/comparison.md",
                  "The RGB+tactile shield lets the empty bottle pour much more often; both fall back on the full "
                  "bottle at about rate 1 - alpha."),
)

STUDY_SPEC = register_study(StudySpec(
    name="rice_pouring",
    env="rice_pouring",
    title="Rice Pouring",
    description="prediction gap on the FR3: RGB vs RGB+tactile ViT world models, conformally calibrated MPS shields",
    profiles=tuple(PROFILES),
    build=RicePouringStudy,
    sections=SECTIONS,
    result_files={"dataset": "dataset/manifest.json", "diagnostics": "diagnostics/diagnostics.json",
                  "mps_rgb": "mps_rgb/mps.json", "mps_rgbt": "mps_rgbt/mps.json",
                  "comparison": "comparison/comparison.json"},
))

__all__ = ["CONFIGS", "PROFILES", "STUDY_SPEC", "RicePouringStudy"]
