"""Every shipped lerobot-train config parses as LeRobot's TrainPipelineConfig and holds only non-defaults."""

import json
import logging
from pathlib import Path

import draccus
import lerobot.policies  # noqa: F401  (registers LeRobot's own policy types, e.g. diffusion)
import pytest

import lerobot_safety.policies  # noqa: F401  (registers our policy types)
from lerobot_safety.reproduce.configs import config_path, resolve_train_config, shipped_configs

logging.getLogger("lerobot.configs.policies").setLevel(logging.ERROR)
SHIPPED = [p for names in shipped_configs().values() for p in names.values()]
TRAIN_CONFIGS = [p for p in SHIPPED if "policy" in json.loads(p.read_text())]
# kept although they equal a default: what lerobot-train needs (type, repo_id) and the device a profile targets
ALWAYS_KEPT = {"type", "repo_id", "device", "mode"}


def test_there_are_paper_and_cpu_profiles_for_every_trained_type():
    names = {p.stem for p in TRAIN_CONFIGS}
    for stem in ("rssm_rgb", "rssm_mm", "rssm_rgb_mm", "hj_filter", "diffusion_nominal"):
        assert {f"{stem}_cpu", f"{stem}_paper"} <= names, stem


def test_config_path_names_a_shipped_config():
    path = config_path("thermal_unicycle/rssm_mm_cpu")
    assert path.is_absolute() and path.name == "rssm_mm_cpu.json" and path.is_file()
    assert config_path("thermal_unicycle/rssm_mm_cpu.json") == path
    with pytest.raises(ValueError, match="shipped configs: .*thermal_unicycle/hj_filter_cpu"):
        config_path("thermal_unicycle/rssm_xx_cpu")


@pytest.mark.parametrize("path", TRAIN_CONFIGS, ids=lambda p: p.stem)
def test_train_config_parses(path: Path):
    raw = json.loads(path.read_text())
    cfg = resolve_train_config(path)
    assert cfg.policy.push_to_hub is False and cfg.wandb.enable is False
    # paper profiles target a GPU (LeRobot falls back to the CPU where there is none), CPU profiles the CPU
    assert raw["policy"]["device"] == ("cuda" if path.stem.endswith("_paper") else "cpu")
    features = getattr(cfg.policy, "input_features", None) or {}
    assert not {"observation.environment_state", "observation.failure"} & set(features), "privileged inputs"


def _defaults_kept(raw: dict, default: dict, where: str = "") -> list[str]:
    """Keys of ``raw`` (recursively) whose value equals the default and that are not in ALWAYS_KEPT."""
    kept = []
    for key, value in raw.items():
        if key in ALWAYS_KEPT:
            continue
        if isinstance(value, dict) and isinstance(default.get(key), dict):
            kept += _defaults_kept(value, default[key], f"{where}{key}.")
        elif key in default and default[key] == value:
            kept.append(f"{where}{key}")
    return kept


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_shipped_config_holds_only_non_defaults(path: Path):
    """One place per default: a shipped config repeats no default of its dataclasses."""
    raw = json.loads(path.read_text())
    if "policy" in raw:
        from lerobot.configs.train import TrainPipelineConfig

        bare = {"dataset": {"repo_id": raw["dataset"]["repo_id"]}, "policy": {"type": raw["policy"]["type"]}}
        default = draccus.encode(draccus.decode(TrainPipelineConfig, bare))
    else:
        from lerobot_safety.policies.safety_shield.configuration_safety_shield import SafetyShieldConfig

        default = draccus.encode(SafetyShieldConfig(hj_path="unused"))
        unknown = set(raw) - set(default)
        assert not unknown, f"{path.name}: not SafetyShieldConfig fields: {sorted(unknown)}"
    assert not _defaults_kept(raw, default), f"{path.name} repeats defaults: {_defaults_kept(raw, default)}"
