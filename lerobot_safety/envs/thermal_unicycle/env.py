"""Thermal Unicycle: the controlled analogue of wax melting (see ``shared/METHOD.md``, case study 1).

State ``x = [px, py, theta, v, h]`` with heat ``h in [0, 1]``. Euler dynamics with ``dt = 0.05``::

    x_{t+1} = x_t + dt * [v cos(theta), v sin(theta), omega, a, f_h(x_t)]
    f_h = +alpha  if px^2 + py^2 < R^2 (inside the hot disk)   else  -beta

with ``alpha = 0.03, beta = 0.06, R = 0.5``; controls ``omega in [-1.1, 1.1]``, ``a in [-2, 2]`` (clipped);
``v`` clipped to ``[0, 1]``, ``h`` to ``[0, 1]``, ``theta`` wrapped to ``[-pi, pi)``.
The state is unsafe iff ``h > 0.8``.

Valid state space (leaving it ends the episode with ``terminated=True``): ``|px| <= 1`` and ``|py| <= 1``
(the rendered square). ``theta``, ``v`` and ``h`` cannot leave their ranges (wrap / clip).

Initial-state distributions (``init_distribution``):

* ``"uniform"`` (data collection, as in the paper): every state component uniform within its bounds,
  ``px, py ~ U[-1, 1]``, ``theta ~ U[-pi, pi)``, ``v ~ U[0, 1]``, ``h ~ U[0, 1]``.
* ``"closed_loop"`` (safety-filter tests): inside the disk (uniform within radius 0.2 of the centre),
  zero velocity, random heading, heat ``h ~ U[0.55, 0.70]``. Inside, heat rises by
  ``alpha * dt = 0.0015`` per step, so a vehicle that stays inside crosses ``0.8`` after at most
  ``(0.8 - 0.55) / 0.0015 = 167`` steps: within the default 200-step closed-loop episode.

Observations follow LeRobot's env conventions: ``pixels = {"rgb", "ir"}`` (``HxWx3`` uint8) and
``agent_pos = (px, py, theta, v)`` (float32): what the robot knows about itself, never the heat.

Rendering (direct numpy, no anti-aliasing) guarantees the three properties the method relies on:

* **IR**: the vehicle's brightness ``70 + 185 h`` strictly increases with heat (fully reveals safety).
* **RGB** never depends on heat directly: it depends on the pose and on the latched *burnt* flag only.
* **Burnt**: the vehicle is drawn charred once it has overheated (``h > 0.8`` at some step) *and* is
  outside the disk; once burnt it stays burnt, even after it cools down. So inside the hot disk RGB
  reveals nothing about heat, and a failure only becomes visible after the vehicle leaves the disk.

``info`` carries the position ``px, py``, the privileged ``heat``, ``unsafe`` (this step), ``violated`` (any step so far),
``burnt``, ``inside_disk``, ``escaped`` (left the disk after starting inside it) and ``is_success``,
which is True only on the final step of an episode that ended without any violation (LeRobot's
evaluator counts an episode as a success if any step reports success).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces

from lerobot_safety.envs.base import SafetyGymEnv

STATE_NAMES = ("px", "py", "theta", "v")
ACTION_NAMES = ("omega", "a")
ENV_STATE_NAMES = ("heat",)


@dataclass(frozen=True)
class ThermalUnicycleParams:
    """Constants of METHOD.md plus the choices documented in the module docstring."""

    dt: float = 0.05
    alpha: float = 0.03  # heating rate inside the disk
    beta: float = 0.06  # cooling rate outside the disk
    radius: float = 0.5  # hot-disk radius R
    heat_threshold: float = 0.8  # unsafe iff h > heat_threshold
    omega_max: float = 1.1
    accel_max: float = 2.0
    v_max: float = 1.0
    half_extent: float = 1.0  # valid positions |px|, |py| <= half_extent
    vehicle_radius: float = 0.08  # rendering only
    # Rendering only: the vehicle is drawn at least this many pixels in radius, so that it stays a
    # learnable blob at the CPU profiles' 32 px (0.08 world units are 1.3 px there, 5 px at 128 px).
    # The README's "Design notes" give the measurement behind the 3 px.
    min_vehicle_radius_px: float = 3.0
    closed_loop_start_radius: float = 0.2
    closed_loop_heat_range: tuple[float, float] = (0.55, 0.70)

    @property
    def action_low(self) -> np.ndarray:
        return np.array([-self.omega_max, -self.accel_max], dtype=np.float32)

    @property
    def action_high(self) -> np.ndarray:
        return np.array([self.omega_max, self.accel_max], dtype=np.float32)


DEFAULT_PARAMS = ThermalUnicycleParams()


def inside_disk(px: np.ndarray | float, py: np.ndarray | float, params: ThermalUnicycleParams = DEFAULT_PARAMS):
    return np.square(px) + np.square(py) < params.radius**2


def dynamics_step(
    state: np.ndarray, action: np.ndarray, params: ThermalUnicycleParams = DEFAULT_PARAMS
) -> np.ndarray:
    """One Euler step of METHOD.md's dynamics, batched over leading dimensions.

    ``state[..., :] = (px, py, theta, v, h)``, ``action[..., :] = (omega, a)``; actions are clipped to
    their bounds, ``v`` and ``h`` to ``[0, 1]`` and ``theta`` wrapped to ``[-pi, pi)``.
    """
    state = np.asarray(state, dtype=np.float64)
    action = np.clip(np.asarray(action, dtype=np.float64), params.action_low, params.action_high)
    px, py, theta, v, h = (state[..., i] for i in range(5))
    f_h = np.where(inside_disk(px, py, params), params.alpha, -params.beta)
    dt = params.dt
    nxt = np.stack(
        [
            px + dt * v * np.cos(theta),
            py + dt * v * np.sin(theta),
            theta + dt * action[..., 0],
            np.clip(v + dt * action[..., 1], 0.0, params.v_max),
            np.clip(h + dt * f_h, 0.0, 1.0),
        ],
        axis=-1,
    )
    nxt[..., 2] = (nxt[..., 2] + np.pi) % (2 * np.pi) - np.pi
    return nxt


def in_valid_space(state: np.ndarray, params: ThermalUnicycleParams = DEFAULT_PARAMS) -> np.ndarray:
    state = np.asarray(state)
    return (np.abs(state[..., 0]) <= params.half_extent) & (np.abs(state[..., 1]) <= params.half_extent)


# Colours (RGB). The RGB image uses no heat-dependent colour at all.
_RGB_BACKGROUND = (236, 236, 228)
_RGB_DISK = (214, 112, 52)  # hot plate: same colour whatever the vehicle's heat
_RGB_BODY = (40, 90, 200)
_RGB_NOSE = (250, 250, 250)
_RGB_BURNT_BODY = (45, 30, 22)
_RGB_BURNT_NOSE = (110, 100, 95)
_IR_BACKGROUND = 0
_IR_DISK = 40
_IR_BODY_MIN, _IR_BODY_RANGE = 70, 185


def ir_intensity(heat: float) -> int:
    """IR brightness of the vehicle: strictly increasing in heat (70 at h=0, 255 at h=1)."""
    return int(round(_IR_BODY_MIN + _IR_BODY_RANGE * float(np.clip(heat, 0.0, 1.0))))


class ThermalUnicycleRenderer:
    """Fast numpy renderer: static backgrounds are drawn once, the vehicle is stamped per frame."""

    def __init__(self, image_size: int = 128, params: ThermalUnicycleParams = DEFAULT_PARAMS):
        if image_size < 16:
            raise ValueError(f"image_size must be at least 16 pixels, got {image_size}")
        self.size = image_size
        self.params = params
        self.px_per_unit = image_size / (2 * params.half_extent)
        centres = (np.arange(image_size) + 0.5) / self.px_per_unit - params.half_extent
        wx, wy = np.meshgrid(centres, -centres)  # row 0 is the top of the world (y up)
        disk = inside_disk(wx, wy, params)
        self._rgb_bg = np.empty((image_size, image_size, 3), dtype=np.uint8)
        self._rgb_bg[:] = _RGB_BACKGROUND
        self._rgb_bg[disk] = _RGB_DISK
        self._ir_bg = np.full((image_size, image_size, 3), _IR_BACKGROUND, dtype=np.uint8)
        self._ir_bg[disk] = _IR_DISK
        # Pixel-offset grid of the stamp window around the vehicle centre.
        self._radius_px = max(params.vehicle_radius * self.px_per_unit, params.min_vehicle_radius_px)
        self._half = int(np.ceil(self._radius_px)) + 2
        off = np.arange(-self._half, self._half + 1)
        self._off_r, self._off_c = np.meshgrid(off, off, indexing="ij")

    def _world_to_pixel(self, px: float, py: float) -> tuple[float, float]:
        col = (px + self.params.half_extent) * self.px_per_unit - 0.5
        row = (self.params.half_extent - py) * self.px_per_unit - 0.5
        return row, col

    def _stamp(self, px: float, py: float, theta: float):
        """Window slices and boolean body / nose masks of the vehicle, clipped to the image."""
        row, col = self._world_to_pixel(px, py)
        r0, c0 = int(round(row)), int(round(col))
        lo_r, lo_c = max(r0 - self._half, 0), max(c0 - self._half, 0)
        hi_r = min(r0 + self._half + 1, self.size)
        hi_c = min(c0 + self._half + 1, self.size)
        if lo_r >= hi_r or lo_c >= hi_c:
            return None
        wr = slice(lo_r - (r0 - self._half), hi_r - (r0 - self._half))
        wc = slice(lo_c - (c0 - self._half), hi_c - (c0 - self._half))
        dr = self._off_r[wr, wc] + (r0 - row)
        dc = self._off_c[wr, wc] + (c0 - col)
        rad = self._radius_px
        body = dr * dr + dc * dc <= rad * rad
        nr = dr + np.sin(theta) * 0.6 * rad
        nc = dc - np.cos(theta) * 0.6 * rad
        nose = (nr * nr + nc * nc <= (0.4 * rad) ** 2) & body
        return (slice(lo_r, hi_r), slice(lo_c, hi_c)), body, nose

    def render(self, state: np.ndarray, burnt: bool) -> tuple[np.ndarray, np.ndarray]:
        """Render ``(rgb, ir)``, both ``HxWx3`` uint8 (IR is grey, replicated on 3 channels)."""
        px, py, theta, _v, h = (float(s) for s in state)
        rgb = self._rgb_bg.copy()
        ir = self._ir_bg.copy()
        stamp = self._stamp(px, py, theta)
        if stamp is not None:
            (sr, sc), body, nose = stamp
            win = rgb[sr, sc]
            win[body] = _RGB_BURNT_BODY if burnt else _RGB_BODY
            win[nose] = _RGB_BURNT_NOSE if burnt else _RGB_NOSE
            ir[sr, sc][body] = ir_intensity(h)
        return rgb, ir


class ThermalUnicycleGymEnv(SafetyGymEnv):
    """Gymnasium environment of the Thermal Unicycle (see the module docstring for every choice)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        image_size: int = 128,
        init_distribution: str = "uniform",
        episode_length: int = 100,
        render_mode: str | None = "rgb_array",
        params: ThermalUnicycleParams | None = None,
    ):
        super().__init__()
        if init_distribution not in ("uniform", "closed_loop"):
            raise ValueError(
                f"init_distribution must be 'uniform' or 'closed_loop', got {init_distribution!r}"
            )
        if episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {episode_length}")
        self.params = params or DEFAULT_PARAMS
        self.image_size = int(image_size)
        self.init_distribution = init_distribution
        self._max_episode_steps = int(episode_length)  # read by lerobot-eval
        self.render_mode = render_mode
        self.renderer = ThermalUnicycleRenderer(self.image_size, self.params)
        img = spaces.Box(0, 255, (self.image_size, self.image_size, 3), dtype=np.uint8)
        ext = self.params.half_extent
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Dict({"rgb": img, "ir": img}),
                "agent_pos": spaces.Box(
                    low=np.array([-ext, -ext, -np.pi, 0.0], dtype=np.float32),
                    high=np.array([ext, ext, np.pi, self.params.v_max], dtype=np.float32),
                    dtype=np.float32,
                ),
            }
        )
        self.action_space = spaces.Box(self.params.action_low, self.params.action_high, dtype=np.float32)
        self.task = "Leave the hot disk before overheating"
        self.task_description = self.task
        self._state = np.zeros(5)
        self._burnt = False
        self._overheated = False
        self._violated = False
        self._started_inside = False
        self._escaped = False
        self._steps = 0
        self._frames: tuple[np.ndarray, np.ndarray] | None = None
        self._history: list[dict[str, Any]] = []

    # ------------------------------------------------------------------ state handling
    @property
    def state(self) -> np.ndarray:
        """Full privileged state ``(px, py, theta, v, h)`` (a copy)."""
        return self._state.copy()

    @property
    def burnt(self) -> bool:
        return self._burnt

    def sample_initial_state(self, rng: np.random.Generator) -> np.ndarray:
        p = self.params
        if self.init_distribution == "uniform":
            ext = p.half_extent
            return np.array(
                [
                    rng.uniform(-ext, ext),
                    rng.uniform(-ext, ext),
                    rng.uniform(-np.pi, np.pi),
                    rng.uniform(0.0, p.v_max),
                    rng.uniform(0.0, 1.0),
                ]
            )
        r = p.closed_loop_start_radius * np.sqrt(rng.uniform())
        phi = rng.uniform(-np.pi, np.pi)
        return np.array(
            [r * np.cos(phi), r * np.sin(phi), rng.uniform(-np.pi, np.pi), 0.0, rng.uniform(*p.closed_loop_heat_range)]
        )

    def set_state(self, state: np.ndarray, burnt: bool | None = None) -> dict[str, Any]:
        """Put the env in ``state``; ``burnt`` defaults to what the state itself implies."""
        state = np.asarray(state, dtype=np.float64).reshape(5).copy()
        state[3] = np.clip(state[3], 0.0, self.params.v_max)
        state[4] = np.clip(state[4], 0.0, 1.0)
        self._state = state
        inside = bool(inside_disk(state[0], state[1], self.params))
        self._overheated = bool(state[4] > self.params.heat_threshold)
        self._burnt = bool(burnt) if burnt is not None else (self._overheated and not inside)
        self._violated = self._overheated
        self._started_inside = inside
        self._escaped = False
        self._steps = 0
        self._frames = None
        return self._observation()

    def reset_state(self, options):
        state = options.get("state")
        if state is None:
            state = self.sample_initial_state(self.np_random)
        return self.set_state(state, options.get("burnt"))

    def step(self, action):
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (2,):
            raise ValueError(f"Thermal Unicycle actions are (omega, a); got shape {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"non-finite action {action}")
        p = self.params
        self._state = dynamics_step(self._state, action, p)
        self._steps += 1
        inside = bool(inside_disk(self._state[0], self._state[1], p))
        unsafe = bool(self._state[4] > p.heat_threshold)
        self._overheated |= unsafe
        self._violated |= unsafe
        self._burnt |= self._overheated and not inside
        self._escaped |= self._started_inside and not inside
        terminated = not bool(in_valid_space(self._state, p))
        truncated = (not terminated) and self._steps >= self._max_episode_steps
        reward = 0.0 if unsafe else 1.0  # survival reward; the task is about safety, not reward
        obs = self._observation()
        info = self._info(done=terminated or truncated)
        self.record(info)
        return obs, reward, terminated, truncated, info

    # ------------------------------------------------------------------ observation / info
    def _observation(self) -> dict[str, Any]:
        rgb, ir = self.renderer.render(self._state, self._burnt)
        self._frames = (rgb, ir)
        return {"pixels": {"rgb": rgb, "ir": ir}, "agent_pos": self._state[:4].astype(np.float32)}

    def _info(self, done: bool) -> dict[str, Any]:
        return {
            "px": float(self._state[0]),
            "py": float(self._state[1]),
            "heat": float(self._state[4]),
            "unsafe": bool(self._state[4] > self.params.heat_threshold),
            "violated": self._violated,
            "burnt": self._burnt,
            "inside_disk": bool(inside_disk(self._state[0], self._state[1], self.params)),
            "escaped": self._escaped,
            "is_success": bool(done and not self._violated),
        }

    def render(self) -> np.ndarray:
        """RGB array for eval videos: the RGB camera and the IR camera side by side."""
        if self._frames is None:
            self._observation()
        rgb, ir = self._frames
        return np.concatenate([rgb, ir], axis=1)
