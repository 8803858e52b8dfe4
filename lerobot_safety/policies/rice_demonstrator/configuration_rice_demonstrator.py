"""Config of the scripted Rice Pouring operator as a LeRobot policy type."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs.policies import PreTrainedConfig

from lerobot_safety.envs.rice_pouring.config import N_ACTION, N_STATE
from lerobot_safety.envs.rice_pouring.demonstrator import DEMONSTRATOR_MODES
from lerobot_safety.policies.scripted import ScriptedOperatorConfig


@PreTrainedConfig.register_subclass("rice_demonstrator")
@dataclass
class RiceDemonstratorConfig(ScriptedOperatorConfig):
    """Scripted Rice Pouring operator (see :class:`lerobot_safety.envs.rice_pouring.demonstrator.RiceOperator`).

    Usable as a nominal policy in ``lerobot-eval --policy.type=rice_demonstrator --env.type=rice_pouring``:
    ``mode=pour`` (the method's nominal) tilts the bottle to ``max_tilt`` degrees (default 95, past the pour
    angle) at ``speed``, holds it ``hold_steps`` steps and returns upright; ``mode=operator`` is the
    human-like demonstrator. It has no weights; it reads only ``observation.state``.
    """

    modes, state_dim, action_dim = DEMONSTRATOR_MODES, N_STATE, N_ACTION

    mode: str = "pour"
    max_tilt: float | None = None
    speed: float | None = None
    hold_steps: int | None = None
