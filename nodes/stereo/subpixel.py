"""Sub-pixel refinement from the matching cost, after SGM has chosen the integer disparity.

The aggregated SGM costs around the winner are shaped by the smoothness penalties as much as
by the images, and a fit through them locks onto whole pixels (the disparity error shows as
rings where the terrain crosses integer disparities). Fitting instead the raw Census cost
summed over a small window (box, (2r + 1)^2 pixels) at d - 1, d, d + 1 halves the
disparity error on the testbed (see tests/stereo/test_sim.py and the bench).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from nodes.stereo._simd import add_, sub_


@nb.njit(cache=True, nogil=True)
def _box_refine(cost, r, disp, d0):
    """Window sums of cost over (2r+1)^2 pixels (clamped at the borders), int16 in the _simd
    intrinsics (vectorised along k), row by row in a ring of horizontal sums; each finished
    row refines its pixels at once (_refine_pixel), so no summed volume is stored."""
    h, w, nd = cost.shape
    n = 2 * r + 1
    ring = np.zeros((n, w, nd), np.int16)  # horizontal sums of the window's rows
    col = np.zeros((w, nd), np.int16)  # their running vertical sum
    acc = np.zeros(nd, np.int16)
    for yy in range(h + r):
        if yy < h:
            slot = yy % n
            if yy >= n:
                # the row leaving the vertical window
                for x in range(w):
                    for k in range(nd):
                        col[x, k] = sub_(col[x, k], ring[slot, x, k])
            acc[:] = 0
            for x in range(min(r, w)):
                for k in range(nd):
                    acc[k] = add_(acc[k], np.int16(cost[yy, x, k]))
            for x in range(w):
                if x + r < w:
                    for k in range(nd):
                        acc[k] = add_(acc[k], np.int16(cost[yy, x + r, k]))
                if x - r - 1 >= 0:
                    for k in range(nd):
                        acc[k] = sub_(acc[k], np.int16(cost[yy, x - r - 1, k]))
                for k in range(nd):
                    ring[slot, x, k] = acc[k]
                    col[x, k] = add_(col[x, k], acc[k])
        elif yy - n >= 0:
            slot = yy % n
            for x in range(w):
                for k in range(nd):
                    col[x, k] = sub_(col[x, k], ring[slot, x, k])
            ring[slot] = 0
        y = yy - r
        if y >= 0:
            for x in range(w):
                _refine_pixel(disp, col, y, x, d0, nd)


@nb.njit(cache=True, nogil=True, inline="always")
def _refine_pixel(disp, col, y, x, d0, nd):
    d = disp[y, x]
    if np.isnan(d):
        return
    di = int(np.floor(d + 0.5))
    k = d0 + nd - 1 - di  # the volume is disparity-descending
    if k < 1 or k > nd - 2:
        return
    c0 = np.int32(col[x, k])
    cm = np.int32(col[x, k + 1])  # disparity di - 1
    cp = np.int32(col[x, k - 1])  # disparity di + 1
    if c0 > cm or c0 > cp:
        return  # not a local minimum here: keep SGM's
    den = max(cm, cp) - c0
    disp[y, x] = di + (0.5 * (cm - cp) / den if den > 0 else 0.0)


def refine_subpixel(
    disp: np.ndarray, cost: np.ndarray, min_disparity: int, radius: int = 3
) -> np.ndarray:
    """Sub-pixel disparity from the matching cost, in place.

    disp: (H, W) float32 pixels, NaN invalid (left unchanged); cost: (H, W, D) uint8
    disparity-descending volume (``hamming_cost(..., descending=True)``) whose index k is
    disparity ``min_disparity + D - 1 - k``; radius: window half-size in pixels (cost sums
    up to (2r + 1)^2 255 must fit int16: r <= 5).
    Equiangular lines through the window costs at d - 1, d, d + 1 of the rounded d.
    """
    if not 0 <= radius <= 5:
        raise ValueError(f"refine_subpixel: radius must be 0..5 pixels, got {radius}")
    if (
        cost.ndim != 3
        or cost.dtype != np.uint8
        or cost.shape[:2] != disp.shape
        or disp.dtype != np.float32
    ):
        raise ValueError(
            f"refine_subpixel: need disp (H, W) float32 and cost (H, W, D) uint8, got "
            f"{disp.dtype} {disp.shape} and {cost.dtype} {cost.shape}"
        )
    _box_refine(np.ascontiguousarray(cost), int(radius), disp, int(min_disparity))
    return disp


@nb.njit(cache=True, nogil=True, inline="always")
def _cubic(row, xs):
    """Keys' cubic convolution (a = -1/2) of ``row`` at ``xs`` and its derivative; (nan, 0)
    within two samples of the ends."""
    x0 = int(np.floor(xs))
    if x0 < 1 or x0 + 2 >= row.size:
        return np.nan, 0.0
    f = xs - x0
    pm, p0, p1, p2 = row[x0 - 1], row[x0], row[x0 + 1], row[x0 + 2]
    c1 = 0.5 * (p1 - pm)
    c2 = pm - 2.5 * p0 + 2.0 * p1 - 0.5 * p2
    c3 = 1.5 * (p0 - p1) + 0.5 * (p2 - pm)
    return p0 + f * (c1 + f * (c2 + f * c3)), c1 + f * (2.0 * c2 + 3.0 * f * c3)


@nb.njit(cache=True, nogil=True)
def _lk_refine(disp, L, R, r, iterations, max_shift, min_texture, max_spread, out):
    """Gauss-Newton on (d, b) per pixel: L(y, x + j) ~ R(y, x + j - d) + b over the
    (2r+1)^2 window; results into ``out`` (a copy of disp: every window reads the start)."""
    h, w = disp.shape
    n = (2 * r + 1) * (2 * r + 1)
    for y in range(r, h - r):
        for x in range(r, w - r):
            d_init = disp[y, x]
            if np.isnan(d_init):
                continue
            s = 0.0
            ss = 0.0
            lo = hi = d_init
            for i in range(-r, r + 1):
                for j in range(-r, r + 1):
                    v = L[y + i, x + j]
                    s += v
                    ss += v * v
                    dn = disp[y + i, x + j]
                    if not dn >= lo:  # NaN too: a hole or an edge in the window
                        lo = -np.inf if np.isnan(dn) else dn
                    if dn > hi:
                        hi = dn
            if ss / n - (s / n) ** 2 < min_texture or hi - lo > max_spread:
                continue  # too little texture, or a disparity step: keep the start
            d = np.float64(d_init)
            b = 0.0
            ok = True
            for _ in range(iterations):
                # residual e = L - R(x - d) - b; d e / d d = g (R's slope), d e / d b = -1
                hgg = hg = 0.0
                eg = es = 0.0
                for i in range(-r, r + 1):
                    row = R[y + i]
                    for j in range(-r, r + 1):
                        rv, g = _cubic(row, x + j - d)
                        if np.isnan(rv):
                            ok = False
                            break
                        e = L[y + i, x + j] - rv - b
                        hgg += g * g
                        hg += g
                        eg += e * g
                        es += e
                    if not ok:
                        break
                det = hgg * n - hg * hg
                if not ok or not det > 1e-9:
                    ok = False
                    break
                # normal equations of min sum (e + g dd - db)^2
                step = min(max(-(eg * n - hg * es) / det, -0.5), 0.5)
                d += step
                b += (hgg * es - hg * eg) / det
                if abs(d - d_init) > max_shift:
                    ok = False
                    break
                if abs(step) < 1e-3:
                    break
            if ok:
                out[y, x] = d


def refine_continuous(
    disp: np.ndarray,
    left: np.ndarray,
    right: np.ndarray,
    radius: int = 1,
    iterations: int = 6,
    max_shift: float = 0.5,
    min_texture: float = 25.0,
    max_spread: float = 1.0,
) -> np.ndarray:
    """Sub-pixel disparity by least squares on the images themselves, in place.

    disp: (H, W) float32 left disparity in pixels (NaN invalid, left unchanged), the start
    (e.g. ``refine_subpixel``'s); left, right: (H, W) rectified grey images (grey levels).
    Per pixel, Gauss-Newton on the disparity d and an offset b of the right image: minimise
    the sum over the (2r + 1)^2 window of (L(y, x') - R(y, x' - d) - b)^2, R interpolated
    along its row by Keys' cubic convolution (the linear interpolant pulls the fit towards
    whole pixels). The window, not the Census cost's, is what the DEM's sharpness is then
    made of. A pixel whose window has a grey-level variance below ``min_texture`` (grey
    levels^2) or whose start disparity spans more than ``max_spread`` px over the window (a
    step: the window would mix two surfaces), whose fit moves more than ``max_shift`` px from
    the start, reaches the image ends or degenerates keeps the start.
    """
    if disp.dtype != np.float32 or disp.ndim != 2:
        raise ValueError(f"refine_continuous: need disp (H, W) float32, got {disp.dtype}")
    if left.shape != disp.shape or right.shape != disp.shape:
        raise ValueError(
            f"refine_continuous: images {left.shape} / {right.shape} do not match the "
            f"disparity {disp.shape}"
        )
    if not 1 <= radius <= 7:
        raise ValueError(f"refine_continuous: radius must be 1..7 pixels, got {radius}")
    L = np.ascontiguousarray(left, np.float64)
    R = np.ascontiguousarray(right, np.float64)
    out = disp.copy()
    _lk_refine(
        disp,
        L,
        R,
        int(radius),
        int(iterations),
        float(max_shift),
        float(min_texture),
        float(max_spread),
        out,
    )
    disp[:] = out
    return disp
