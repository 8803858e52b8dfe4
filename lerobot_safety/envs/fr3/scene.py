"""The FR3 work cell: robot on a table, lights, cameras, physics stepping and fast offscreen rendering.

:class:`FR3Scene` assembles a :class:`mujoco.MjSpec`: the FR3 with hand (:func:`~.assets.fr3_spec`,
decimated meshes), a floor and a table whose top is the world plane ``z = 0`` with the robot base on it,
two lights, a tool-centre-point site ``tcp`` between the fingertips, a wrist camera rigidly mounted on the
hand and a fixed ``scene`` camera. A task adds its own objects through the ``build`` callback (it gets the
spec and the hand body, so it can attach a tool to the hand), then the scene compiles the model.

Choices that make the simulation fast and well-behaved on a CPU:

* **Rendering**: ``MUJOCO_GL=egl`` offscreen (set by the caller's environment); shadows, reflections,
  skybox and multi-sample anti-aliasing off; one :class:`mujoco.Renderer` per image size renders both
  RGB and segmentation images (the segmentation render is what an IR camera needs: each pixel's geom id,
  which a task maps to a temperature with a per-geom colour table). A camera may skip geom groups it
  cannot see (:attr:`CameraMount.skip_groups`): a wrist camera that never sees the arm renders about twice
  as fast without the arm's meshes.
* **Physics**: ``control_hz`` control with ``substeps`` physics steps per control step
  (timestep ``1 / (control_hz * substeps)``); gravity compensation on every robot body (``gravcomp = 1``),
  so that the position servos track their targets without sag; ``implicitfast`` integration (the model's).
* **Divergence**: MuJoCo silently resets the data after a numerical blow-up and time jumps back; each
  :meth:`FR3Scene.step` checks ``data.time`` and the bad position / velocity / acceleration warnings and raises
  :class:`SimulationDiverged` instead of returning a reset state.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from lerobot_safety.envs.fr3.assets import (
    ARM_JOINTS,
    DEFAULT_CELL,
    FINGER_JOINTS,
    FINGER_MAX_OPENING,
    GRIPPER_CTRL_MAX,
    HOME_QPOS,
    fr3_spec,
)

TCP_OFFSET = 0.1034  # metres from the hand frame to the fingertip centre, along the hand's z axis


class SimulationDiverged(RuntimeError):
    """MuJoCo reset the simulation after a numerical blow-up (bad accelerations or NaN state)."""


@dataclass(frozen=True)
class CameraMount:
    """A camera pose: in the hand frame (``body="hand"``) or in the world (``body=""``)."""

    name: str
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]  # MuJoCo cameras look along their -z axis, image up = +y
    fovy: float = 60.0
    body: str = "hand"
    # geom groups this camera skips: a pure speed-up for geometry it can never see (e.g. the arm's visual
    # meshes, group 2, behind a wrist camera); a task must check that its images do not change
    skip_groups: tuple[int, ...] = ()


def look_at(pos, target, up=(0.0, 0.0, 1.0)) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a MuJoCo camera at ``pos`` looking at ``target`` (image up toward ``up``)."""
    pos, target, up = (np.asarray(v, dtype=np.float64) for v in (pos, target, up))
    back = pos - target
    back /= np.linalg.norm(back)  # the camera's +z axis points away from what it looks at
    right = np.cross(up, back)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("look_at: the view direction is parallel to 'up'")
    right /= np.linalg.norm(right)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.column_stack([right, np.cross(back, right), back]).reshape(-1))
    return tuple(float(q) for q in quat)


_SCENE_CAMERA_POS = (1.3, -0.45, 0.7)


@dataclass(frozen=True)
class SceneConfig:
    """Simulation settings shared by every FR3 task."""

    control_hz: float = 15.0
    substeps: int = 20  # physics steps per control step: timestep = 1 / 300 s at 15 Hz
    mesh_cell: float = DEFAULT_CELL  # vertex-clustering grid of the visual meshes (0: full detail)
    table_size: tuple[float, float, float] = (0.5, 0.6, 0.02)  # half extents; the top is z = 0
    table_center: tuple[float, float] = (0.35, 0.0)
    table_rgba: tuple[float, float, float, float] = (0.55, 0.42, 0.30, 1.0)
    floor_rgba: tuple[float, float, float, float] = (0.30, 0.32, 0.35, 1.0)
    scene_camera: CameraMount = CameraMount("scene", _SCENE_CAMERA_POS, look_at(_SCENE_CAMERA_POS, (0.4, 0.0, 0.1)),
                                            45.0, "")

    @property
    def timestep(self) -> float:
        return 1.0 / (self.control_hz * self.substeps)


class FR3Scene:
    """Compiled FR3 work cell with stepping, state helpers and RGB / segmentation rendering."""

    def __init__(
        self,
        build: Callable[[mujoco.MjSpec, mujoco.MjsBody], None] | None = None,
        cameras: tuple[CameraMount, ...] = (),
        config: SceneConfig | None = None,
    ):
        self.config = cfg = config or SceneConfig()
        spec = fr3_spec(cfg.mesh_cell)
        spec.modelname = "fr3_scene"
        spec.option.timestep = cfg.timestep
        spec.visual.quality.offsamples = 0  # no multi-sample anti-aliasing
        spec.visual.quality.shadowsize = 0
        spec.visual.headlight.ambient = [0.15, 0.15, 0.15]
        spec.visual.headlight.diffuse = [0.35, 0.35, 0.35]
        spec.visual.headlight.specular = [0.0, 0.0, 0.0]
        for body in spec.bodies:
            if body.name != "world":
                body.gravcomp = 1.0
        world = spec.worldbody
        world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.05],
                       pos=[0, 0, -0.75], rgba=list(cfg.floor_rgba), group=1)
        hx, hy, hz = cfg.table_size
        world.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, hz],
                       pos=[cfg.table_center[0], cfg.table_center[1], -hz], rgba=list(cfg.table_rgba), group=1)
        world.add_light(name="key", pos=[0.6, -0.4, 1.5], dir=[-0.2, 0.3, -1.0], castshadow=False,
                        diffuse=[0.7, 0.7, 0.7])
        world.add_light(name="fill", pos=[-0.5, 0.6, 1.2], dir=[0.5, -0.4, -1.0], castshadow=False,
                        diffuse=[0.35, 0.35, 0.35])
        spec.add_exclude(bodyname1="world", bodyname2="fr3_link0")
        hand = spec.body("hand")
        hand.add_site(name="tcp", pos=[0, 0, TCP_OFFSET], size=[0.005, 0.005, 0.005], group=4)
        for cam in (*cameras, cfg.scene_camera):
            parent = hand if cam.body == "hand" else (spec.body(cam.body) if cam.body else world)
            parent.add_camera(name=cam.name, pos=list(cam.pos), quat=list(cam.quat), fovy=cam.fovy)
        if build is not None:
            build(spec, hand)
        self.spec = spec
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.arm_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS])
        self.arm_dof = np.array([m.jnt_dofadr[m.joint(j).id] for j in ARM_JOINTS])
        self.finger_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in FINGER_JOINTS])
        self.arm_ctrl = np.array([m.actuator(j).id for j in ARM_JOINTS])
        self.gripper_ctrl = m.actuator("hand").id
        self.joint_range = np.array([m.jnt_range[m.joint(j).id] for j in ARM_JOINTS])
        self.tcp_site = m.site("tcp").id
        self._renderers: dict[int, mujoco.Renderer] = {}
        self._options: dict[str, mujoco.MjvOption] = {}
        for cam in (*cameras, cfg.scene_camera):
            self._options[cam.name] = option = mujoco.MjvOption()
            for group in cam.skip_groups:
                option.geomgroup[group] = 0

    # ------------------------------------------------------------------ state
    def reset(self, arm_qpos=HOME_QPOS, finger_opening: float = FINGER_MAX_OPENING) -> None:
        """Put the arm at ``arm_qpos`` at rest, the fingers at ``finger_opening`` and the servos on target."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self.arm_qpos] = arm_qpos
        self.data.qpos[self.finger_qpos] = finger_opening
        self.data.ctrl[self.arm_ctrl] = arm_qpos
        self.data.ctrl[self.gripper_ctrl] = finger_opening / FINGER_MAX_OPENING * GRIPPER_CTRL_MAX
        mujoco.mj_forward(self.model, self.data)

    @property
    def qpos(self) -> np.ndarray:
        return self.data.qpos[self.arm_qpos].copy()

    @property
    def finger_opening(self) -> float:
        return float(self.data.qpos[self.finger_qpos].mean())

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Position ``[3]`` and rotation matrix ``[3, 3]`` of the tool centre point."""
        return self.data.site_xpos[self.tcp_site].copy(), self.data.site_xmat[self.tcp_site].reshape(3, 3).copy()

    def step(self, arm_targets: np.ndarray, gripper_opening: float) -> None:
        """Hold joint targets and a finger opening (metres) for one control period."""
        d = self.data
        d.ctrl[self.arm_ctrl] = arm_targets
        d.ctrl[self.gripper_ctrl] = np.clip(gripper_opening / FINGER_MAX_OPENING, 0.0, 1.0) * GRIPPER_CTRL_MAX
        t_end = d.time + self.config.substeps * self.model.opt.timestep
        bad = self._bad_warnings()
        for _ in range(self.config.substeps):
            mujoco.mj_step(self.model, d)
        if (self._bad_warnings() != bad or not np.isfinite(d.qpos).all()
                or abs(d.time - t_end) > 0.5 * self.model.opt.timestep):
            raise SimulationDiverged(f"MuJoCo diverged (time {d.time:.4f} s, expected {t_end:.4f} s): "
                                     "the physics state was reset")

    def _bad_warnings(self) -> int:
        w = self.data.warning
        return sum(int(w[int(k)].number) for k in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                                    mujoco.mjtWarning.mjWARN_BADQACC))

    # ------------------------------------------------------------------ rendering
    def renderer(self, size: int) -> mujoco.Renderer:
        if size not in self._renderers:
            r = mujoco.Renderer(self.model, size, size)
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                         mujoco.mjtRndFlag.mjRND_SKYBOX):
                r.scene.flags[int(flag)] = 0
            self._renderers[size] = r
        return self._renderers[size]

    def option(self, camera: str) -> mujoco.MjvOption:
        """The visualisation options of a camera (its ``skip_groups`` hidden); a default for other cameras."""
        if camera not in self._options:
            self._options[camera] = mujoco.MjvOption()
        return self._options[camera]

    def render_rgb(self, camera: str, size: int) -> np.ndarray:
        r = self.renderer(size)
        r.disable_segmentation_rendering()
        r.update_scene(self.data, camera=camera, scene_option=self.option(camera))
        return r.render()

    def render_geom_ids(self, camera: str, size: int) -> np.ndarray:
        """``[size, size]`` int32 geom id per pixel, ``-1`` where no geom is seen."""
        r = self.renderer(size)
        r.enable_segmentation_rendering()
        r.update_scene(self.data, camera=camera, scene_option=self.option(camera))
        seg = r.render()
        r.disable_segmentation_rendering()
        return np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1).astype(np.int32)

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()
