"""Surface below the finest cell: quantised heights smoothed below their step, and procedural
detail that continues the DEM's own spectrum, for the last hundreds of metres of a descent.

Quantised heights (the LOLA Kepler DEM stores whole half metres) render as terraces under a
low sun. ``dequantise`` replaces them by the smoothest surface that still rounds to the
stored values: alternating a Gaussian smoothing with the projection back into each
sample's quantisation interval [h - q/2, h + q/2] (projections onto convex sets); nothing the
DEM says is lost, the steps are.

Under a bilinear 0.3 m grid the last 100 m of a descent show the grid itself (creases along
every cell edge). ``detail_layer`` makes a finer layer over a square around the touchdown
point: the bicubic surface of the finest layer (no creases) plus fractal noise whose power
spectrum P(k) = A k^-beta continues the one of the DEM (fitted to its radially averaged
spectrum in the two octaves below half its Nyquist frequency, beta kept within 2..4, the
range of self-affine terrain, Hurst exponent 0..1), only at wavelengths shorter
than the DEM's cell, drawn from a generator seeded by ``seed`` (the same seed, the same
surface). Both are tapered to zero over the square's border band, where the layer is
exactly the bilinear surface it lies on: no seam.
"""

from __future__ import annotations

import math

import numpy as np

from .scene import Layer, sample_bilinear


def quantisation_step(h: np.ndarray, max_samples: int = 200_000) -> float:
    """The step q (m) all finite heights of ``h`` are whole multiples of, or 0 when they are
    not quantised (or the step is below 1 cm)."""
    v = np.asarray(h, np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size < 16:
        return 0.0
    if v.size > max_samples:
        v = v[:: v.size // max_samples]
    d = np.diff(np.unique(v))
    d = d[d > 1e-6]
    if d.size == 0:
        return 0.0
    q = float(np.min(d))
    if q < 0.01:
        return 0.0
    r = v / q
    return q if np.abs(r - np.round(r)).max() < 1e-3 else 0.0


def dequantise(h: np.ndarray, q: float, sigma_px: float = 0.7, iters: int = 100) -> np.ndarray:
    """(rows, cols) float32 heights quantised to steps of ``q`` metres -> a smooth surface
    within q/2 of every stored height (see the module docstring); NaN stays NaN."""
    from scipy.ndimage import gaussian_filter

    h0 = np.asarray(h, np.float64)
    ok = np.isfinite(h0)
    lo, hi = h0 - 0.5 * q, h0 + 0.5 * q
    fill = np.where(ok, h0, np.nanmean(h0))
    z = fill.copy()
    for _ in range(iters):
        z = gaussian_filter(z, sigma_px, mode="nearest")
        z = np.where(ok, np.clip(z, lo, hi), z)
    return np.where(ok, z, np.nan).astype(np.float32)


def radial_spectrum(h: np.ndarray, res: float) -> tuple[np.ndarray, np.ndarray]:
    """(k cycles/m, P m^2 m^2) radially averaged power spectral density of a (n, n) height
    patch (plane removed, Hann window), k from 1/(n res) to the Nyquist 1/(2 res)."""
    n = min(h.shape)
    z = np.asarray(h[:n, :n], np.float64)
    yy, xx = np.mgrid[0:n, 0:n]
    A = np.column_stack([xx.ravel(), yy.ravel(), np.ones(n * n)])
    coef, *_ = np.linalg.lstsq(A, z.ravel(), rcond=None)
    z = z - (A @ coef).reshape(n, n)
    w = np.outer(np.hanning(n), np.hanning(n))
    F = np.fft.fftshift(np.fft.fft2(z * w))
    P = np.abs(F) ** 2 * res * res / (w**2).sum()
    k = np.fft.fftshift(np.fft.fftfreq(n, res))
    K = np.hypot(*np.meshgrid(k, k))
    dk = 1.0 / (n * res)
    bins = np.arange(1, n // 2) * dk
    idx = np.digitize(K.ravel(), bins)
    sums = np.bincount(idx, P.ravel(), len(bins) + 1)
    cnt = np.bincount(idx, minlength=len(bins) + 1)
    kc = 0.5 * (bins[:-1] + bins[1:])
    return kc, sums[1 : len(bins)] / np.maximum(cnt[1 : len(bins)], 1)


BETA_RANGE = (2.0, 4.0)  # 2 + 2H for Hurst exponents H of 0 .. 1


def spectrum_fit(h: np.ndarray, res: float, beta_range=BETA_RANGE) -> tuple[float, float]:
    """(beta, A) of P(k) = A k^-beta fitted in log-log to the two octaves below half the
    Nyquist frequency of a height patch at ``res`` m (``radial_spectrum``; the last octave
    of a fused or resampled DEM is smoothed), beta clipped to ``beta_range`` (the range of
    self-affine terrain) and A then set so that the law meets the fit at half the Nyquist."""
    k, P = radial_spectrum(h, res)
    kn = 0.5 / res
    m = (k >= kn / 8) & (k <= kn / 2) & (P > 0)
    if m.sum() < 3:
        raise ValueError(f"a {h.shape} patch is too small to fit its spectrum")
    slope, icpt = np.polyfit(np.log(k[m]), np.log(P[m]), 1)
    beta = float(np.clip(-slope, *beta_range))
    p_half = math.exp(icpt) * (kn / 2) ** slope
    return beta, p_half * (kn / 2) ** beta


def fractal_noise(n: int, res: float, beta: float, A: float, k_min: float, seed: int) -> np.ndarray:
    """(n, n) float64 Gaussian random surface (m) at ``res`` m with the power spectral density
    A k^-beta for k > ``k_min`` (cycles/m) and none below; deterministic in ``seed``."""
    rng = np.random.default_rng(seed)
    k = np.fft.fftfreq(n, res)
    K = np.hypot(*np.meshgrid(k, k))
    amp = np.zeros_like(K)
    band = K > k_min
    # a smooth onset over a quarter octave, not a brick wall (no ringing around features)
    onset = np.clip((K[band] / k_min - 1.0) / 0.19, 0.0, 1.0) if k_min > 0 else 1.0
    amp[band] = np.sqrt(A * K[band] ** -beta) * onset
    white = np.fft.fft2(rng.standard_normal((n, n)))
    # white noise has unit power per sample: scale to the PSD per (cycles/m)^2
    return np.real(np.fft.ifft2(white * amp)) / res


def _taper(n: int, band: int) -> np.ndarray:
    r = np.ones(n)
    if band > 0:
        t = 0.5 - 0.5 * np.cos(np.pi * np.arange(band) / band)
        r[:band] = t
        r[n - band :] = t[::-1]
    return np.outer(r, r)


def detail_layer(
    src: Layer,
    centre_xy: tuple[float, float],
    size_m: float,
    factor: int = 4,
    seed: int = 0,
    priority: int | None = None,
) -> Layer:
    """A layer ``factor`` times finer than ``src`` over the square of side ``size_m`` centred
    on ``centre_xy`` (clipped to ``src``): bicubic ``src`` plus fractal detail below its
    cell (module docstring), tapered to the bilinear ``src`` over the outer eighth."""
    from scipy.interpolate import RectBivariateSpline

    if factor < 2:
        raise ValueError(f"detail factor must be >= 2, got {factor}")
    res = src.res / factor
    xmin, xmax, ymin, ymax = src.box
    half = 0.5 * size_m
    # on the source's grid lines: the fine bilinear cells then lie inside coarse ones, and
    # the border band reproduces the coarse bilinear surface exactly

    def snap(v, o):
        return o + math.ceil((v - o) / src.res) * src.res

    x0 = snap(max(xmin + 2 * src.res, centre_xy[0] - half), src.x0)
    x1 = min(xmax - 2 * src.res, centre_xy[0] + half)
    y0 = max(ymin + 2 * src.res, centre_xy[1] - half)
    y1 = (
        src.y0
        - math.ceil((src.y0 - min(ymax - 2 * src.res, centre_xy[1] + half)) / src.res) * src.res
    )
    n = int(min(x1 - x0, y1 - y0) / res)
    if n < 32:
        raise ValueError(
            f"the detail square of {size_m} m around {centre_xy} leaves {n} "
            f"samples inside the {src.name} layer"
        )
    xs = x0 + np.arange(n) * res
    ys = y1 - np.arange(n) * res  # north up, as the layers
    # the source samples the square covers (and a margin for the spline)
    c0 = max(int((x0 - src.x0) / src.res) - 3, 0)
    c1 = min(int((x0 + n * res - src.x0) / src.res) + 4, src.height.shape[1])
    r0 = max(int((src.y0 - y1) / src.res) - 3, 0)
    r1 = min(int((src.y0 - (y1 - n * res)) / src.res) + 4, src.height.shape[0])
    patch = np.asarray(src.height[r0:r1, c0:c1], np.float64)
    px = src.x0 + np.arange(c0, c1) * src.res
    py = src.y0 - np.arange(r0, r1) * src.res
    spline = RectBivariateSpline(py[::-1], px, patch[::-1], kx=3, ky=3)
    cubic = spline(ys[::-1], xs)[::-1]
    X, Y = np.meshgrid(xs, ys)
    lin = sample_bilinear(src.height, src.x0, src.y0, src.res, X, Y).astype(np.float64)
    beta, A = spectrum_fit(patch, src.res)
    noise = fractal_noise(n, res, beta, A, 0.5 / src.res, seed)
    w = _taper(n, max(n // 8, 1))
    h = lin + w * (cubic - lin + noise)
    return Layer(
        f"{src.name}+detail",
        src.priority + 1 if priority is None else priority,
        res,
        float(xs[0]),
        float(ys[0]),
        h.astype(np.float32),
    )
