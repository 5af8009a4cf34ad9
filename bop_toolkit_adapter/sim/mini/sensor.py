"""Sensor noise of the mini-split images.

Depth: a Kinect-v1-like model (after Khoshelham & Elberink 2012, axial noise growing with z^2, as the
../shared LM-O split's simulated depth): axial Gaussian noise sigma_z = 1.425e-3 z^2 (m), rounding to
1 mm, pixels at depth discontinuities (a jump > 20 mm to a 4-neighbour that involves an object)
dropped with probability 0.5, 1 % of the pixels dropped at random, nothing beyond 4 m.
RGB: additive Gaussian noise (sigma 2.5 / 255), rounded and clipped to uint8.
"""

from __future__ import annotations

import numpy as np

from .constants import DISCONTINUITY_MM, MAX_DEPTH_MM


def noisy_rgb(rgb: np.ndarray, rng: np.random.Generator, sigma: float = 2.5) -> np.ndarray:
    """(H, W, 3) float image in [0, 255] + N(0, sigma) noise, rounded, as uint8."""
    rgb = rgb + rng.normal(0.0, sigma, rgb.shape)
    return np.clip(np.round(rgb), 0, 255).astype(np.uint8)


def kinect_depth(z: np.ndarray, is_obj: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(H, W) uint16 depth in mm from the noise-free z-buffer ``z`` (mm, 0 = nothing); ``is_obj``
    (H, W) bool marks object pixels (the discontinuity drop-out only applies where one is involved)."""
    H, W = z.shape
    sigma = 1.425e-6 * z**2  # mm (1.425e-3 z^2 with z in m)
    zn = np.round(z + rng.normal(0.0, 1.0, z.shape) * sigma)
    zn[z <= 0] = 0
    zf = np.where(z > 0, z, 1e4)
    edge = np.zeros((H, W), bool)
    for axis in (0, 1):
        jump = np.abs(np.diff(zf, axis=axis)) > DISCONTINUITY_MM
        involves = np.logical_or(
            np.take(is_obj, range(0, zf.shape[axis] - 1), axis), np.take(is_obj, range(1, zf.shape[axis]), axis)
        )
        e = jump & involves
        if axis == 0:
            edge[:-1] |= e
            edge[1:] |= e
        else:
            edge[:, :-1] |= e
            edge[:, 1:] |= e
    drop = (edge & (rng.uniform(size=(H, W)) < 0.5)) | (rng.uniform(size=(H, W)) < 0.01)
    zn[drop] = 0
    zn[zn > MAX_DEPTH_MM] = 0
    return np.clip(zn, 0, 65535).astype(np.uint16)
