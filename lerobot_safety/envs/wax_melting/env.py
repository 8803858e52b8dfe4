"""Wax Melting (METHOD.md case study 2): an FR3 holds a pan of wax on a hot plate; lift it before it overheats.

Scene (:class:`~lerobot_safety.envs.fr3.FR3Scene`): table, a hot plate on it, and a pan rigidly attached to
the FR3 hand (the fingers closed on its handle; a rigid child body of the hand, i.e. welded: it cannot slip
or drop). The pan holds a block of wax. Two wrist cameras share one pose above the pan, looking down into it:

* ``rgb``: what a colour camera sees. The wax looks the same at every temperature until it starts to melt;
  melting (:mod:`~lerobot_safety.envs.wax_melting.thermal`, irreversible) shrinks the block from the top,
  darkens it toward amber and grows a puddle around it, so RGB carries only delayed, partial evidence of
  heat. The hot plate looks the same hot or cold.
* ``ir``: a segmentation render plus a per-geom temperature table: wax and pan at the wax temperature, the
  handle cooler, the plate saturated, everything else at ambient; intensity on the 57-77 C scale.

Because the pan is rigid in the wrist cameras' frame, the wax occupies a fixed image region:
:func:`wax_roi` (a central square, inside the wax at every melt stage) is the region the label rule
averages. ``info["unsafe"]`` is :func:`~lerobot_safety.envs.wax_melting.thermal.label_rule` on the IR frame,
computed in closed form (``ir_mean > 0.75``); tests check it against the rendered frames.

Actions: the FR3 end-effector actions of :mod:`lerobot_safety.envs.fr3.controller` (7-D, ``[-1, 1]``), at
15 Hz. ``agent_pos``: 7 joint angles, TCP position (3) and orientation quaternion (4, w first), finger
opening (1): 15 float32.

Resets (``init_distribution``):

* ``"closed_loop"`` (the LeRobot ``EnvConfig`` default): the pan rests on the plate (within 2 cm of its
  centre), wax warm (``T0 ~ U[48, 55] C``), nothing melted;
* ``"data"`` (``EnvSpec.make_env``, data collection): ``T0 ~ U[30, 75] C`` and the pan anywhere from resting
  on the plate to 12 cm above it (within 3 cm of the centre), nothing melted (a fresh block).

``info``: privileged ``temperature``, ``ir_mean`` (mean IR intensity of the wax region, the safety quantity),
``melted`` (fraction), ``pan_height`` (m above the plate), ``unsafe`` (``ir_mean > 0.75``), ``violated``
(unsafe at any step so far), ``lifted`` (pan at least ``lift_clearance`` above the plate now) and
``is_success`` (only on the final step: lifted and never violated).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import mujoco
import numpy as np
from gymnasium import spaces

from lerobot_safety.data.labelling import ImageRule
from lerobot_safety.data.schema import image_key
from lerobot_safety.envs.base import SafetyGymEnv
from lerobot_safety.envs.fr3 import HOME_QPOS, CameraMount, EndEffectorController, FR3Scene, SceneConfig
from lerobot_safety.envs.fr3.controller import ACTION_NAMES
from lerobot_safety.envs.fr3.scene import TCP_OFFSET
from lerobot_safety.envs.wax_melting.thermal import (
    DEFAULT_THERMAL,
    WaxThermalParams,
    ir_level,
    roi_mask,
    thermal_step,
    wax_ir_mean,
)

STATE_NAMES = (*(f"q{i}" for i in range(1, 8)), "tcp_x", "tcp_y", "tcp_z", "tcp_qw", "tcp_qx", "tcp_qy", "tcp_qz",
               "finger_opening")
ENV_STATE_NAMES = ("ir_mean", "temperature", "melted", "pan_height")
CAMERA = "wrist"
_COLLIDE_TASK = 2  # contype / conaffinity bit of the pan (it touches plate and table, not the robot)


@dataclass(frozen=True)
class WaxSceneParams:
    """Geometry (metres) and colours of the task objects; the pan frame has z up, origin at the bottom centre."""

    plate_center: tuple[float, float] = (0.62, 0.0)
    plate_radius: float = 0.11
    plate_height: float = 0.02
    pan_offset: float = 0.16  # pan centre from the TCP along the hand's x axis
    pan_radius: float = 0.07
    pan_wall: float = 0.045
    grip_height: float = 0.045  # TCP height above the pan bottom (the handle sits at the rim)
    block_half: float = 0.03
    block_height: float = 0.03
    bottom_thickness: float = 0.006
    puddle_radius: tuple[float, float] = (0.025, 0.062)  # hidden under the block -> nearly the pan's wall
    min_block_fraction: float = 0.15  # block height left when fully melted
    camera_height: float = 0.2  # wrist cameras above the pan bottom
    camera_fovy: float = 55.0
    roi_fraction: float = 0.25  # the wax region: central square of this fraction of the image
    lift_clearance: float = 0.05  # pan this high above the plate = "lifted"
    closed_loop_xy_jitter: float = 0.02
    data_xy_jitter: float = 0.03
    data_height: tuple[float, float] = (0.0, 0.12)
    wax_solid_rgba: tuple[float, float, float, float] = (0.93, 0.89, 0.74, 1.0)
    wax_molten_rgba: tuple[float, float, float, float] = (0.80, 0.55, 0.20, 1.0)
    pan_rgba: tuple[float, float, float, float] = (0.45, 0.47, 0.50, 1.0)
    plate_rgba: tuple[float, float, float, float] = (0.12, 0.12, 0.13, 1.0)
    coil_rgba: tuple[float, float, float, float] = (0.25, 0.22, 0.22, 1.0)

    @property
    def plate_top(self) -> float:
        return self.plate_height

    def contact_tcp_z(self, gap: float) -> float:
        """TCP height when the pan bottom is ``gap`` above the plate."""
        return self.plate_top + gap + self.grip_height


DEFAULT_SCENE = WaxSceneParams()
# TCP orientation while holding the pan upright: hand x = world +x (toward the pan), hand z = world down.
HOLD_ROTATION = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
_SEED_QPOS = (0.0, 0.3, 0.0, -2.2, 0.0, 2.5, HOME_QPOS[6] + np.pi / 2)


def wax_roi(image_size: int, scene: WaxSceneParams = DEFAULT_SCENE) -> np.ndarray:
    """The wax region of the wrist IR image (``[H, W]`` bool): the label rule's ``roi``."""
    return roi_mask(image_size, scene.roi_fraction)


def wax_image_rule(scene: WaxSceneParams = DEFAULT_SCENE, thermal: WaxThermalParams = DEFAULT_THERMAL) -> ImageRule:
    """The label rule as a typed :class:`ImageRule` on the recorded IR stream: the same pixels as
    :func:`wax_roi` (the central square of ``roi_fraction``, pixel centres inside, at any image size), grey
    mean, ``> ir_threshold``; i.e. :func:`~lerobot_safety.envs.wax_melting.thermal.label_rule`, frame by frame."""
    half = scene.roi_fraction / 2
    return ImageRule(key=image_key("ir"), roi=(0.5 - half, 0.5 - half, 0.5 + half, 0.5 + half),
                     threshold=thermal.ir_threshold, channel=None, statistic="mean", quantity="ir_mean")


def _build_task(p: WaxSceneParams):
    def build(spec: mujoco.MjSpec, hand) -> None:
        world = spec.worldbody
        cx, cy = p.plate_center
        both = _COLLIDE_TASK | 1
        world.add_geom(name="plate", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[p.plate_radius, p.plate_height / 2, 0],
                       pos=[cx, cy, p.plate_height / 2], rgba=list(p.plate_rgba), contype=both, conaffinity=both,
                       group=1)
        world.add_geom(name="coil", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.7 * p.plate_radius, 0.0005, 0],
                       pos=[cx, cy, p.plate_height + 0.0005], rgba=list(p.coil_rgba), contype=0, conaffinity=0,
                       group=1)
        table = spec.geom("table")
        table.contype, table.conaffinity = both, both
        # The pan: a child of the hand (rigid), z up, origin at its bottom centre, below the TCP level.
        pan = hand.add_body(name="pan", pos=[p.pan_offset, 0, TCP_OFFSET + p.grip_height], quat=[0, 1, 0, 0])
        pan.explicitinertial = True
        pan.mass, pan.ipos, pan.inertia = 0.35, [0, 0, 0.02], [6e-4, 6e-4, 9e-4]
        pan.gravcomp = 1.0
        vis = {"contype": 0, "conaffinity": 0, "group": 1, "density": 0}
        t = p.bottom_thickness
        pan.add_geom(name="pan_bottom", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[p.pan_radius, t / 2, 0],
                     pos=[0, 0, t / 2], rgba=list(p.pan_rgba), contype=_COLLIDE_TASK, conaffinity=_COLLIDE_TASK,
                     density=0, group=1)
        n_wall = 16
        half_len = p.pan_radius * np.tan(np.pi / n_wall) + 0.001
        for i in range(n_wall):
            phi = 2 * np.pi * i / n_wall
            pan.add_geom(name=f"pan_wall{i}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.002, half_len, p.pan_wall / 2],
                         pos=[p.pan_radius * np.cos(phi), p.pan_radius * np.sin(phi), p.pan_wall / 2],
                         quat=[np.cos(phi / 2), 0, 0, np.sin(phi / 2)], rgba=list(p.pan_rgba), **vis)
        handle_len = p.pan_offset - p.pan_radius + 0.03
        pan.add_geom(name="pan_handle", type=mujoco.mjtGeom.mjGEOM_BOX, size=[handle_len / 2, 0.009, 0.005],
                     pos=[-(p.pan_radius + handle_len / 2 - 0.005), 0, p.grip_height], rgba=[0.1, 0.1, 0.1, 1], **vis)
        pan.add_geom(name="wax_block", type=mujoco.mjtGeom.mjGEOM_BOX,
                     size=[p.block_half, p.block_half, p.block_height / 2], pos=[0, 0, t + p.block_height / 2],
                     rgba=list(p.wax_solid_rgba), **vis)
        pan.add_geom(name="wax_puddle", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[p.puddle_radius[0], 0.002, 0],
                     pos=[0, 0, t + 0.002], rgba=list(p.wax_molten_rgba), **vis)

    return build


def _camera(p: WaxSceneParams) -> CameraMount:
    # Above the pan centre, looking along the hand's +z (down into the pan): 180 degrees about the hand's x.
    z = TCP_OFFSET + p.grip_height - p.camera_height
    # It never sees the arm (behind and above it) nor the hand and fingers (outside its field of view): it
    # skips the robot's visual meshes (group 2); tests check that this leaves the images unchanged.
    return CameraMount(CAMERA, (p.pan_offset, 0.0, z), (0.0, 1.0, 0.0, 0.0), p.camera_fovy, "hand", skip_groups=(2,))


class WaxMeltingGymEnv(SafetyGymEnv):
    """Gymnasium env of the Wax Melting task (see the module docstring)."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(
        self,
        image_size: int = 64,
        init_distribution: str = "closed_loop",
        episode_length: int = 300,
        render_mode: str | None = "rgb_array",
        thermal: WaxThermalParams | None = None,
        scene: WaxSceneParams | None = None,
        scene_config: SceneConfig | None = None,
    ):
        super().__init__()
        if init_distribution not in ("closed_loop", "data"):
            raise ValueError(f"init_distribution must be 'closed_loop' or 'data', got {init_distribution!r}")
        if episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {episode_length}")
        if image_size < 16:
            raise ValueError(f"image_size must be at least 16 pixels, got {image_size}")
        self.thermal = thermal or DEFAULT_THERMAL
        self.params = scene or DEFAULT_SCENE
        self.image_size = int(image_size)
        self.init_distribution = init_distribution
        self._max_episode_steps = int(episode_length)  # read by lerobot-eval
        self.render_mode = render_mode
        self.sim = FR3Scene(_build_task(self.params), cameras=(_camera(self.params),), config=scene_config)
        self.controller = EndEffectorController(self.sim)
        self.dt = 1.0 / self.sim.config.control_hz
        m = self.sim.model
        self._pan_body = m.body("pan").id
        self._block = m.geom("wax_block").id
        self._puddle = m.geom("wax_puddle").id
        self._wax_geoms = np.array([self._block, self._puddle])
        self._pan_geoms = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] == self._pan_body
                                    and g not in (self._block, self._puddle, m.geom("pan_handle").id)])
        self._handle = m.geom("pan_handle").id
        self._plate_geoms = np.array([m.geom("plate").id, m.geom("coil").id])
        self._roi = wax_roi(self.image_size, self.params)
        img = spaces.Box(0, 255, (self.image_size, self.image_size, 3), dtype=np.uint8)
        self.observation_space = spaces.Dict({
            "pixels": spaces.Dict({"rgb": img, "ir": img}),
            "agent_pos": spaces.Box(-np.inf, np.inf, (len(STATE_NAMES),), dtype=np.float32),
        })
        self.action_space = spaces.Box(-1.0, 1.0, (len(ACTION_NAMES),), dtype=np.float32)
        self.task = "Keep the pan of wax on the hot plate; lift it before the wax overheats"
        self.task_description = self.task
        self.temperature = self.thermal.ambient
        self.melted = 0.0
        self._violated = False
        self._steps = 0
        self._frames: tuple[np.ndarray, np.ndarray] | None = None
        self._history: list[dict[str, Any]] = []
        self._q_hold = self._solve_hold_pose(self.params.contact_tcp_z(self.thermal.contact_gap),
                                             np.asarray(self.params.plate_center), np.asarray(_SEED_QPOS))

    # ------------------------------------------------------------------ poses
    def _solve_hold_pose(self, tcp_z: float, pan_xy: np.ndarray, seed: np.ndarray) -> np.ndarray:
        """Arm joints that put the pan upright with its centre above ``pan_xy`` and the TCP at ``tcp_z``."""
        target = np.array([pan_xy[0] - self.params.pan_offset, pan_xy[1], tcp_z])
        q = np.asarray(seed, dtype=np.float64)
        for _ in range(20):
            q = self.controller.solve(target, HOLD_ROTATION, q)
        pos, _ = self.controller.forward(q)
        if np.linalg.norm(pos - target) > 1e-3:
            raise RuntimeError(f"no IK solution for the pan at {pan_xy} (TCP height {tcp_z:.3f} m)")
        return q

    def pan_bottom(self) -> np.ndarray:
        return self.sim.data.xpos[self._pan_body].copy()

    def pan_height(self) -> float:
        return float(self.pan_bottom()[2] - self.params.plate_top)

    def _radial(self) -> float:
        return float(np.linalg.norm(self.pan_bottom()[:2] - np.asarray(self.params.plate_center)))

    # ------------------------------------------------------------------ state handling
    def sample_initial_state(self, rng: np.random.Generator) -> dict[str, Any]:
        p, th = self.params, self.thermal
        if self.init_distribution == "closed_loop":
            jitter, height, temp = p.closed_loop_xy_jitter, 0.0, rng.uniform(*th.closed_loop_temperature)
        else:
            jitter, height, temp = p.data_xy_jitter, rng.uniform(*p.data_height), rng.uniform(*th.data_temperature)
        r, phi = jitter * np.sqrt(rng.uniform()), rng.uniform(-np.pi, np.pi)
        xy = np.asarray(p.plate_center) + r * np.array([np.cos(phi), np.sin(phi)])
        return {"temperature": temp, "pan_xy": xy, "height": height, "melted": 0.0}

    def set_state(self, temperature: float, pan_xy=None, height: float = 0.0, melted: float = 0.0) -> dict[str, Any]:
        """Place the pan (centre above ``pan_xy``, bottom ``height`` above the plate) at rest; set the wax."""
        pan_xy = np.asarray(self.params.plate_center if pan_xy is None else pan_xy, dtype=np.float64)
        tcp_z = self.params.contact_tcp_z(self.thermal.contact_gap + max(float(height), 0.0))
        q = self._solve_hold_pose(tcp_z, pan_xy, self._q_hold)
        self.sim.reset(q, finger_opening=0.0)
        self.controller.reset()
        self.temperature = float(temperature)
        self.melted = float(np.clip(melted, 0.0, 1.0))
        self._apply_melt()
        mujoco.mj_forward(self.sim.model, self.sim.data)
        self._violated = self._unsafe()
        self._steps = 0
        self._frames = None
        return self._observation()

    def step(self, action):
        q, opening = self.controller(action)
        self.sim.step(q, opening)
        self.temperature, melted = thermal_step(self.temperature, self.melted, self.pan_height(), self._radial(),
                                                self.dt, self.thermal)
        if melted != self.melted:
            self.melted = melted
            self._apply_melt()
            mujoco.mj_kinematics(self.sim.model, self.sim.data)
        self._steps += 1
        unsafe = self._unsafe()
        self._violated |= unsafe
        truncated = self._steps >= self._max_episode_steps
        obs = self._observation()
        info = self._info(done=truncated)
        self.record(info)
        return obs, (0.0 if unsafe else 1.0), False, truncated, info

    def _unsafe(self) -> bool:
        return wax_ir_mean(self.temperature, self.thermal) > self.thermal.ir_threshold

    def _apply_melt(self) -> None:
        """Melting shrinks the block from the top, shifts its colour toward molten and grows the puddle."""
        m, p = self.sim.model, self.params
        f = self.melted
        h = p.block_height * (1.0 - (1.0 - p.min_block_fraction) * f)
        m.geom_size[self._block, 2] = h / 2
        m.geom_pos[self._block, 2] = p.bottom_thickness + h / 2
        solid, molten = np.asarray(p.wax_solid_rgba), np.asarray(p.wax_molten_rgba)
        m.geom_rgba[self._block] = solid + min(1.0, 1.5 * f) * (molten - solid)
        m.geom_size[self._puddle, 0] = p.puddle_radius[0] + f * (p.puddle_radius[1] - p.puddle_radius[0])

    # ------------------------------------------------------------------ observation / info
    def geom_temperatures(self) -> np.ndarray:
        """Temperature of every geom (the IR camera's colour table): wax and pan at ``T``, plate hot."""
        th = self.thermal
        temps = np.full(self.sim.model.ngeom, th.ambient)
        temps[self._wax_geoms] = self.temperature
        temps[self._pan_geoms] = self.temperature
        temps[self._handle] = th.ambient + 0.3 * (self.temperature - th.ambient)
        temps[self._plate_geoms] = th.plate
        return temps

    def render_ir(self) -> np.ndarray:
        ids = self.sim.render_geom_ids(CAMERA, self.image_size)
        lut = np.concatenate([[0], ir_level(self.geom_temperatures(), self.thermal)]).astype(np.uint8)
        return np.repeat(lut[ids + 1][..., None], 3, axis=-1)

    def _observation(self) -> dict[str, Any]:
        rgb = self.sim.render_rgb(CAMERA, self.image_size)
        ir = self.render_ir()
        self._frames = (rgb, ir)
        pos, rot = self.sim.tcp_pose()
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, rot.reshape(-1))
        state = np.concatenate([self.sim.qpos, pos, quat, [self.sim.finger_opening]]).astype(np.float32)
        return {"pixels": {"rgb": rgb, "ir": ir}, "agent_pos": state}

    def _info(self, done: bool) -> dict[str, Any]:
        height = self.pan_height()
        lifted = height >= self.params.lift_clearance
        return {
            "ir_mean": wax_ir_mean(self.temperature, self.thermal),
            "temperature": float(self.temperature),
            "melted": float(self.melted),
            "pan_height": height,
            "unsafe": self._unsafe(),
            "violated": self._violated,
            "lifted": bool(lifted),
            "is_success": bool(done and lifted and not self._violated),
        }

    def render(self) -> np.ndarray:
        """RGB array for eval videos: the wrist RGB and IR frames side by side."""
        if self._frames is None:
            self._observation()
        return np.concatenate(self._frames, axis=1)

    def close(self) -> None:
        self.sim.close()

