"""Config of the scripted Wax Melting operator as a LeRobot policy type."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs.policies import PreTrainedConfig

from lerobot_safety.envs.wax_melting.config import N_ACTION, N_STATE
from lerobot_safety.envs.wax_melting.demonstrator import DEMONSTRATOR_MODES
from lerobot_safety.policies.scripted import ScriptedOperatorConfig


@PreTrainedConfig.register_subclass("wax_demonstrator")
@dataclass
class WaxDemonstratorConfig(ScriptedOperatorConfig):
    """Scripted Wax Melting operator (see :class:`lerobot_safety.envs.wax_melting.demonstrator.WaxOperator`).

    Usable as a nominal policy in ``lerobot-eval --policy.type=wax_demonstrator --env.type=wax_melting``:
    ``mode=hold`` keeps the pan on the plate (the method's nominal), ``mode=lift`` lifts it at
    ``lift_step`` to ``lift_height`` metres, ``mode=operator`` is the teleop-like demonstrator. It has no
    weights; it reads only ``observation.state``.
    """

    modes, state_dim, action_dim = DEMONSTRATOR_MODES, N_STATE, N_ACTION

    mode: str = "hold"
    lift_step: int | None = None
    lift_height: float | None = None
