"""Scripted Rice Pouring operators, acting on the robot's own state only (never on the fill).

:class:`RiceOperator` produces normalised FR3 end-effector actions (``lerobot_safety.envs.fr3.controller``),
tilting the bottle about the world ``x`` axis (``rx > 0``: its top toward the plate) with the gripper on the
bottle (:func:`~lerobot_safety.envs.rice_pouring.env.gripper_command`). The tilt is read from ``agent_pos``'s
TCP quaternion. Modes:

* ``"pour"``: the nominal: after ``start_step``, tilt at ``speed`` to ``max_tilt`` degrees (default 95, past
  the pour angle), hold for ``hold_steps``, then return upright if ``return_upright``;
* ``"operator"``: a human-like demonstrator. Per episode it draws the maximum tilt (with probability
  ``past_prob`` past the pour angle, ``U[pour + 8, 115]`` degrees, else below it, ``U[8, pour - 8]``), a slow
  (``U[0.3, 0.5]``) or fast (``U[0.6, 1.0]``) pour speed with noise on it, a start delay (``U[0, 15]`` steps),
  random pauses while tilting, a hold at the top (``U[3, 30]`` steps), a return upright at its own speed (or,
  with probability 0.15, no return within the episode), and Ornstein-Uhlenbeck jitter on the translation and
  the other two rotations. The fill is the env's draw (half the data episodes are empty): the operator
  behaves the same either way, since it cannot know.
"""

from __future__ import annotations

import numpy as np

from lerobot_safety.envs.fr3.controller import EEControlConfig
from lerobot_safety.envs.rice_pouring.env import STATE_NAMES, gripper_command
from lerobot_safety.envs.rice_pouring.grains import DEFAULT_RICE, BottleModel

DEMONSTRATOR_MODES = ("operator", "pour")
QUAT = STATE_NAMES.index("tcp_qw")
POUR_ANGLE = float(np.degrees(BottleModel(DEFAULT_RICE).pour_angle))  # a full bottle spills past this tilt
_STEP_DEG = float(np.degrees(EEControlConfig().max_rotation))  # degrees per step at |rx| = 1


def signed_tilt(agent_pos: np.ndarray) -> float:
    """Tilt (degrees) of the bottle about world ``x`` from the TCP quaternion: positive toward world ``-y``.

    The bottle axis (toward its mouth) is the hand's ``-x`` axis."""
    w, x, y, z = (float(v) for v in agent_pos[QUAT:QUAT + 4])
    # first column of the rotation matrix (hand x in world), negated
    axis = -np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])
    return float(np.degrees(np.arctan2(-axis[1], axis[2])))


class RiceOperator:
    """One episode's scripted operator: ``(agent_pos [15]) -> action [7]`` (see the module docstring)."""

    def __init__(
        self,
        mode: str = "operator",
        seed: int = 0,
        max_tilt: float | None = None,
        speed: float | None = None,
        hold_steps: int | None = None,
        start_step: int | None = None,
        return_upright: bool = True,
        past_prob: float = 0.6,
    ):
        if mode not in DEMONSTRATOR_MODES:
            raise ValueError(f"mode must be one of {DEMONSTRATOR_MODES}, got {mode!r}")
        if not 0.0 <= past_prob <= 1.0:
            raise ValueError(f"past_prob must be a probability, got {past_prob}")
        self.mode = mode
        self.rng = rng = np.random.default_rng(seed)
        self.grip = gripper_command()
        if mode == "operator":
            past = rng.uniform() < past_prob
            drawn_tilt = rng.uniform(POUR_ANGLE + 8, 115.0) if past else rng.uniform(8.0, POUR_ANGLE - 8)
            drawn_speed = rng.uniform(0.3, 0.5) if rng.uniform() < 0.5 else rng.uniform(0.6, 1.0)
            self.max_tilt = float(drawn_tilt if max_tilt is None else max_tilt)
            self.speed = float(drawn_speed if speed is None else speed)
            self.hold_steps = int(rng.integers(3, 31) if hold_steps is None else hold_steps)
            self.start_step = int(rng.integers(0, 16) if start_step is None else start_step)
            self.return_upright = bool(return_upright and rng.uniform() >= 0.15)
            self.return_speed = float(rng.uniform(0.3, 1.0))
            self.pause_prob = float(rng.uniform(0.0, 0.06))
        else:
            self.max_tilt = 95.0 if max_tilt is None else float(max_tilt)
            self.speed = 0.6 if speed is None else float(speed)
            self.hold_steps = 15 if hold_steps is None else int(hold_steps)
            self.start_step = 0 if start_step is None else int(start_step)
            self.return_upright = bool(return_upright)
            self.return_speed = self.speed
            self.pause_prob = 0.0
        if not 0.0 < self.speed <= 1.0:
            raise ValueError(f"speed must be in (0, 1], got {self.speed}")
        self.t = 0
        self.phase = "wait"
        self.held = 0
        self.pause_left = 0
        self.noise = np.zeros(5)

    def _toward(self, error_deg: float, speed: float) -> float:
        """Normalised ``rx`` that closes ``error_deg`` without overshooting one step."""
        return float(np.clip(error_deg / _STEP_DEG, -speed, speed))

    def __call__(self, agent_pos: np.ndarray) -> np.ndarray:
        agent_pos = np.asarray(agent_pos, dtype=np.float64).reshape(-1)
        if agent_pos.shape != (len(STATE_NAMES),):
            raise ValueError(f"expected agent_pos of {len(STATE_NAMES)} values, got shape {agent_pos.shape}")
        tilt = signed_tilt(agent_pos)
        action = np.zeros(7)
        action[6] = self.grip
        self.t += 1
        if self.phase == "wait" and self.t > self.start_step:
            self.phase = "tilt"
        if self.phase == "tilt":
            if self.pause_left > 0:
                self.pause_left -= 1
            elif self.rng.uniform() < self.pause_prob:
                self.pause_left = int(self.rng.integers(2, 9))
            else:
                speed = self.speed
                if self.mode == "operator":
                    speed *= float(np.clip(1.0 + 0.2 * self.rng.normal(), 0.5, 1.3))
                action[3] = self._toward(self.max_tilt - tilt, min(speed, 1.0))
            if abs(self.max_tilt - tilt) < 1.0:
                self.phase = "hold"
        elif self.phase == "hold":
            self.held += 1
            if self.held >= self.hold_steps and self.return_upright:
                self.phase = "return"
        elif self.phase == "return":
            action[3] = self._toward(-tilt, self.return_speed)
        if self.mode == "operator":
            self.noise += -0.1 * self.noise + np.sqrt(0.2) * self.rng.normal(size=5)
            action[:3] = 0.03 * self.noise[:3]
            action[4:6] = 0.01 * self.noise[3:]
        return np.clip(action, -1.0, 1.0)


def make_demonstrator(mode: str):
    """``EnvSpec.demonstrators`` factory: ``(seed, **options) -> (obs, info) -> action``."""

    def make(seed: int, **options):
        operator = RiceOperator(mode=mode, seed=seed, **options)
        return lambda obs, info: operator(obs["agent_pos"]).astype(np.float32)

    return make
