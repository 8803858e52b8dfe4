"""Processors of the scripted demonstrator: batching and device only (it acts in physical units)."""

from lerobot.processor import make_default_pre_post_processors

from .configuration_unicycle_demonstrator import UnicycleDemonstratorConfig


def make_unicycle_demonstrator_pre_post_processors(config: UnicycleDemonstratorConfig, dataset_stats=None):
    return make_default_pre_post_processors(config, dataset_stats)
