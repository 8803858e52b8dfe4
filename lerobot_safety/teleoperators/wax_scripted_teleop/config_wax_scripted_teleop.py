"""Config of the scripted Wax Melting operator as a LeRobot teleoperator type."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.teleoperators.config import TeleoperatorConfig

from lerobot_safety.envs.wax_melting.demonstrator import DEMONSTRATOR_MODES


@TeleoperatorConfig.register_subclass("wax_scripted_teleop")
@dataclass(kw_only=True)
class WaxScriptedTeleopConfig(TeleoperatorConfig):
    """Drives a ``wax_melting_sim`` robot (same process, ``robot_id``) with a
    :class:`~lerobot_safety.envs.wax_melting.demonstrator.WaxOperator` (``mode``: operator, hold, lift), a
    fresh one per robot episode, seeded ``seed + episode``."""

    robot_id: str = "wax_sim"
    mode: str = "operator"
    lift_step: int | None = None
    lift_height: float | None = None
    seed: int = 0

    def __post_init__(self):
        if self.mode not in DEMONSTRATOR_MODES:
            raise ValueError(f"mode must be one of {DEMONSTRATOR_MODES}, got {self.mode!r}")
