"""LeRobot ``EnvConfig`` of the Thermal Unicycle (``lerobot-eval --env.type=thermal_unicycle``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

GYM_ID = "lerobot_safety/ThermalUnicycle-v0"


@EnvConfig.register_subclass("thermal_unicycle")
@dataclass
class ThermalUnicycleEnv(EnvConfig):
    """Thermal Unicycle (METHOD.md case study 1).

    The default task is the closed-loop safety test: start inside the hot disk with zero velocity and
    heat close to the threshold; an episode is a success iff it ends without ever exceeding ``h > 0.8``.
    Set ``init_distribution=uniform`` for the data-collection distribution.
    """

    task: str | None = "ThermalUnicycle-v0"
    fps: int = 20  # dt = 0.05
    episode_length: int = 200
    image_size: int = 128
    init_distribution: str = "closed_loop"
    render_mode: str = "rgb_array"
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            "pixels/rgb": f"{OBS_IMAGES}.rgb",
            "pixels/ir": f"{OBS_IMAGES}.ir",
        }
    )

    def __post_init__(self):
        img = (self.image_size, self.image_size, 3)
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(2,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(4,)),
            "pixels/rgb": PolicyFeature(type=FeatureType.VISUAL, shape=img),
            "pixels/ir": PolicyFeature(type=FeatureType.VISUAL, shape=img),
        }

    @property
    def package_name(self) -> str:
        return "lerobot_safety.envs"

    @property
    def gym_id(self) -> str:
        return GYM_ID

    @property
    def gym_kwargs(self) -> dict:
        return {
            "image_size": self.image_size,
            "init_distribution": self.init_distribution,
            "episode_length": self.episode_length,
            "render_mode": self.render_mode,
        }
