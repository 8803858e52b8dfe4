"""The scripted Thermal Unicycle demonstrator as a LeRobot ``PreTrainedPolicy`` (no weights)."""

from __future__ import annotations

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import OBS_STATE

from lerobot_safety.envs.thermal_unicycle.demonstrator import UnicycleDemonstrator

from .configuration_unicycle_demonstrator import UnicycleDemonstratorConfig


class UnicycleDemonstratorPolicy(PreTrainedPolicy):
    config_class = UnicycleDemonstratorConfig
    name = "unicycle_demonstrator"

    def __init__(self, config: UnicycleDemonstratorConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        # A buffer (not a parameter) so that the policy has a device and a safetensors entry.
        self.register_buffer("action_scale", torch.ones(2))
        self._episode = 0
        self.controller = UnicycleDemonstrator(
            mode=config.mode, goal=config.goal, cruise_speed=config.cruise_speed,
            noise_scale=config.noise_scale, seed=config.seed,
        )

    def reset(self):
        """New episode: fresh goals and noise, from a seed stream derived from the config seed."""
        self._episode += 1
        self.controller.reset(batch_size=self.controller.batch_size, seed=self.config.seed + self._episode)

    def get_optim_params(self) -> dict:
        return self.parameters()

    def forward(self, batch):
        raise RuntimeError("unicycle_demonstrator is scripted: there is nothing to train")

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, torch.Tensor], **kwargs) -> torch.Tensor:
        return self.select_action(batch).unsqueeze(1)

    @torch.no_grad()
    def select_action(self, batch: dict[str, torch.Tensor], **kwargs) -> torch.Tensor:
        state = batch[OBS_STATE]
        action = self.controller(state.detach().cpu().double().numpy())
        return torch.as_tensor(action, dtype=torch.float32, device=state.device) * self.action_scale
