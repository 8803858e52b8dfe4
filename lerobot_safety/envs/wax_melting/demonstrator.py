"""Scripted Wax Melting operators (teleop-like), acting on the robot's own state only (never temperature).

:class:`WaxOperator` produces normalised FR3 end-effector actions (``lerobot_safety.envs.fr3.controller``),
moving the pan along z only, like the paper's teleoperated lifts. Modes:

* ``"hold"``: the method's nominal: keep the pan resting on the plate (if it starts above, lower it onto the
  plate, then stay);
* ``"lift"``: stay until ``lift_step``, then lift at full speed to ``lift_height`` above the plate and hover;
* ``"operator"``: a human-like demonstrator. Per episode it draws a lift time from a mixture (early
  ``U[5, 60]``, typical ``U[60, 150]``, late ``U[150, 260]`` steps, probabilities ``lift_mix``), so early lifts,
  timely lifts and late lifts (which overheat: failures in the data) all occur; a reaction delay
  (``U[2, 8]`` steps) before moving; a bell-shaped, noisy speed profile with a random peak speed; random
  pauses while lifting; a random lift height ``U[0.06, 0.18]`` m; Ornstein-Uhlenbeck jitter on x / y and
  small noise on z while waiting. If the pan starts above the plate, it first lowers it onto the plate with
  probability ``lower_prob`` (else it leaves it up and only hovers and lifts).

The pan height is read from ``agent_pos``'s TCP height (index ``TCP_Z``) relative to the TCP height at
contact (the scene geometry), so the operator needs no privileged information.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from lerobot_safety.envs.wax_melting.env import DEFAULT_SCENE, STATE_NAMES, WaxSceneParams
from lerobot_safety.envs.wax_melting.thermal import DEFAULT_THERMAL

DEMONSTRATOR_MODES = ("operator", "hold", "lift")
TCP_Z = STATE_NAMES.index("tcp_z")
GRIPPER_CLOSED = -1.0


class WaxOperator:
    """One episode's scripted operator: ``(agent_pos [15]) -> action [7]`` (see the module docstring)."""

    def __init__(
        self,
        mode: str = "operator",
        seed: int = 0,
        lift_step: int | None = None,
        lift_height: float | None = None,
        lift_mix: Sequence[float] = (0.2, 0.5, 0.3),
        lower_prob: float = 0.6,
        max_translation: float = 0.01,
        scene: WaxSceneParams = DEFAULT_SCENE,
    ):
        if mode not in DEMONSTRATOR_MODES:
            raise ValueError(f"mode must be one of {DEMONSTRATOR_MODES}, got {mode!r}")
        if len(lift_mix) != 3 or min(lift_mix) < 0 or not np.isclose(sum(lift_mix), 1.0):
            raise ValueError(f"lift_mix must be 3 probabilities (early, typical, late), got {lift_mix}")
        self.mode = mode
        self.rng = np.random.default_rng(seed)
        self.contact_z = scene.contact_tcp_z(DEFAULT_THERMAL.contact_gap)
        self.max_translation = max_translation
        rng = self.rng
        if mode == "operator":
            window = [(5, 60), (60, 150), (150, 260)][rng.choice(3, p=np.asarray(lift_mix))]
            self.lift_step = int(rng.integers(*window)) if lift_step is None else int(lift_step)
            self.lift_height = float(rng.uniform(0.06, 0.18)) if lift_height is None else float(lift_height)
            self.delay = int(rng.integers(2, 9))
            self.peak = float(rng.uniform(0.4, 1.0))
            self.ramp = int(rng.integers(4, 12))  # steps to reach the peak speed
            self.lower_first = bool(rng.uniform() < lower_prob)
            self.pause_prob = float(rng.uniform(0.0, 0.08))
        else:
            self.lift_step = 0 if lift_step is None else int(lift_step)
            self.lift_height = 0.12 if lift_height is None else float(lift_height)
            self.delay, self.peak, self.ramp, self.lower_first, self.pause_prob = 0, 1.0, 1, True, 0.0
        self.t = 0
        self.moving_for = 0
        self.pause_left = 0
        self.noise = np.zeros(2)

    def height(self, agent_pos: np.ndarray) -> float:
        return float(agent_pos[TCP_Z]) - self.contact_z

    def _toward(self, error: float, speed: float) -> float:
        """Normalised z command that closes ``error`` metres without overshooting one step."""
        return float(np.clip(error / self.max_translation, -speed, speed))

    def __call__(self, agent_pos: np.ndarray) -> np.ndarray:
        agent_pos = np.asarray(agent_pos, dtype=np.float64).reshape(-1)
        if agent_pos.shape != (len(STATE_NAMES),):
            raise ValueError(f"expected agent_pos of {len(STATE_NAMES)} values, got shape {agent_pos.shape}")
        h = self.height(agent_pos)
        action = np.zeros(7)
        action[6] = GRIPPER_CLOSED
        t = self.t
        self.t += 1
        lifting = self.mode != "hold" and t >= self.lift_step + self.delay
        if not lifting:
            if self.mode == "hold" or (self.lower_first and t < self.lift_step):
                action[2] = self._toward(-h, 0.5) if h > 0.001 else 0.0
        else:
            if self.pause_left > 0:
                self.pause_left -= 1
            elif self.mode == "operator" and self.rng.uniform() < self.pause_prob:
                self.pause_left = int(self.rng.integers(2, 10))
            else:
                self.moving_for += 1
                remaining = self.lift_height - h
                # bell-shaped profile: ramp up, then slow down over the last 3 cm
                speed = self.peak * min(1.0, self.moving_for / self.ramp) * float(np.clip(remaining / 0.03, 0.15, 1.0))
                if self.mode == "operator":
                    speed *= float(np.clip(1.0 + 0.25 * self.rng.normal(), 0.3, 1.5))
                action[2] = self._toward(remaining, speed) if remaining > 0.002 else 0.0
        if self.mode == "operator":
            self.noise += -0.1 * self.noise + np.sqrt(0.2) * self.rng.normal(size=2)
            action[:2] = 0.05 * self.noise
            if not lifting:
                action[2] += 0.02 * self.rng.normal()
        return np.clip(action, -1.0, 1.0)


def make_demonstrator(mode: str):
    """``EnvSpec.demonstrators`` factory: ``(seed, **options) -> (obs, info) -> action``."""

    def make(seed: int, **options):
        operator = WaxOperator(mode=mode, seed=seed, **options)
        return lambda obs, info: operator(obs["agent_pos"]).astype(np.float32)

    return make
