"""The scripted Rice Pouring operator as a LeRobot ``PreTrainedPolicy`` (no weights)."""

from __future__ import annotations

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import OBS_STATE

from lerobot_safety.envs.rice_pouring.demonstrator import RiceOperator

from .configuration_rice_demonstrator import RiceDemonstratorConfig


class RiceDemonstratorPolicy(PreTrainedPolicy):
    config_class = RiceDemonstratorConfig
    name = "rice_demonstrator"

    def __init__(self, config: RiceDemonstratorConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        # A buffer (not a parameter) so that the policy has a device and a safetensors entry.
        self.register_buffer("action_scale", torch.ones(7))
        self._episode = 0
        self._operators: list[RiceOperator] = []

    def reset(self):
        """New episode(s): fresh operators, from a seed stream derived from the config seed."""
        self._episode += 1
        self._operators = []

    def _operator(self, i: int) -> RiceOperator:
        cfg = self.config
        seed = int(np.random.SeedSequence([cfg.seed, self._episode, i]).generate_state(1)[0])
        return RiceOperator(mode=cfg.mode, seed=seed, max_tilt=cfg.max_tilt, speed=cfg.speed,
                            hold_steps=cfg.hold_steps)

    def get_optim_params(self) -> dict:
        return self.parameters()

    def forward(self, batch):
        raise RuntimeError("rice_demonstrator is scripted: there is nothing to train")

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, torch.Tensor], **kwargs) -> torch.Tensor:
        return self.select_action(batch).unsqueeze(1)

    @torch.no_grad()
    def select_action(self, batch: dict[str, torch.Tensor], **kwargs) -> torch.Tensor:
        state = batch[OBS_STATE]
        states = state.detach().cpu().double().numpy().reshape(-1, state.shape[-1])
        if len(self._operators) != len(states):
            self._operators = [self._operator(i) for i in range(len(states))]
        action = np.stack([op(s) for op, s in zip(self._operators, states, strict=True)])
        return torch.as_tensor(action, dtype=torch.float32, device=state.device) * self.action_scale
