"""Processors of the scripted Wax Melting operator: batching and device only (it acts in env units)."""

from lerobot.processor import make_default_pre_post_processors

from .configuration_wax_demonstrator import WaxDemonstratorConfig


def make_wax_demonstrator_pre_post_processors(config: WaxDemonstratorConfig, dataset_stats=None):
    return make_default_pre_post_processors(config, dataset_stats)
