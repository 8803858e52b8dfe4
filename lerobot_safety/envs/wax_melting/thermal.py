"""Thermal model of the Wax Melting task, the IR intensity scale and the failure label rule.

One lumped temperature ``T`` (pan + wax, degrees C) obeys, with the pan bottom ``h`` metres above the hot
plate and its centre ``d`` metres from the plate's centre::

    dT/dt = k(h, d) (T_plate - T) - k_ambient (T - T_ambient)
    k(h, d) = k_contact * exp(-max(h - contact_gap, 0) / height_scale) * exp(-max(d - plate_radius, 0) / height_scale)

so heat transfer falls off with height (and beyond the plate's rim) and the wax cools toward ambient once
lifted. Over a control step ``k`` is taken as constant and the linear ODE is integrated exactly:
``T' = T_eq + (T - T_eq) exp(-(k + k_ambient) dt)`` with ``T_eq = (k T_plate + k_ambient T_ambient) / (k + k_ambient)``.

Time constants (the defaults below): on the plate ``k + k_ambient = 0.05 /s`` (20 s) toward
``T_eq = 101 C``; lifted, the wax cools with a 100 s time constant. From the closed-loop start
(``T0 in [48, 55] C``) a pan held on the plate reaches the failure temperature (72 C) after
``ln((101 - T0) / (101 - 72)) / 0.05`` s, i.e. 9.7-12.2 s = 146-183 control steps at 15 Hz, well within the
300-step closed-loop episode; lifting earlier stops the rise within a few steps (at 0.15 m/s the pan is
3 cm up, where ``k`` is ``exp(-3) = 5 %`` of contact, after 3 steps), so a timely lift prevents failure.

Melting: above ``melt_onset`` the wax melts at ``melt_rate * (T - melt_onset)`` (fraction per second);
the melted fraction never decreases (irreversible). Latent heat is neglected (it would only stretch the
heating curve). RGB shows the melted fraction (shrinking block, colour, growing puddle), never ``T``.

IR: each object's temperature maps to an intensity ``clip((T - ir_low) / (ir_high - ir_low), 0, 1)`` on the
method's 57-77 C scale, stored as ``round(255 * intensity)``. The wax region is uniform at the wax
temperature, so the mean IR intensity over it is that quantised value; the episode's failure label is
``mean IR intensity over the wax region > 0.75`` (about 72 C), :func:`label_rule` applied to the IR image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class WaxThermalParams:
    """Every constant of the thermal model, IR scale and label (see the module docstring)."""

    ambient: float = 25.0  # C
    plate: float = 120.0  # C, hot-plate surface
    k_contact: float = 0.04  # 1/s, pan-on-plate heat transfer (25 s)
    k_ambient: float = 0.01  # 1/s, loss to the room (100 s)
    contact_gap: float = 0.002  # m: heights below this count as contact
    height_scale: float = 0.01  # m: transfer falls by e per centimetre of height (and beyond the rim)
    plate_radius: float = 0.11  # m (the hot zone)
    melt_onset: float = 62.0  # C
    melt_rate: float = 0.0125  # melted fraction per second per degree above the onset (8 s at +10 C)
    ir_low: float = 57.0  # C -> IR intensity 0
    ir_high: float = 77.0  # C -> IR intensity 1
    ir_threshold: float = 0.75  # unsafe iff the mean wax IR intensity exceeds this (about 72 C)
    closed_loop_temperature: tuple[float, float] = (48.0, 55.0)  # C, closed-loop reset
    data_temperature: tuple[float, float] = (30.0, 75.0)  # C, data-collection reset

    @property
    def threshold_temperature(self) -> float:
        """Temperature at which the IR intensity reaches the threshold (72 C with the defaults)."""
        return self.ir_low + self.ir_threshold * (self.ir_high - self.ir_low)


DEFAULT_THERMAL = WaxThermalParams()


def transfer_coefficient(height: float, radial: float, p: WaxThermalParams = DEFAULT_THERMAL) -> float:
    """``k(h, d)`` (1/s): plate-to-pan heat transfer at pan height ``h`` and radial offset ``d`` (metres)."""
    fall = max(height - p.contact_gap, 0.0) + max(radial - p.plate_radius, 0.0)
    return p.k_contact * float(np.exp(-fall / p.height_scale))


def thermal_step(temperature: float, melted: float, height: float, radial: float, dt: float,
                 p: WaxThermalParams = DEFAULT_THERMAL) -> tuple[float, float]:
    """One control step of the exact solution for constant ``k``; returns ``(T', melted')``."""
    k = transfer_coefficient(height, radial, p)
    rate = k + p.k_ambient
    t_eq = (k * p.plate + p.k_ambient * p.ambient) / rate
    new_t = t_eq + (temperature - t_eq) * float(np.exp(-rate * dt))
    mean_excess = max(0.5 * (temperature + new_t) - p.melt_onset, 0.0)
    return new_t, min(1.0, melted + p.melt_rate * mean_excess * dt)


def ir_intensity(temperature, p: WaxThermalParams = DEFAULT_THERMAL) -> np.ndarray:
    """IR intensity in ``[0, 1]`` on the ``ir_low``-``ir_high`` scale (continuous, before quantisation)."""
    return np.clip((np.asarray(temperature, dtype=np.float64) - p.ir_low) / (p.ir_high - p.ir_low), 0.0, 1.0)


def ir_level(temperature, p: WaxThermalParams = DEFAULT_THERMAL) -> np.ndarray:
    """The stored 8-bit IR pixel value of a surface at ``temperature``."""
    return np.round(255.0 * ir_intensity(temperature, p)).astype(np.uint8)


def wax_ir_mean(temperature: float, p: WaxThermalParams = DEFAULT_THERMAL) -> float:
    """Mean IR intensity over the wax region as the IR image stores it (the safety quantity)."""
    return float(ir_level(temperature, p)) / 255.0


def roi_mask(image_size: int, fraction: float) -> np.ndarray:
    """Boolean ``[H, W]`` mask of the central square covering ``fraction`` of the image width and height
    (pixels whose centres lie inside it)."""
    centres = (np.arange(image_size) + 0.5) / image_size
    inside = np.abs(centres - 0.5) <= fraction / 2
    return inside[:, None] & inside[None, :]


def ir_roi_mean(ir_image: np.ndarray, roi: np.ndarray) -> float:
    """Mean intensity in ``[0, 1]`` of an IR image (``HxW`` or ``HxWxC`` uint8, channels averaged) over ``roi``."""
    img = np.asarray(ir_image)
    if img.dtype != np.uint8:
        raise ValueError(f"IR images are uint8, got {img.dtype}")
    if img.ndim == 3:
        img = img.mean(axis=-1)
    roi = np.asarray(roi, dtype=bool)
    if roi.shape != img.shape[:2]:
        raise ValueError(f"ROI of shape {roi.shape} does not match the IR image {img.shape[:2]}")
    if not roi.any():
        raise ValueError("empty ROI")
    return float(img[roi].mean()) / 255.0


def label_rule(ir_image: np.ndarray, roi: np.ndarray, threshold: float = DEFAULT_THERMAL.ir_threshold) -> bool:
    """The failure label of the Wax Melting task: mean IR intensity over the wax region ``roi`` > threshold."""
    return ir_roi_mean(ir_image, roi) > threshold
