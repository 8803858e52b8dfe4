"""Config of the scripted Thermal Unicycle demonstrator as a LeRobot policy type."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.configs.policies import PreTrainedConfig
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_safety.envs.thermal_unicycle.demonstrator import DEMONSTRATOR_MODES
from lerobot_safety.policies.untrained_config import UntrainedPolicyConfig


@PreTrainedConfig.register_subclass("unicycle_demonstrator")
@dataclass
class UnicycleDemonstratorConfig(UntrainedPolicyConfig):
    """Teleop-like scripted driver (see :class:`lerobot_safety.envs.thermal_unicycle.demonstrator.UnicycleDemonstrator`).

    Usable for recording (``lerobot-safety record --policy goal``) and as a nominal policy in
    ``lerobot-eval --policy.type=unicycle_demonstrator --env.type=thermal_unicycle``. It has no weights.
    ``goal=[0, 0]`` gives the "stay on the hot plate" nominal; ``mode=stay`` brakes to standstill.
    """

    mode: str = "goal"
    goal: list[float] | None = None
    cruise_speed: float = 0.6
    noise_scale: float = 0.3
    seed: int = 0

    def __post_init__(self):
        super().__post_init__()
        if self.mode not in DEMONSTRATOR_MODES:
            raise ValueError(f"mode must be one of {DEMONSTRATOR_MODES}, got {self.mode!r}")
        if self.goal is not None and len(self.goal) != 2:
            raise ValueError(f"goal must be [x, y], got {self.goal}")

    def validate_features(self) -> None:
        """It reads only ``observation.state``: every other input (images, privileged keys) is pruned."""
        state = (self.input_features or {}).get(OBS_STATE)
        if state is None or tuple(state.shape) != (4,):
            raise ValueError(
                f"unicycle_demonstrator needs {OBS_STATE} = (px, py, theta, v) as input, got {self.input_features}"
            )
        self.input_features = {OBS_STATE: state}
        if not self.output_features:
            self.output_features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(2,))}
