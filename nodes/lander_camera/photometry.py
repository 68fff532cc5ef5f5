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
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

AMBIENT = 1e-3  # diffuse irradiance in the shadows / solar irradiance (see above)


@dataclass(frozen=True)
class Sensor:
    """The detector behind the optics: electrons from I/F, noise, gain, bit depth, blur.

    Guarantee: the defaults give the frames of ``expose(rad, full_scale)`` bit for bit (a
    16-bit full scale at the full well). ``e_per_if_s``: electrons per second of exposure
    at I/F = 1 (aperture, pixel area, quantum efficiency and the solar irradiance in one
    figure), used when the exposure is a time; ``gain_dn_per_e``: None = the full well at
    the largest count; ``psf_sigma_px``: a Gaussian point spread (0 = none).
    """

    full_well_e: float = 20000.0
    read_noise_e: float = 8.0
    bit_depth: int = 16
    gain_dn_per_e: float | None = None
    psf_sigma_px: float = 0.0
    e_per_if_s: float = 3.0e8
    noise: bool = True

    def __post_init__(self):
        bad = []
        if not (self.full_well_e > 0 and math.isfinite(self.full_well_e)):
            bad.append(f"full_well_e must be > 0, got {self.full_well_e}")
        if not (self.read_noise_e >= 0 and math.isfinite(self.read_noise_e)):
            bad.append(f"read_noise_e must be >= 0, got {self.read_noise_e}")
        if not (isinstance(self.bit_depth, int) and 1 <= self.bit_depth <= 16):
            bad.append(f"bit_depth must be an integer in 1..16, got {self.bit_depth!r}")
        if self.gain_dn_per_e is not None and not (
            self.gain_dn_per_e > 0 and math.isfinite(self.gain_dn_per_e)
        ):
            bad.append(f"gain_dn_per_e must be > 0, got {self.gain_dn_per_e}")
        if not (0.0 <= self.psf_sigma_px <= 50.0):
            bad.append(f"psf_sigma_px must be in [0, 50], got {self.psf_sigma_px}")
        if not (self.e_per_if_s > 0 and math.isfinite(self.e_per_if_s)):
            bad.append(f"e_per_if_s must be > 0, got {self.e_per_if_s}")
        if bad:
            raise ValueError("; ".join(bad))

    @property
    def max_dn(self) -> int:
        return (1 << self.bit_depth) - 1

    @property
    def dn_per_e(self) -> float:
        return (
            self.gain_dn_per_e if self.gain_dn_per_e is not None else self.max_dn / self.full_well_e
        )


_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLD = np.uint64(0x9E3779B97F4A7C15)


@njit(cache=True, inline="always")
def _mix64(z):
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


@njit(cache=True, parallel=True, fastmath=True)
def _expose(rad, gain, key, read_var, dn_per_e, full_well, max_dn, noise, out):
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
                acc = float(
                    (r & m)
                    + ((r >> np.uint64(16)) & m)
                    + ((r >> np.uint64(32)) & m)
                    + (r >> np.uint64(48))
                )
                z = (acc * (1.0 / 65536.0) - 2.0 + 2.0 / 65536.0) * 1.7320508075688772
                e += math.sqrt(e + read_var) * z
            if e > full_well:
                e = full_well
            dn = e * dn_per_e + 0.5
            if dn < 0.0:
                dn = 0.0
            elif dn > max_dn:
                dn = max_dn
            out[y, x] = np.uint16(dn)


def auto_exposure(
    radiance: np.ndarray,
    percentile: float = 99.5,
    fill: float = 0.85,
    min_full_scale: float = 0.02,
    floor: float = 0.0,
) -> float:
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


def expose(
    radiance: np.ndarray,
    full_scale: float,
    t: float = 0.0,
    seed: int = 0,
    full_well_e: float = 20000.0,
    read_noise_e: float = 8.0,
    noise: bool = True,
    sensor: Sensor | None = None,
) -> np.ndarray:
    """I/F image (H, W) float32 -> uint16 counts (``full_scale`` I/F fills the full well).

    Photon noise (Gaussian approximation of Poisson) and read noise in electrons, seeded by
    (seed, t in microseconds): a pose at a time always gives the same frame. ``sensor``
    (``Sensor``) replaces full_well_e, read_noise_e and noise, and adds its gain, bit depth
    (counts up to 2^bits - 1) and point spread; the well clips at full_well_e.
    """
    if full_scale <= 0:
        raise ValueError(f"full_scale must be > 0, got {full_scale}")
    if sensor is None:
        sensor = Sensor(full_well_e=full_well_e, read_noise_e=read_noise_e, noise=noise)
    rad = np.ascontiguousarray(radiance, dtype=np.float32)
    if rad.ndim != 2:
        raise ValueError(f"radiance must be 2-D, got shape {rad.shape}")
    if sensor.psf_sigma_px > 0:
        import cv2

        rad = np.asarray(
            cv2.GaussianBlur(rad, (0, 0), sensor.psf_sigma_px, borderType=cv2.BORDER_REFLECT),
            np.float32,
        )
    key = (int(seed) * 0x9E3779B97F4A7C15 + int(round(t * 1e6))) & 0xFFFFFFFFFFFFFFFF
    out = np.empty(rad.shape, np.uint16)
    _expose(
        rad,
        float(sensor.full_well_e / full_scale),
        np.uint64(key),
        float(sensor.read_noise_e**2),
        float(sensor.dn_per_e),
        float(sensor.full_well_e),
        float(sensor.max_dn),
        bool(sensor.noise),
        out,
    )
    return out
