"""Processors of ``safety_shield``: batching and device only.

The shield receives env observations in env units and returns actions in env units; inside, it applies
the nominal policy's and the world model's own (saved) processors to their inputs and outputs.
"""

from lerobot.processor import make_default_pre_post_processors

from .configuration_safety_shield import SafetyShieldConfig


def make_safety_shield_pre_post_processors(config: SafetyShieldConfig, dataset_stats=None):
    return make_default_pre_post_processors(config, dataset_stats)
