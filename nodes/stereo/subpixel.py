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
