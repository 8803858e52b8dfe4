"""Processors of ``hj_filter``: exactly the frozen world model's own saved processors.

The HJ critic and actor live in the world model's latent space and its *normalised action space*, so the
filter must see observations and actions normalised exactly as the world model was trained. Instead of
rebuilding a normaliser from the statistics ``lerobot-train`` passes (those of the dataset the filter is
trained on, which may differ from the world model's), this factory loads the world model's saved
``policy_preprocessor`` / ``policy_postprocessor`` pipelines (with their statistics) from
``config.world_model_path``:

* preprocessor: rename (identity) -> batch dim -> device -> normalise ``observation.state`` (if the world
  model uses it) and ``action`` with the world model's mean/std; images pass through in ``[0, 1]``;
* postprocessor: un-normalise ``action`` with the world model's action statistics -> CPU (env units).

``lerobot-train`` saves these pipelines with every checkpoint, and ``lerobot-eval`` loads them from the
filter's folder, so training, the saved filter and the world model normalise identically.
The ``dataset_stats`` argument is accepted for LeRobot's factory signature and deliberately ignored.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.processor import PolicyAction, PolicyProcessorPipeline

from .configuration_hj_filter import HJFilterConfig


def load_world_model_processors(world_model_path: str | Path, device: str = "cpu"):
    """``(preprocessor, postprocessor)`` saved with a pretrained world model folder."""
    from lerobot.policies.factory import make_pre_post_processors

    folder = Path(world_model_path)
    for name in ("policy_preprocessor.json", "policy_postprocessor.json"):
        if not (folder / name).is_file():
            raise FileNotFoundError(f"{folder / name} is missing: the world model folder must hold its processors")
    wm_cfg = PreTrainedConfig.from_pretrained(folder)
    return make_pre_post_processors(
        wm_cfg, pretrained_path=str(folder), preprocessor_overrides={"device_processor": {"device": device}}
    )


def make_hj_filter_pre_post_processors(
    config: HJFilterConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The world model's own pipelines (see the module docstring); ``dataset_stats`` is ignored."""
    config.validate_features()
    return load_world_model_processors(config.world_model_path, config.device or "cpu")
