"""Pre- and post-processors of the ``safety_vit_wm`` policy type: the world models' standard pipeline.

Like ``safety_rssm`` (:func:`~lerobot_safety.policies.safety_rssm.processor_safety_rssm.make_safety_rssm_pre_post_processors`,
which this delegates to): ``observation.state`` and ``action`` standardised with the dataset mean/std,
images left in ``[0, 1]`` for the patch encoders, the safety label and pad flags passed through untouched;
the postprocessor un-normalises actions.
"""

from __future__ import annotations

from typing import Any

import torch

from lerobot_safety.policies.safety_rssm.processor_safety_rssm import make_safety_rssm_pre_post_processors

from .configuration_safety_vit_wm import SafetyViTWMConfig


def make_safety_vit_wm_pre_post_processors(
    config: SafetyViTWMConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> tuple[Any, Any]:
    """Build the ``(preprocessor, postprocessor)`` pair (see the module docstring)."""
    return make_safety_rssm_pre_post_processors(config, dataset_stats)
