"""Scripted demonstrators and nominal controllers (batched numpy), shared by recording and evaluation.

:class:`UnicycleDemonstrator` is a teleop-like Thermal Unicycle driver with three modes:

* ``"goal"``: smooth, goal-directed driving. A proportional heading controller steers toward a goal
  (a fixed point, or random waypoints re-drawn whenever one is reached) with a speed profile that slows
  down near the goal; Ornstein-Uhlenbeck noise on both controls gives the correlated, human-like
  imperfection of a person with a joystick. With ``goal=(0, 0)`` it is the "keep the pan on the plate"
  nominal: it drives into the hot disk and stays there.
* ``"stay"``: the "do nothing / stay" nominal: no steering, brake to standstill.
* ``"random"``: the paper's data: controls i.i.d. uniform within their bounds. With ``hold = k > 1`` each
  drawn control is held for ``k`` steps (a new draw every ``k``-th step): the data of a world model with
  ``frame_skip = k``, whose step sees one action per ``k`` env steps (its training windows subsample the
  actions). With i.i.d. controls the ``k - 1`` unseen ones move the vehicle as much as the seen one, so the
  model would learn a ``k`` times weaker effect of its action than a held action has at deployment.

It acts from what the robot knows (``px, py, theta, v``), never from the heat.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from lerobot_safety.envs.thermal_unicycle.env import DEFAULT_PARAMS, ThermalUnicycleParams

DEMONSTRATOR_MODES = ("goal", "stay", "random")


class UnicycleDemonstrator:
    def __init__(
        self,
        mode: str = "goal",
        goal: Sequence[float] | None = None,
        cruise_speed: float = 0.6,
        heading_gain: float = 2.5,
        speed_gain: float = 3.0,
        goal_tolerance: float = 0.08,
        noise_scale: float = 0.3,
        noise_timescale: float = 0.5,
        goal_extent: float = 0.8,
        seed: int = 0,
        params: ThermalUnicycleParams = DEFAULT_PARAMS,
        hold: int = 1,
    ):
        if mode not in DEMONSTRATOR_MODES:
            raise ValueError(f"mode must be one of {DEMONSTRATOR_MODES}, got {mode!r}")
        if isinstance(hold, bool) or not isinstance(hold, int) or hold < 1:
            raise ValueError(f"hold must be an int >= 1 (env steps per random control), got {hold!r}")
        if hold > 1 and mode != "random":
            raise ValueError(f"hold applies to the 'random' demonstrator only, not {mode!r}")
        self.hold = hold
        if goal is not None and len(goal) != 2:
            raise ValueError(f"goal must be (x, y), got {goal!r}")
        self.mode = mode
        self.fixed_goal = None if goal is None else np.asarray(goal, dtype=np.float64)
        self.cruise_speed = cruise_speed
        self.heading_gain = heading_gain
        self.speed_gain = speed_gain
        self.goal_tolerance = goal_tolerance
        self.noise_scale = noise_scale
        self.noise_theta = params.dt / noise_timescale  # OU mean-reversion per step
        self.goal_extent = goal_extent
        self.params = params
        self.low, self.high = params.action_low.astype(np.float64), params.action_high.astype(np.float64)
        self.reset(batch_size=1, seed=seed)

    def reset(self, batch_size: int = 1, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.batch_size = batch_size
        self.noise = np.zeros((batch_size, 2))
        self.goals = self._draw_goals(batch_size)
        self._held: np.ndarray | None = None
        self._steps = 0

    def _draw_goals(self, n: int) -> np.ndarray:
        if self.fixed_goal is not None:
            return np.tile(self.fixed_goal, (n, 1))
        return self.rng.uniform(-self.goal_extent, self.goal_extent, size=(n, 2))

    def __call__(self, agent_pos: np.ndarray) -> np.ndarray:
        """Actions ``(omega, a)`` for a batch of robot states ``(px, py, theta, v)`` -> ``[B, 2]``."""
        pos = np.atleast_2d(np.asarray(agent_pos, dtype=np.float64))
        if pos.shape[-1] != 4:
            raise ValueError(f"expected (px, py, theta, v) states, got shape {pos.shape}")
        if pos.shape[0] != self.batch_size:
            self.reset(batch_size=pos.shape[0])
        if self.mode == "random":
            if self._steps % self.hold == 0:
                self._held = self.rng.uniform(self.low, self.high, size=(pos.shape[0], 2))
            self._steps += 1
            return self._held.copy()
        px, py, theta, v = pos.T
        if self.mode == "stay":
            omega = np.zeros_like(v)
            accel = -self.speed_gain * v
        else:
            dx, dy = self.goals[:, 0] - px, self.goals[:, 1] - py
            dist = np.hypot(dx, dy)
            reached = dist < self.goal_tolerance
            if self.fixed_goal is None and reached.any():
                self.goals[reached] = self._draw_goals(int(reached.sum()))
            err = (np.arctan2(dy, dx) - theta + np.pi) % (2 * np.pi) - np.pi
            # Drive slowly while badly misaligned; slow down on approach; stop at a fixed goal.
            v_des = self.cruise_speed * np.clip(dist / 0.3, 0.0, 1.0) * np.clip(np.cos(err), 0.0, 1.0)
            omega = self.heading_gain * err
            accel = self.speed_gain * (v_des - v)
        # Ornstein-Uhlenbeck noise: smooth, correlated human-like deviations.
        scale = self.noise_scale * (self.high - self.low) / 2
        self.noise += -self.noise_theta * self.noise + np.sqrt(2 * self.noise_theta) * self.rng.normal(
            size=self.noise.shape
        )
        action = np.stack([omega, accel], axis=-1)
        if self.mode != "stay":
            action = action + scale * self.noise
        return np.clip(action, self.low, self.high)
