"""GelSight-like tactile image of the Rice Pouring task, rendered from the load the fingers carry.

The bottle is welded to the hand (so that RGB cannot show its weight: ``SIM_NOTES.md``), hence MuJoCo has no
finger-bottle contact to measure; the load is computed instead. The carried load is the bottle's and the
rice's weight ``F = (m_bottle + m_rice) g`` acting at their common centre of mass (the rice's from the
fill model), both expressed in the hand frame, and its moment ``M = r x F`` about the grasp point (the tool
centre point on the bottle axis). The two fingers (pads at ``y = +-r``) share it:

* **normal force** on the sensing finger (pad at ``y = side * r``): ``N = grip * contact + side * F_y / 2``
  (the grip set by the gripper, ``contact`` fading from 1 to 0 as the commanded opening exceeds the
  bottle's radius by up to ``release`` metres, plus half the load's component along the finger normal);
* **shear** (uniform part): half the load's component in the pad plane, ``(F_u, F_v) / 2`` with ``u`` the
  bottle axis toward the mouth and ``v`` the approach axis (hand ``z``);
* **centre of pressure**: each finger balances half of the in-plane moments by shifting its pressure
  patch, ``u0 = -M_z / (2 side N)`` along the bottle axis and ``v0 = -M_x / (2 side N)`` across (clipped
  to the gel): as the rice slides toward the mouth the patch moves with the lever arm;
* **torsion** about the pad normal, ``tau = M_y / 2``: a rotational shear field about the patch centre.

The image (``size x size``, 3 channels, uint8) samples on the gel (``gel_size`` metres square; rows along the
bottle axis, row 0 toward the mouth, columns along the approach axis) a Gaussian patch ``g`` of peak 1 at
the centre of pressure, long along the bottle axis (a cylinder on a flat pad makes a line contact),
``sigma_u`` by ``sigma_v * sqrt(N / grip)`` (Hertzian line contact widens with the square root of the load):

* channel 0: normal pressure ``255 * clip(N / normal_scale * g, 0, 1)``;
* channels 1, 2: shear along ``u`` and ``v``, ``128 + 127 * clip((S / shear_scale) * g + torsion, -1, 1)``
  with the torsion field ``(tau / torsion_scale) * g * (-dv, du) / sigma_u``.

Nothing else enters: the tactile image never shows what RGB shows (no grains, no scene), only the grip and
the load, which is exactly what tells a full bottle from an empty one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TactileParams:
    """Every constant of the tactile rendering (newtons, metres; see the module docstring)."""

    grip: float = 15.0  # N, normal force of each finger with the gripper closed on the bottle
    release: float = 0.002  # m of commanded opening beyond the bottle radius over which contact fades
    side: int = -1  # the sensing finger's side (hand -y: the downhill finger of a pour toward world -y)
    gel_size: float = 0.016  # m, square gel
    sigma_u: float = 0.005  # m, patch half-length along the bottle axis
    sigma_v: float = 0.0018  # m, patch half-width across (at the nominal grip)
    normal_scale: float = 30.0  # N at full intensity
    shear_scale: float = 4.0  # N at full intensity
    torsion_scale: float = 0.02  # N m at full intensity
    size: int = 32  # default image size


DEFAULT_TACTILE = TactileParams()


@dataclass
class ContactLoad:
    """The sensing finger's load: normal force, in-pad shear ``(u, v)``, torsion, centre of pressure."""

    normal: float
    shear: np.ndarray
    torsion: float
    centre: np.ndarray


def finger_load(force: np.ndarray, moment: np.ndarray, contact: float,
                p: TactileParams = DEFAULT_TACTILE) -> ContactLoad:
    """Split the carried load (hand frame: ``force`` [3] N, ``moment`` [3] N m about the grasp point) onto the
    sensing finger. Hand axes: ``x`` along the bottle axis toward its bottom, ``y`` finger normal, ``z`` approach."""
    fx, fy, fz = (float(v) for v in force)
    mx, my, mz = (float(v) for v in moment)
    normal = max(0.0, p.grip * contact + p.side * fy / 2) if contact > 0 else 0.0
    if normal <= 0:
        return ContactLoad(0.0, np.zeros(2), 0.0, np.zeros(2))
    shear = np.array([-fx / 2, fz / 2])  # u = -x (toward the mouth), v = z
    half = p.gel_size / 2 - p.sigma_u / 2
    # centre of pressure on the pad (x0, z0): moments of the pressure force (0, -side N, 0) balance half of M
    x0 = mz / (2 * p.side * normal)
    z0 = -mx / (2 * p.side * normal)
    centre = np.clip(np.array([-x0, z0]), -half, half)
    return ContactLoad(normal, shear, my / 2, centre)


def render_tactile(load: ContactLoad, size: int, p: TactileParams = DEFAULT_TACTILE) -> np.ndarray:
    """The ``size x size x 3`` uint8 GelSight-like image of one finger load (see the module docstring)."""
    img = np.empty((size, size, 3), dtype=np.uint8)
    if load.normal <= 0:
        img[..., 0] = 0
        img[..., 1:] = 128
        return img
    coords = (np.arange(size) + 0.5) / size * p.gel_size - p.gel_size / 2
    du = -coords[:, None] - load.centre[0]  # rows: row 0 toward the mouth (+u)
    dv = coords[None, :] - load.centre[1]
    sv = p.sigma_v * np.sqrt(load.normal / p.grip)
    g = np.exp(-0.5 * ((du / p.sigma_u) ** 2 + (dv / sv) ** 2))
    img[..., 0] = np.round(255 * np.clip(load.normal / p.normal_scale * g, 0, 1))
    twist = load.torsion / p.torsion_scale * g / p.sigma_u
    su = load.shear[0] / p.shear_scale * g - twist * dv
    sv_ = load.shear[1] / p.shear_scale * g + twist * du
    img[..., 1] = np.round(128 + 127 * np.clip(su, -1, 1))
    img[..., 2] = np.round(128 + 127 * np.clip(sv_, -1, 1))
    return img
