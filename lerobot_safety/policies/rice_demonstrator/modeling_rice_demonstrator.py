"""The scripted Rice Pouring operator as a LeRobot ``PreTrainedPolicy`` (no weights)."""

from __future__ import annotations

from lerobot_safety.envs.rice_pouring.demonstrator import RiceOperator
from lerobot_safety.policies.scripted import ScriptedOperatorPolicy

from .configuration_rice_demonstrator import RiceDemonstratorConfig


class RiceDemonstratorPolicy(ScriptedOperatorPolicy):
    config_class = RiceDemonstratorConfig
    name = "rice_demonstrator"

    def make_operator(self, seed: int) -> RiceOperator:
        cfg = self.config
        return RiceOperator(mode=cfg.mode, seed=seed, max_tilt=cfg.max_tilt, speed=cfg.speed,
                            hold_steps=cfg.hold_steps)
