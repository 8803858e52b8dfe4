"""The scripted Wax Melting operator as a LeRobot ``PreTrainedPolicy`` (no weights)."""

from __future__ import annotations

from lerobot_safety.envs.wax_melting.demonstrator import WaxOperator
from lerobot_safety.policies.scripted import ScriptedOperatorPolicy

from .configuration_wax_demonstrator import WaxDemonstratorConfig


class WaxDemonstratorPolicy(ScriptedOperatorPolicy):
    config_class = WaxDemonstratorConfig
    name = "wax_demonstrator"

    def make_operator(self, seed: int) -> WaxOperator:
        cfg = self.config
        return WaxOperator(mode=cfg.mode, seed=seed, lift_step=cfg.lift_step, lift_height=cfg.lift_height)
