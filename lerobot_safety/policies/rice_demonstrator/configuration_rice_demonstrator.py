"""Config of the scripted Rice Pouring operator as a LeRobot policy type."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.configs.policies import PreTrainedConfig
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_safety.envs.rice_pouring.config import N_ACTION, N_STATE
from lerobot_safety.envs.rice_pouring.demonstrator import DEMONSTRATOR_MODES
from lerobot_safety.policies.untrained_config import UntrainedPolicyConfig


@PreTrainedConfig.register_subclass("rice_demonstrator")
@dataclass
class RiceDemonstratorConfig(UntrainedPolicyConfig):
    """Scripted Rice Pouring operator (see :class:`lerobot_safety.envs.rice_pouring.demonstrator.RiceOperator`).

    Usable as a nominal policy in ``lerobot-eval --policy.type=rice_demonstrator --env.type=rice_pouring``:
    ``mode=pour`` (the method's nominal) tilts the bottle to ``max_tilt`` degrees (default 95, past the pour
    angle) at ``speed``, holds it ``hold_steps`` steps and returns upright; ``mode=operator`` is the
    human-like demonstrator. It has no weights; it reads only ``observation.state``.
    """

    mode: str = "pour"
    max_tilt: float | None = None
    speed: float | None = None
    hold_steps: int | None = None
    seed: int = 0

    def __post_init__(self):
        super().__post_init__()
        if self.mode not in DEMONSTRATOR_MODES:
            raise ValueError(f"mode must be one of {DEMONSTRATOR_MODES}, got {self.mode!r}")

    def validate_features(self) -> None:
        """It reads only ``observation.state``: every other input (images, privileged keys) is pruned."""
        state = (self.input_features or {}).get(OBS_STATE)
        if state is None or tuple(state.shape) != (N_STATE,):
            raise ValueError(
                f"rice_demonstrator needs {OBS_STATE} of {N_STATE} values (FR3 agent_pos) as input, "
                f"got {self.input_features}"
            )
        self.input_features = {OBS_STATE: state}
        if not self.output_features:
            self.output_features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(N_ACTION,))}
