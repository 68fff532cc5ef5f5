"""Sun horizon maps: the fraction of the solar disc seen from each DEM sample.

The sun is fixed during a descent, so shadows are computed once per layer instead of
casting a shadow ray per pixel and frame. The layer is rotated so that the sun azimuth
runs along the rows, and each row is swept from the sun side with an upper convex hull of
the terrain already passed: the hull vertex of greatest slope seen from a sample is its
horizon toward the sun (amortised O(n) per row, exact for the rotated profile). Terrain
beyond the layer (the coarser layers under it) enters each row first, as far samples, so
that a crater rim outside a landing-site tile still shades it.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numba import njit, prange

SUN_RADIUS_DEG = 0.267  # angular radius of the solar disc seen from the Moon


@njit(cache=True, parallel=True)
def _sweep(canvas, far, res, far_step, c_lo, c_hi, tan_lo, tan_hi, lit):
    """Per row of ``canvas`` (sun toward +col): lit fraction from the horizon slope."""
    n_rows, n_cols = canvas.shape
    n_far = far.shape[1]
    for r in prange(n_rows):
        lo = c_lo[r]
        hi = c_hi[r]
        if hi < lo:
            for c in range(n_cols):
                lit[r, c] = 1.0
            continue
        xs = np.empty(n_far + n_cols)
        hs = np.empty(n_far + n_cols)
        top = 0
        x_end = hi * res
        for k in range(n_far - 1, -1, -1):  # far to near
            h = far[r, k]
            if not math.isfinite(h):
                continue
            x = x_end + (k + 1) * far_step
            while top >= 2 and (hs[top - 1] - h) * (xs[top - 2] - x) <= (hs[top - 2] - h) * (
                xs[top - 1] - x
            ):
                top -= 1
            xs[top] = x
            hs[top] = h
            top += 1
        for c in range(hi, lo - 1, -1):
            h = canvas[r, c]
            if not math.isfinite(h):
                lit[r, c] = 1.0
                continue
            x = c * res
            # pop hull vertices hidden behind the next one as seen from x (slope comparison
            # by cross-multiplication: both distances are positive)
            while top >= 2 and (hs[top - 1] - h) * (xs[top - 2] - x) <= (hs[top - 2] - h) * (
                xs[top - 1] - x
            ):
                top -= 1
            if top == 0:
                lit[r, c] = 1.0
            else:
                t = (hs[top - 1] - h) / (xs[top - 1] - x)
                if t <= tan_lo:
                    lit[r, c] = 1.0
                elif t >= tan_hi:
                    lit[r, c] = 0.0
                else:
                    # linear in elevation across the disc
                    lo_a = math.atan(tan_lo)
                    hi_a = math.atan(tan_hi)
                    lit[r, c] = (hi_a - math.atan(t)) / (hi_a - lo_a)
            xs[top] = x
            hs[top] = h
            top += 1
        # the 1-px rim outside the valid run takes the edge value (for the warp back)
        for c in range(0, lo):
            lit[r, c] = lit[r, lo]
        for c in range(hi + 1, n_cols):
            lit[r, c] = lit[r, hi]


def lit_fraction(
    height: np.ndarray,
    res: float,
    sun_az_deg: float,
    sun_el_deg: float,
    far_sampler=None,
    far_step: float | None = None,
    far_max_m: float = 0.0,
    origin: tuple[float, float] = (0.0, 0.0),
    sun_radius_deg: float = SUN_RADIUS_DEG,
) -> np.ndarray:
    """Fraction of the solar disc above the horizon at each sample of a heightfield.

    height: (rows, cols) float32 metres, samples at x = x0 + col*res, y = y0 - row*res
        (north up), no NaN; ``origin`` = (x0, y0), the centre of sample (0, 0).
    sun_az_deg: azimuth clockwise from north (grid +y); sun_el_deg: elevation of the disc
        centre above the local horizontal.
    far_sampler: optional ``f(x, y) -> heights`` (arrays of metres, NaN where unknown) for
        the terrain beyond the layer, sampled every ``far_step`` metres out to ``far_max_m``.
    Returns (rows, cols) float32 in [0, 1]; 0 = umbra. Self-shading by the local slope
    (cos i <= 0) is left to the photometry.
    """
    h = np.ascontiguousarray(height, dtype=np.float32)
    if h.ndim != 2 or min(h.shape) < 2:
        raise ValueError(f"height must be 2-D with at least 2x2 samples, got {h.shape}")
    if not (-90.0 < sun_el_deg < 90.0) or res <= 0:
        raise ValueError(
            f"sun elevation must be in (-90, 90) deg and res > 0 (got {sun_el_deg}, {res})"
        )
    az = math.radians(sun_az_deg)
    a = np.array([math.sin(az), -math.cos(az)])  # sun direction in (col, row)
    b = np.array([-a[1], a[0]])
    rows, cols = h.shape
    corners = np.array([[0, 0], [cols - 1, 0], [0, rows - 1], [cols - 1, rows - 1]], float)
    ca, cb = corners @ a, corners @ b
    t = ca.min() * a + cb.min() * b
    W = int(math.ceil(ca.max() - ca.min())) + 2
    H = int(math.ceil(cb.max() - cb.min())) + 2
    to_src = np.array([[a[0], b[0], t[0]], [a[1], b[1], t[1]]])  # canvas (c', r') -> (col, row)
    canvas = cv2.warpAffine(
        h,
        to_src,
        (W, H),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=float("nan"),
    )
    valid = np.isfinite(canvas)
    any_row = valid.any(axis=1)
    c_lo = np.where(any_row, valid.argmax(axis=1), 0).astype(np.int64)
    c_hi = np.where(any_row, W - 1 - valid[:, ::-1].argmax(axis=1), -1).astype(np.int64)
    del valid
    if far_sampler is not None and far_max_m > 0 and far_step:
        n_far = int(min(math.ceil(far_max_m / far_step), 20000))
        k = np.arange(1, n_far + 1) * (far_step / res)
        cc = c_hi[:, None] + k[None, :]
        rr = np.broadcast_to(np.arange(H, dtype=float)[:, None], cc.shape)
        col = to_src[0, 0] * cc + to_src[0, 1] * rr + to_src[0, 2]
        row = to_src[1, 0] * cc + to_src[1, 1] * rr + to_src[1, 2]
        far = far_sampler(origin[0] + col * res, origin[1] - row * res).astype(np.float32)
        far[~any_row] = np.nan
        del cc, rr, col, row
    else:
        far = np.full((H, 1), np.nan, np.float32)
        far_step = 1.0
    el = math.radians(sun_el_deg)
    r_sun = math.radians(sun_radius_deg)
    lit_c = np.empty_like(canvas)
    _sweep(
        canvas,
        far,
        float(res),
        float(far_step),
        c_lo,
        c_hi,
        math.tan(el - r_sun),
        math.tan(el + r_sun),
        lit_c,
    )
    del canvas, far
    to_canvas = cv2.invertAffineTransform(to_src)
    out = cv2.warpAffine(
        lit_c,
        to_canvas,
        (cols, rows),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return np.clip(out, 0.0, 1.0, out=out)
