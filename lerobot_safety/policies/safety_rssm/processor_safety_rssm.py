"""Pre- and post-processors of the ``safety_rssm`` policy type (LeRobot's standard processor steps).

Preprocessor: rename (identity) -> add a batch dim to unbatched inputs -> move to ``config.device`` ->
normalise. The normaliser acts only on ``config.input_features`` and ``action`` with
``config.normalization_mapping``: ``observation.state`` and ``action`` are standardised with the dataset
mean/std, images are left in ``[0, 1]`` (the model normalises each image modality itself, including
reconstruction targets that are not inputs). The safety label ``config.failure_key``, the privileged
``observation.environment_state``, the ``*_is_pad`` flags and ``episode_index`` pass through untouched:
they are not in the normaliser's features, and the stock batch converter keeps ``observation.*`` keys,
pad flags and the index keys.

Postprocessor: unnormalise ``action`` back to env units -> move to CPU (for wrappers that output
actions in the world model's normalised units, e.g. a latent safety filter's fallback actor).
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines
from lerobot.utils.constants import OBS_ENV_STATE

from .configuration_safety_rssm import SafetyRSSMConfig


def make_safety_rssm_pre_post_processors(
    config: SafetyRSSMConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Build the ``(preprocessor, postprocessor)`` pair; see the module docstring for what each step does."""
    config.validate_features()  # prunes input_features so that labels / privileged keys are never normalised
    normalized = {**config.input_features, **config.output_features}
    leaked = {config.failure_key, OBS_ENV_STATE} & set(normalized)
    if leaked:
        raise ValueError(f"{sorted(leaked)} must not be normalised or used as inputs")
    steps = make_default_policy_processor_steps(config, dataset_stats)
    return make_policy_processor_pipelines(
        input_steps=[steps.rename_observations, steps.add_batch_dim, steps.to_device, steps.normalize],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
