"""From reflectance to a 16-bit frame: exposure, photon and read noise, quantisation.

The reflectance itself (McEwen's lunar-Lambert law, I/F = A [2 L(g) cos i / (cos i + cos e)
+ (1 - L(g)) cos i], L(g) = 1 - 0.019 g + 2.42e-4 g^2 - 1.46e-6 g^3, g in degrees) is
evaluated per pixel in ``raycast.render_kernel``.

Shadows are not black: the umbra receives sunlight scattered by the sunlit terrain around
it and earthshine, a diffuse irradiance ``ambient`` (a fraction of the solar irradiance)
reflected as Lambert from the upper hemisphere, I/F = A ambient (1 + n_z) / 2. Its order of
magnitude: a shadowed point that sees sunlit terrain of radiance A E cos(i_s) / pi over a
fraction F of its hemisphere receives A cos(i_s) F of the sunlight: 0.12 x 0.3 x 0.03 ~ 1e-3
for a crater floor under a sun-facing wall at the pole (the default ``AMBIENT``; inside
large polar craters the measured secondary illumination spans about 1e-4 to 1e-2); full
Earth overhead adds p Omega / pi = 0.37 x 8.6e-4 sr / pi ~ 1e-4 (geometric albedo p of the
Earth, its solid angle Omega seen from the Moon), much less at the poles, where the Earth
stands at the horizon. With the default auto exposure that is some 60 DN in a 16-bit
frame, about twice the noise: dark but not empty. 0 gives the black umbra of a
single-bounce model.

The noise is a counter-based generator (splitmix64 of seed, time and pixel index, summed
into an Irwin-Hall normal): parallel, and the same (seed, t) always gives the same frame.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

AMBIENT = 1e-3     # diffuse irradiance in the shadows / solar irradiance (see above)

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLD = np.uint64(0x9E3779B97F4A7C15)


@njit(cache=True, inline="always")
def _mix64(z):
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


@njit(cache=True, parallel=True, fastmath=True)
def _expose(rad, gain, key, read_var, dn_per_e, noise, out):
    H, W = rad.shape
    for y in prange(H):
        for x in range(W):
            e = rad[y, x]
            e = e * gain if e > 0.0 else 0.0
            if noise:
                # Irwin-Hall: the sum of four 16-bit uniforms of one hash, unit variance
                # (tails cut at 3.5 sigma, plenty for a camera and no log/cos per pixel)
                r = _mix64(key + np.uint64(y * W + x) * _GOLD)
                m = np.uint64(0xFFFF)
                acc = float((r & m) + ((r >> np.uint64(16)) & m) + ((r >> np.uint64(32)) & m)
                            + (r >> np.uint64(48)))
                z = (acc * (1.0 / 65536.0) - 2.0 + 2.0 / 65536.0) * 1.7320508075688772
                e += math.sqrt(e + read_var) * z
            dn = e * dn_per_e + 0.5
            if dn < 0.0:
                dn = 0.0
            elif dn > 65535.0:
                dn = 65535.0
            out[y, x] = np.uint16(dn)


def auto_exposure(radiance: np.ndarray, percentile: float = 99.5, fill: float = 0.85,
                  min_full_scale: float = 0.02, floor: float = 0.0) -> float:
    """I/F that maps to full scale so that ``percentile`` of the lit pixels (I/F above
    ``floor``, the ambient light of the shadows) sits at ``fill``.

    Taken on every 4th pixel in both directions (a metering grid). The gain is capped (full
    scale at least ``min_full_scale`` I/F), as a camera's exposure time is: a view into the
    umbra stays dark instead of showing amplified noise.
    """
    sub = radiance[::4, ::4]
    lit = sub[sub > floor]
    if lit.size == 0:
        return max(1.0, min_full_scale)
    return max(float(np.percentile(lit, percentile)) / fill, min_full_scale)


def expose(radiance: np.ndarray, full_scale: float, t: float = 0.0, seed: int = 0,
           full_well_e: float = 20000.0, read_noise_e: float = 8.0,
           noise: bool = True) -> np.ndarray:
    """I/F image (H, W) float32 -> uint16 counts (65535 = ``full_scale`` I/F).

    Photon noise (Gaussian approximation of Poisson) and read noise in electrons, seeded by
    (seed, t in microseconds): a pose at a time always gives the same frame.
    """
    if full_scale <= 0:
        raise ValueError(f"full_scale must be > 0, got {full_scale}")
    rad = np.ascontiguousarray(radiance, dtype=np.float32)
    if rad.ndim != 2:
        raise ValueError(f"radiance must be 2-D, got shape {rad.shape}")
    key = (int(seed) * 0x9E3779B97F4A7C15 + int(round(t * 1e6))) & 0xFFFFFFFFFFFFFFFF
    out = np.empty(rad.shape, np.uint16)
    _expose(rad, float(full_well_e / full_scale), np.uint64(key), float(read_noise_e ** 2),
            float(65535.0 / full_well_e), bool(noise), out)
    return out
