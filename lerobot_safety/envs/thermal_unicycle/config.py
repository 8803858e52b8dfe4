"""LeRobot ``EnvConfig`` of the Thermal Unicycle (``lerobot-eval --env.type=thermal_unicycle``)."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.envs.configs import EnvConfig

from lerobot_safety.envs.config_base import SafetyEnvConfig

GYM_ID = "lerobot_safety/ThermalUnicycle-v0"


@EnvConfig.register_subclass("thermal_unicycle")
@dataclass
class ThermalUnicycleEnv(SafetyEnvConfig):
    """Thermal Unicycle (METHOD.md case study 1).

    The default task is the closed-loop safety test: start inside the hot disk with zero velocity and
    heat close to the threshold; an episode is a success iff it ends without ever exceeding ``h > 0.8``.
    Set ``init_distribution=uniform`` for the data-collection distribution.
    """

    gym_id_ = GYM_ID
    state_dim, action_dim, modalities = 4, 2, ("rgb", "ir")

    task: str | None = "ThermalUnicycle-v0"
    fps: int = 20  # dt = 0.05
    episode_length: int = 200
    image_size: int = 128
