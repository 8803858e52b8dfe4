"""The base of our scripted-operator policy types (no weights): one operator per env of a batch, per episode.

A subclass names its config class and type and builds one operator ``(state [S]) -> action [A]`` per env with
:meth:`ScriptedOperatorPolicy.make_operator`; this class owns the seed streams (config seed, episode, env
index), the batching over envs and LeRobot's policy API.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_safety.policies.untrained_config import UntrainedPolicyConfig

__all__ = ["ScriptedOperatorConfig", "ScriptedOperatorPolicy"]


@dataclass
class ScriptedOperatorConfig(UntrainedPolicyConfig):
    """Base config: a ``mode`` among the operator's ``modes``, a ``seed``; it reads only ``observation.state``
    (``state_dim`` values) and outputs ``action_dim`` actions."""

    modes: ClassVar[tuple[str, ...]]
    state_dim: ClassVar[int]
    action_dim: ClassVar[int]

    seed: int = 0

    def __post_init__(self):
        super().__post_init__()
        if self.mode not in self.modes:
            raise ValueError(f"mode must be one of {self.modes}, got {self.mode!r}")

    def validate_features(self) -> None:
        """It reads only ``observation.state``: every other input (images, privileged keys) is pruned."""
        state = (self.input_features or {}).get(OBS_STATE)
        if state is None or tuple(state.shape) != (self.state_dim,):
            raise ValueError(f"{self.type} needs {OBS_STATE} of {self.state_dim} values as input, "
                             f"got {self.input_features}")
        self.input_features = {OBS_STATE: state}
        if not self.output_features:
            self.output_features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(self.action_dim,))}


class ScriptedOperatorPolicy(PreTrainedPolicy):
    config_class = ScriptedOperatorConfig  # LeRobot requires both on every subclass; subclasses set their own
    name = "scripted_operator"

    def __init__(self, config, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        # A buffer (not a parameter) so that the policy has a device and a safetensors entry.
        self.register_buffer("action_scale", torch.ones(int(config.output_features[ACTION].shape[0])))
        self._episode = 0
        self._operators: list[Callable[[np.ndarray], np.ndarray]] = []

    def make_operator(self, seed: int) -> Callable[[np.ndarray], np.ndarray]:
        raise NotImplementedError

    def reset(self):
        """New episode(s): fresh operators, from a seed stream derived from the config seed."""
        self._episode += 1
        self._operators = []

    def _operator(self, i: int):
        seed = int(np.random.SeedSequence([self.config.seed, self._episode, i]).generate_state(1)[0])
        return self.make_operator(seed)

    def get_optim_params(self) -> dict:
        return self.parameters()

    def forward(self, batch):
        raise RuntimeError(f"{self.name} is scripted: there is nothing to train")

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
