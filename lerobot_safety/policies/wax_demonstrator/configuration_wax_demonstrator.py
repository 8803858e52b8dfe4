"""Config of the scripted Wax Melting operator as a LeRobot policy type."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.configs.policies import PreTrainedConfig
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_safety.envs.wax_melting.config import N_ACTION, N_STATE
from lerobot_safety.envs.wax_melting.demonstrator import DEMONSTRATOR_MODES
from lerobot_safety.policies.untrained_config import UntrainedPolicyConfig


@PreTrainedConfig.register_subclass("wax_demonstrator")
@dataclass
class WaxDemonstratorConfig(UntrainedPolicyConfig):
    """Scripted Wax Melting operator (see :class:`lerobot_safety.envs.wax_melting.demonstrator.WaxOperator`).

    Usable as a nominal policy in ``lerobot-eval --policy.type=wax_demonstrator --env.type=wax_melting``:
    ``mode=hold`` keeps the pan on the plate (the method's nominal), ``mode=lift`` lifts it at
    ``lift_step`` to ``lift_height`` metres, ``mode=operator`` is the teleop-like demonstrator. It has no
    weights; it reads only ``observation.state``.
    """

    mode: str = "hold"
    lift_step: int | None = None
    lift_height: float | None = None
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
                f"wax_demonstrator needs {OBS_STATE} of {N_STATE} values (FR3 agent_pos) as input, "
                f"got {self.input_features}"
            )
        self.input_features = {OBS_STATE: state}
        if not self.output_features:
            self.output_features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(N_ACTION,))}
