"""The base of our LeRobot ``EnvConfig`` types: features, feature map, gym id and gym kwargs in one place.

An env's config subclasses :class:`SafetyEnvConfig`, registers itself with ``EnvConfig.register_subclass``,
sets the class attributes (gym id, state / action sizes, image modalities) and the defaults that differ
(fps, episode length, image size), and adds its own options to :meth:`SafetyEnvConfig.extra_gym_kwargs`.
Observations follow LeRobot's conventions: ``pixels/<modality>`` -> ``observation.images.<modality>``,
``agent_pos`` -> ``observation.state``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

__all__ = ["SafetyEnvConfig"]


@dataclass
class SafetyEnvConfig(EnvConfig):
    gym_id_: ClassVar[str]
    state_dim: ClassVar[int]
    action_dim: ClassVar[int]
    modalities: ClassVar[tuple[str, ...]] = ("rgb",)

    image_size: int = 64
    episode_length: int = 200
    init_distribution: str = "closed_loop"
    render_mode: str = "rgb_array"
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def image_shape(self, modality: str) -> tuple[int, int, int]:
        """``(H, W, 3)`` of a modality's frames (default: ``image_size`` square)."""
        return (self.image_size, self.image_size, 3)

    def __post_init__(self):
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(self.action_dim,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(self.state_dim,)),
            **{f"pixels/{m}": PolicyFeature(type=FeatureType.VISUAL, shape=self.image_shape(m)) for m in self.modalities},
        }
        self.features_map = {ACTION: ACTION, "agent_pos": OBS_STATE,
                             **{f"pixels/{m}": f"{OBS_IMAGES}.{m}" for m in self.modalities}}

    @property
    def package_name(self) -> str:
        return "lerobot_safety.envs"

    @property
    def gym_id(self) -> str:
        return self.gym_id_

    def extra_gym_kwargs(self) -> dict[str, Any]:
        return {}

    @property
    def gym_kwargs(self) -> dict:
        return {"image_size": self.image_size, "init_distribution": self.init_distribution,
                "episode_length": self.episode_length, "render_mode": self.render_mode, **self.extra_gym_kwargs()}
