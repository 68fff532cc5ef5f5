"""Census transform and Hamming matching cost (paper section 3.3, after Zabih & Woodfill).

The Census code of a pixel has one bit per other pixel of its window: set where that pixel
is darker than the reference. The reference is the centre pixel minus a small threshold
(``variant="center"``: a neighbour within ``threshold`` grey values of the centre gives 0,
so that sensor noise on flat sand does not flip bits) or the window mean
(``variant="mean"``, every window pixel compared, the centre included). Windows of up to
64 bits (9x7 = 63 is the default) fit one ``uint64`` per pixel.
"""
from __future__ import annotations

import cv2
import numba as nb
import numpy as np
from llvmlite import ir
from numba.core import cgutils, types
from numba.extending import intrinsic


@intrinsic
def popcount64(typingctx, x):
    """Number of set bits of a uint64 (LLVM's ctpop: one instruction with POPCNT)."""
    sig = types.uint64(types.uint64)

    def codegen(context, builder, signature, args):
        fnty = ir.FunctionType(ir.IntType(64), [ir.IntType(64)])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.ctpop.i64")
        return builder.call(fn, args)

    return sig, codegen


@nb.njit(cache=True, parallel=True, nogil=True)
def _census_center(pad, h, w, wh, ww, thr):
    out = np.empty((h, w), np.uint64)
    ry, rx = wh // 2, ww // 2
    for y in nb.prange(h):
        for x in range(w):
            ref = np.int32(pad[y + ry, x + rx]) - thr
            code = np.uint64(0)
            for dy in range(wh):
                for dx in range(ww):
                    if dy == ry and dx == rx:
                        continue
                    code = (code << np.uint64(1)) | np.uint64(np.int32(pad[y + dy, x + dx]) < ref)
            out[y, x] = code
    return out


@nb.njit(cache=True, parallel=True, nogil=True)
def _census_mean(pad, h, w, wh, ww):
    out = np.empty((h, w), np.uint64)
    n = wh * ww
    for y in nb.prange(h):
        for x in range(w):
            s = 0
            for dy in range(wh):
                for dx in range(ww):
                    s += np.int32(pad[y + dy, x + dx])
            code = np.uint64(0)
            for dy in range(wh):
                for dx in range(ww):
                    # v < mean  <=>  n v < sum: integer test, no rounding
                    code = (code << np.uint64(1)) | np.uint64(np.int32(pad[y + dy, x + dx]) * n < s)
            out[y, x] = code
    return out


def census_transform(image: np.ndarray, window: tuple[int, int] = (9, 7), *,
                     threshold: int = 0, variant: str = "center") -> np.ndarray:
    """Census codes of a grey image.

    image: (H, W) uint8 (or any integer/float image with grey values up to 255).
    window: (width, height) in pixels, both odd, width * height <= 64 (65 for "center").
    threshold: grey levels; for ``variant="center"`` a bit is set where
        ``I(q) < I(p) - threshold``. Ignored for ``variant="mean"``.
    Returns (H, W) uint64 codes; the image border is replicated.
    """
    img = np.asarray(image)
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"census_transform needs a non-empty 2-D grey image, got shape {img.shape}")
    ww, wh = (int(v) for v in window)
    if ww < 1 or wh < 1 or ww % 2 == 0 or wh % 2 == 0:
        raise ValueError(f"census window must be odd (width, height), got {window}")
    nbits = ww * wh - (1 if variant == "center" else 0)
    if variant not in ("center", "mean"):
        raise ValueError(f"census variant must be 'center' or 'mean', got {variant!r}")
    if nbits > 64:
        raise ValueError(f"census window {ww}x{wh} needs {nbits} bits, at most 64 fit")
    if threshold < 0:
        raise ValueError(f"census threshold must be >= 0 grey levels, got {threshold}")
    img = np.clip(np.rint(img), 0, 255).astype(np.uint8) if img.dtype != np.uint8 else img
    pad = cv2.copyMakeBorder(np.ascontiguousarray(img), wh // 2, wh // 2, ww // 2, ww // 2,
                             cv2.BORDER_REPLICATE)
    h, w = img.shape
    if variant == "center":
        return _census_center(pad, h, w, wh, ww, int(threshold))
    return _census_mean(pad, h, w, wh, ww)


@nb.njit(cache=True, parallel=True, nogil=True)
def _hamming_volume(cl, cr, d0, nd, invalid, descending):
    h, w = cl.shape
    out = np.empty((h, w, nd), np.uint8)
    for y in nb.prange(h):
        for x in range(w):
            a = cl[y, x]
            for k in range(nd):
                xr = x - d0 - (nd - 1 - k if descending else k)
                if xr >= 0 and xr < w:
                    out[y, x, k] = np.uint8(popcount64(a ^ cr[y, xr]))
                else:
                    out[y, x, k] = invalid
    return out


def hamming_cost(census_left: np.ndarray, census_right: np.ndarray, n_disparities: int,
                 min_disparity: int = 0, invalid_cost: int = 255,
                 descending: bool = False) -> np.ndarray:
    """Matching cost volume: Hamming distance between left and shifted right Census codes.

    census_left, census_right: (H, W) uint64 from ``census_transform``.
    Left pixel (y, x) at disparity ``d = min_disparity + k`` matches right pixel (y, x - d).
    Returns (H, W, n_disparities) uint8, ``invalid_cost`` where x - d falls outside the image;
    with ``descending`` the last axis runs from the largest disparity down (``d = min_disparity
    + n_disparities - 1 - k``, the layout ``sgm`` works in).
    """
    cl = np.ascontiguousarray(census_left, dtype=np.uint64)
    cr = np.ascontiguousarray(census_right, dtype=np.uint64)
    if cl.ndim != 2 or cl.shape != cr.shape:
        raise ValueError(f"census codes must be two 2-D arrays of one shape, got {cl.shape} and {cr.shape}")
    if n_disparities < 1:
        raise ValueError(f"n_disparities must be >= 1, got {n_disparities}")
    return _hamming_volume(cl, cr, int(min_disparity), int(n_disparities), np.uint8(invalid_cost),
                            bool(descending))
