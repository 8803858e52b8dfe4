"""End-effector controller of the FR3: normalised 7-D actions -> joint targets by damped least-squares IK.

An action ``a in [-1, 1]^7`` is ``(dx, dy, dz, rx, ry, rz, gripper)``:

* ``a[:3] * max_translation``: change of the tool-centre-point (``tcp``) target position in the world frame
  (metres per control step);
* ``a[3:6] * max_rotation``: axis-angle change of the target orientation in the world frame (radians per
  control step);
* ``a[6]``: absolute finger opening, ``-1`` closed, ``+1`` fully open (0.04 m per finger).

The controller keeps a Cartesian *target* pose (initialised from the measured pose at :meth:`reset`),
moves it by each action (clipped to a workspace box), and solves for joint targets with a few
damped-least-squares iterations ``dq = J^T (J J^T + lambda^2 I)^-1 e`` on its own :class:`mujoco.MjData`
(starting from the previous joint targets, so the solution is continuous), plus a null-space pull toward a
rest posture that keeps the redundant 7th degree of freedom from drifting. Joint targets stay
``joint_margin`` inside the joint limits and change by at most ``max_joint_step`` per control step. When
the target cannot be reached (limits, workspace), it is re-anchored to the pose the solution reaches, so
that commands never wind up. The arm's position servos then track the joint targets.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from lerobot_safety.envs.fr3.assets import FINGER_MAX_OPENING, HOME_QPOS
from lerobot_safety.envs.fr3.scene import FR3Scene

ACTION_NAMES = ("dx", "dy", "dz", "rx", "ry", "rz", "gripper")


@dataclass(frozen=True)
class EEControlConfig:
    max_translation: float = 0.01  # m per control step at |a| = 1 (0.15 m/s at 15 Hz)
    max_rotation: float = 0.05  # rad per control step at |a| = 1
    damping: float = 0.03  # lambda of the damped least squares
    iterations: int = 3
    nullspace_gain: float = 0.05
    joint_margin: float = 0.02  # rad kept from every joint limit
    max_joint_step: float = 0.2  # rad per control step (3 rad/s at 15 Hz)
    rewind_tolerance: float = 0.01  # m: re-anchor the target when the solution misses it by more
    workspace_low: tuple[float, float, float] = (0.15, -0.5, 0.0)
    workspace_high: tuple[float, float, float] = (0.8, 0.5, 0.8)
    rest_qpos: tuple[float, ...] = HOME_QPOS


def _rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """World-frame axis-angle vector rotating ``current`` onto ``target`` (both 3x3)."""
    qt, qc, qe, neg = np.zeros(4), np.zeros(4), np.zeros(4), np.zeros(4)
    mujoco.mju_mat2Quat(qt, target.reshape(-1))
    mujoco.mju_mat2Quat(qc, current.reshape(-1))
    mujoco.mju_negQuat(neg, qc)
    mujoco.mju_mulQuat(qe, qt, neg)
    vel = np.zeros(3)
    mujoco.mju_quat2Vel(vel, qe, 1.0)
    return vel


def axis_angle_matrix(rotvec: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.eye(3)
    quat, mat = np.zeros(4), np.zeros(9)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(rotvec, dtype=np.float64) / angle, angle)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


class EndEffectorController:
    """Delta end-effector control of an :class:`FR3Scene` (see the module docstring)."""

    def __init__(self, scene: FR3Scene, config: EEControlConfig | None = None):
        self.scene = scene
        self.config = config or EEControlConfig()
        self._ik = mujoco.MjData(scene.model)
        lo, hi = scene.joint_range.T
        self._q_lo, self._q_hi = lo + self.config.joint_margin, hi - self.config.joint_margin
        self._rest = np.asarray(self.config.rest_qpos, dtype=np.float64)
        self._low = np.asarray(self.config.workspace_low)
        self._high = np.asarray(self.config.workspace_high)
        self._jacp = np.zeros((3, scene.model.nv))
        self._jacr = np.zeros((3, scene.model.nv))
        self.reset()

    def reset(self) -> None:
        """Targets = the measured state (call after the scene was reset)."""
        self.q_target = self.scene.qpos
        self.target_pos, self.target_rot = self.scene.tcp_pose()

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP pose at arm joint angles ``q`` (on the controller's own data)."""
        d = self._ik
        d.qpos[self.scene.arm_qpos] = q
        mujoco.mj_kinematics(self.scene.model, d)
        return d.site_xpos[self.scene.tcp_site].copy(), d.site_xmat[self.scene.tcp_site].reshape(3, 3).copy()

    def solve(self, pos: np.ndarray, rot: np.ndarray, q0: np.ndarray) -> np.ndarray:
        """Joint angles near ``q0`` that put the TCP at ``(pos, rot)`` (damped least squares)."""
        cfg, m, d, sc = self.config, self.scene.model, self._ik, self.scene
        q = np.clip(np.asarray(q0, dtype=np.float64).copy(), self._q_lo, self._q_hi)
        lam2 = cfg.damping**2
        for _ in range(cfg.iterations):
            d.qpos[sc.arm_qpos] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mj_jacSite(m, d, self._jacp, self._jacr, sc.tcp_site)
            jac = np.vstack([self._jacp[:, sc.arm_dof], self._jacr[:, sc.arm_dof]])
            err = np.concatenate([pos - d.site_xpos[sc.tcp_site],
                                  _rotation_error(rot, d.site_xmat[sc.tcp_site].reshape(3, 3))])
            jjt = jac @ jac.T + lam2 * np.eye(6)
            dq = jac.T @ np.linalg.solve(jjt, err)
            null = np.eye(7) - jac.T @ np.linalg.solve(jjt, jac)
            dq += null @ (cfg.nullspace_gain * (self._rest - q))
            q = np.clip(q + dq, self._q_lo, self._q_hi)
        return q

    def __call__(self, action: np.ndarray) -> tuple[np.ndarray, float]:
        """Joint targets ``[7]`` and finger opening (m) for one normalised action ``[7]``."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,):
            raise ValueError(f"FR3 end-effector actions are (dx, dy, dz, rx, ry, rz, gripper); got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"non-finite action {a}")
        a = np.clip(a, -1.0, 1.0)
        cfg = self.config
        self.target_pos = np.clip(self.target_pos + cfg.max_translation * a[:3], self._low, self._high)
        self.target_rot = axis_angle_matrix(cfg.max_rotation * a[3:6]) @ self.target_rot
        q = self.solve(self.target_pos, self.target_rot, self.q_target)
        q = self.q_target + np.clip(q - self.q_target, -cfg.max_joint_step, cfg.max_joint_step)
        self.q_target = q
        reached, reached_rot = self.forward(q)
        if np.linalg.norm(reached - self.target_pos) > cfg.rewind_tolerance:
            self.target_pos, self.target_rot = reached, reached_rot
        return q, float((a[6] + 1.0) / 2.0 * FINGER_MAX_OPENING)
