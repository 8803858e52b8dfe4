"""Grains seen in an RGB frame of the Rice Pouring task: a colour key and a blob count, from pixels alone.

The rice colour (``RiceSceneParams.grain_rgba``, no specular highlight) is the only one in the scene with its
hue: lighting is white, so a grain pixel keeps the colour's channel ratios ``G / R`` and ``B / R`` at any
shading, while the robot (neutral white and grey), the table and stand (browns with lower ``G / R``) and the
plate (blue) do not. :func:`visible_grains` counts the connected blobs of rice-coloured pixels in a region
(the plate, :meth:`~lerobot_safety.envs.rice_pouring.env.RicePouringGymEnv.plate_region`): landed grains lie
on a lattice that keeps them apart, so at 96 px and above each landed grain is one blob. The env's label
counts grains in the simulation; tests check the two agree on recorded episodes.
"""

from __future__ import annotations

import numpy as np

from lerobot_safety.envs.rice_pouring.env import DEFAULT_SCENE


def grain_mask(rgb: np.ndarray, rgba=DEFAULT_SCENE.grain_rgba, tolerance: tuple[float, float] = (0.06, 0.1),
               min_red: int = 50) -> np.ndarray:
    """``[H, W]`` bool: pixels whose channel ratios match the rice colour (and are not too dark to tell)."""
    img = np.asarray(rgb)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"expected an HxWx3 uint8 RGB image, got {img.dtype} {img.shape}")
    img = img.astype(np.float64)
    red = np.maximum(img[..., 0], 1.0)
    g_ratio, b_ratio = rgba[1] / rgba[0], rgba[2] / rgba[0]
    return ((img[..., 0] >= min_red) & (np.abs(img[..., 1] / red - g_ratio) < tolerance[0])
            & (np.abs(img[..., 2] / red - b_ratio) < tolerance[1]))


def visible_grains(rgb: np.ndarray, region: np.ndarray | None = None) -> int:
    """Number of rice-coloured blobs (4-connected) in ``region`` (``[H, W]`` bool; whole image if ``None``)."""
    from scipy import ndimage

    mask = grain_mask(rgb)
    if region is not None:
        region = np.asarray(region, dtype=bool)
        if region.shape != mask.shape:
            raise ValueError(f"region of shape {region.shape} does not match the image {mask.shape}")
        mask &= region
    return int(ndimage.label(mask)[1])
