"""The scripted Wax Melting operator behind LeRobot's ``Teleoperator`` interface."""

from __future__ import annotations

from functools import cached_property
from typing import Any

from lerobot.teleoperators.teleoperator import Teleoperator

from lerobot_safety.envs.fr3.controller import ACTION_NAMES
from lerobot_safety.envs.wax_melting.demonstrator import WaxOperator
from lerobot_safety.robots import sim_link

from .config_wax_scripted_teleop import WaxScriptedTeleopConfig


class WaxScriptedTeleop(Teleoperator):
    """Reads the simulated robot's own state through :mod:`lerobot_safety.robots.sim_link` and answers with the
    scripted operator's action (named like the robot's ``action_features``)."""

    config_class = WaxScriptedTeleopConfig
    name = "wax_scripted_teleop"

    def __init__(self, config: WaxScriptedTeleopConfig):
        super().__init__(config)
        self.config = config
        self._connected = False
        self._episode: int | None = None
        self._operator: WaxOperator | None = None

    @cached_property
    def action_features(self) -> dict:
        return dict.fromkeys(ACTION_NAMES, float)

    @cached_property
    def feedback_features(self) -> dict:
        return {}

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self, calibrate: bool = True) -> None:
        self._connected = True  # the robot may connect after the teleoperator: the link is read per action

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """Nothing to calibrate."""

    def configure(self) -> None:
        """Nothing to configure."""

    def get_action(self) -> dict[str, Any]:
        if not self._connected:
            raise ConnectionError(f"{self} is not connected")
        status = sim_link.latest(self.config.robot_id)
        if status.episode != self._episode:
            cfg = self.config
            self._operator = WaxOperator(mode=cfg.mode, seed=cfg.seed + status.episode, lift_step=cfg.lift_step,
                                         lift_height=cfg.lift_height)
            self._episode = status.episode
        action = self._operator(status.agent_pos)
        return {n: float(v) for n, v in zip(ACTION_NAMES, action, strict=True)}

    def send_feedback(self, feedback: dict[str, Any]) -> None:
        """A script needs no feedback."""

    def disconnect(self) -> None:
        self._connected = False
