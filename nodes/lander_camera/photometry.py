"""From reflectance to a 16-bit frame: exposure, photon and read noise, quantisation.

The reflectance itself (McEwen's lunar-Lambert law, I/F = A [2 L(g) cos i / (cos i + cos e)
+ (1 - L(g)) cos i], L(g) = 1 - 0.019 g + 2.42e-4 g^2 - 1.46e-6 g^3, g in degrees) is
evaluated per pixel in ``raycast.render_kernel``.
"""
from __future__ import annotations

import numpy as np


def auto_exposure(radiance: np.ndarray, percentile: float = 99.5, fill: float = 0.85,
                  min_full_scale: float = 0.02) -> float:
    """I/F that maps to full scale so that ``percentile`` of the lit pixels sits at ``fill``.

    The gain is capped (full scale at least ``min_full_scale`` I/F), as a camera's exposure
    time is: a view into the umbra stays dark instead of showing amplified noise.
    """
    lit = radiance[radiance > 0]
    if lit.size == 0:
        return max(1.0, min_full_scale)
    return max(float(np.percentile(lit, percentile)) / fill, min_full_scale)


def expose(radiance: np.ndarray, full_scale: float, t: float = 0.0, seed: int = 0,
           full_well_e: float = 20000.0, read_noise_e: float = 8.0,
           noise: bool = True) -> np.ndarray:
    """I/F image (H, W) float32 -> uint16 counts (65535 = ``full_scale`` I/F).

    Photon noise (Gaussian approximation of Poisson) and read noise in electrons; the noise
    is seeded by (seed, t in microseconds), so a pose at a time always gives the same frame.
    """
    if full_scale <= 0:
        raise ValueError(f"full_scale must be > 0, got {full_scale}")
    e = np.clip(radiance, 0.0, None).astype(np.float32) * np.float32(full_well_e / full_scale)
    if noise:
        rng = np.random.default_rng([int(seed), int(round(t * 1e6)) & 0xFFFFFFFFFFFF])
        sigma = np.sqrt(e + np.float32(read_noise_e ** 2))
        e += sigma * rng.standard_normal(e.shape, dtype=np.float32)
    dn = e * np.float32(65535.0 / full_well_e)
    return np.clip(np.rint(dn), 0, 65535).astype(np.uint16)
