"""Every ready lerobot-train config in configs/ parses as LeRobot's TrainPipelineConfig."""

import json
import logging
from pathlib import Path

import draccus
import lerobot.policies  # noqa: F401  (registers LeRobot's own policy types, e.g. diffusion)
import lerobot_env_safety  # noqa: F401
import pytest
from conftest import REPO_ROOT

import lerobot_safety.policies  # noqa: F401  (registers our policy types)

logging.getLogger("lerobot.configs.policies").setLevel(logging.ERROR)
TRAIN_CONFIGS = sorted(p for p in (REPO_ROOT / "lerobot_safety").rglob("configs/*.json") if "policy" in json.loads(p.read_text()))


def test_there_are_paper_and_cpu_profiles_for_every_trained_type():
    names = {p.stem for p in TRAIN_CONFIGS}
    for stem in ("rssm_rgb", "rssm_mm", "rssm_rgb_mm", "hj_filter_rgb", "hj_filter_mm", "hj_filter_rgb_mm",
                 "diffusion_nominal"):
        assert {f"{stem}_cpu", f"{stem}_paper"} <= names, stem


@pytest.mark.parametrize("path", TRAIN_CONFIGS, ids=lambda p: p.stem)
def test_train_config_parses(path: Path):
    from lerobot.configs.train import TrainPipelineConfig

    raw = json.loads(path.read_text())
    cfg = draccus.decode(TrainPipelineConfig, raw)
    assert cfg.policy.push_to_hub is False and cfg.wandb.enable is False
    # paper profiles target a GPU (LeRobot falls back to the CPU where there is none), CPU profiles the CPU
    assert raw["policy"]["device"] == ("cuda" if path.stem.endswith("_paper") else "cpu")
    features = getattr(cfg.policy, "input_features", None) or {}
    assert not {"observation.environment_state", "observation.failure"} & set(features), "privileged inputs"
