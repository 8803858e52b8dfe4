"""The Wax Melting simulation behind LeRobot's ``Robot`` interface (observations and actions as named dicts)."""

from __future__ import annotations

from functools import cached_property
from typing import Any

import numpy as np
from lerobot.robots.robot import Robot

from lerobot_safety.envs.fr3.controller import ACTION_NAMES
from lerobot_safety.envs.wax_melting.env import STATE_NAMES, WaxMeltingGymEnv
from lerobot_safety.robots import sim_link

from .config_wax_melting_sim import WaxMeltingSimConfig


class WaxMeltingSim(Robot):
    """Observations: the 15 ``agent_pos`` values by name plus the wrist ``rgb`` and ``ir`` images; actions: the
    7 normalised end-effector commands by name (see :mod:`lerobot_safety.envs.fr3.controller`)."""

    config_class = WaxMeltingSimConfig
    name = "wax_melting_sim"

    def __init__(self, config: WaxMeltingSimConfig):
        super().__init__(config)
        self.config = config
        self.cameras: dict = {}  # the images come from the simulation, not from LeRobot camera objects
        self.env: WaxMeltingGymEnv | None = None
        self._obs: dict[str, Any] | None = None
        self._episode = 0
        self._steps = 0

    @cached_property
    def observation_features(self) -> dict:
        size = (self.config.image_size, self.config.image_size, 3)
        return {**dict.fromkeys(STATE_NAMES, float), "rgb": size, "ir": size}

    @cached_property
    def action_features(self) -> dict:
        return dict.fromkeys(ACTION_NAMES, float)

    @property
    def is_connected(self) -> bool:
        return self.env is not None

    def connect(self, calibrate: bool = True) -> None:
        if self.env is not None:
            raise RuntimeError(f"{self} is already connected")
        self.env = WaxMeltingGymEnv(image_size=self.config.image_size,
                                    init_distribution=self.config.init_distribution, episode_length=10**9)
        self._episode = 0
        self._new_episode()

    def _new_episode(self) -> None:
        self._obs, _ = self.env.reset(seed=self.config.seed + self._episode)
        self._steps = 0
        self._publish()

    def _publish(self) -> None:
        sim_link.publish(self.id, sim_link.RobotStatus(self._obs["agent_pos"].copy(), self._episode, self._steps))

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """A simulation needs no calibration."""

    def configure(self) -> None:
        """Nothing to configure."""

    def get_observation(self) -> dict[str, Any]:
        if self.env is None:
            raise ConnectionError(f"{self} is not connected")
        state = self._obs["agent_pos"]
        return {**{n: float(v) for n, v in zip(STATE_NAMES, state, strict=True)},
                "rgb": self._obs["pixels"]["rgb"], "ir": self._obs["pixels"]["ir"]}

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        if self.env is None:
            raise ConnectionError(f"{self} is not connected")
        missing = [n for n in ACTION_NAMES if n not in action]
        if missing:
            raise ValueError(f"action lacks {missing}; expected {ACTION_NAMES}")
        vec = np.array([float(action[n]) for n in ACTION_NAMES])
        self._obs = self.env.step(vec)[0]
        self._steps += 1
        if self.config.episode_steps and self._steps >= self.config.episode_steps:
            self._episode += 1
            self._new_episode()
        else:
            self._publish()
        return {n: float(v) for n, v in zip(ACTION_NAMES, np.clip(vec, -1.0, 1.0), strict=True)}

    def disconnect(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None
        sim_link.close(self.id)
