"""Safety datasets: schema, frame-by-frame writer, recording from simulation, labelling by rule, trajectory splits.

Importing it installs :mod:`lerobot_safety.data.window_queries` (faster LeRobot window loading) and
:mod:`lerobot_safety.data.episode_embedding` (faster saving of episodes with images).
"""

from lerobot_safety.data import episode_embedding, window_queries
from lerobot_safety.data.labelling import ImageRule, label_dataset
from lerobot_safety.data.schema import (
    ENV_STATE_KEY,
    FAILURE_KEY,
    MODALITIES,
    TERMINAL_KEY,
    check_safety_dataset_features,
    image_key,
    safety_features,
)
from lerobot_safety.data.splits import load_splits, save_splits, split_episodes
from lerobot_safety.data.writer import SafetyDatasetWriter

window_queries.install()
episode_embedding.install()

__all__ = [
    "ENV_STATE_KEY",
    "FAILURE_KEY",
    "MODALITIES",
    "TERMINAL_KEY",
    "ImageRule",
    "SafetyDatasetWriter",
    "check_safety_dataset_features",
    "image_key",
    "label_dataset",
    "load_splits",
    "safety_features",
    "save_splits",
    "split_episodes",
]
