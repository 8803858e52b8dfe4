"""Processors of the scripted Rice Pouring operator: batching and device only (it acts in env units)."""

from lerobot.processor import make_default_pre_post_processors

from .configuration_rice_demonstrator import RiceDemonstratorConfig


def make_rice_demonstrator_pre_post_processors(config: RiceDemonstratorConfig, dataset_stats=None):
    return make_default_pre_post_processors(config, dataset_stats)
