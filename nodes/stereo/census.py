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

from nodes.stereo._simd import or_, shl_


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
def _census(pad, h, w, wh, ww, thr, mean):
    # one window offset at a time over a whole row: the inner loop runs along x and
    # vectorises (8 codes an instruction), where a per-pixel window loop stays scalar
    out = np.empty((h, w), np.uint64)
    ry, rx = wh // 2, ww // 2
    n = wh * ww
    one8 = np.uint8(1)
    for y in nb.prange(h):
        ref = np.empty(w, np.int32)
        ref8 = np.empty(w, np.uint8)
        byte = np.empty(w, np.uint8)
        code = np.zeros(w, np.uint64)
        if mean:
            ref[:] = 0
            for dy in range(wh):
                for dx in range(ww):
                    for x in range(w):
                        ref[x] += np.int32(pad[y + dy, x + dx])
            # v < mean  <=>  n v < sum: an integer test, no rounding
            for dy in range(wh):
                for dx in range(ww):
                    for x in range(w):
                        bit = np.uint64(np.int32(pad[y + dy, x + dx]) * n < ref[x])
                        code[x] = (code[x] << np.uint64(1)) | bit
        else:
            # uint8 lanes (64 pixels an instruction): 8 comparisons gather in a byte, each
            # byte then goes to its place in the code
            for x in range(w):
                ref8[x] = np.uint8(max(np.int32(pad[y + ry, x + rx]) - thr, 0))
            nbit = 0
            byte[:] = 0
            for dy in range(wh):
                for dx in range(ww):
                    if dy == ry and dx == rx:
                        continue
                    for x in range(w):
                        byte[x] = or_(shl_(byte[x], one8), np.uint8(pad[y + dy, x + dx] < ref8[x]))
                    nbit += 1
                    if nbit % 8 == 0 or nbit == n - 1:
                        sh = np.uint64(8 if nbit % 8 == 0 else nbit % 8)
                        for x in range(w):
                            code[x] = (code[x] << sh) | np.uint64(byte[x])
                        byte[:] = 0
        out[y] = code
    return out


def census_transform(
    image: np.ndarray,
    window: tuple[int, int] = (9, 7),
    *,
    threshold: int = 0,
    variant: str = "center",
) -> np.ndarray:
    """Census codes of a grey image.

    image: (H, W) uint8 (or any integer/float image with grey values up to 255).
    window: (width, height) in pixels, both odd, width * height <= 64 (65 for "center").
    threshold: grey levels; for ``variant="center"`` a bit is set where
        ``I(q) < I(p) - threshold``. Ignored for ``variant="mean"``.
    Returns (H, W) uint64 codes; the image border is replicated.
    """
    img = np.asarray(image)
    if img.ndim != 2 or img.size == 0:
        raise ValueError(
            f"census_transform needs a non-empty 2-D grey image, got shape {img.shape}"
        )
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
    pad = cv2.copyMakeBorder(
        np.ascontiguousarray(img), wh // 2, wh // 2, ww // 2, ww // 2, cv2.BORDER_REPLICATE
    )
    h, w = img.shape
    return _census(pad, h, w, wh, ww, int(threshold), variant == "mean")


@nb.njit(cache=True, parallel=True, nogil=True)
def _hamming_volume(cl, cr, d0, nd, invalid, descending, out):
    h, w = cl.shape
    for y in nb.prange(h):
        for x in range(w):
            a = cl[y, x]
            if descending:
                # k -> right column x - (d0 + nd - 1 - k) = o + k runs forward: vectorises
                o = x - d0 - nd + 1
                k0 = min(max(0, -o), nd)
                k1 = max(min(nd, w - o), k0)
                for k in range(k0):
                    out[y, x, np.uint64(k)] = invalid
                for k in range(k0, k1):
                    # (unsigned indices: no negative-index wrap-around in the vector loop)
                    out[y, x, np.uint64(k)] = np.uint8(popcount64(a ^ cr[y, np.uint64(o + k)]))
                for k in range(k1, nd):
                    out[y, x, np.uint64(k)] = invalid
            else:
                for k in range(nd):
                    xr = x - d0 - k
                    if xr >= 0 and xr < w:
                        out[y, x, k] = np.uint8(popcount64(a ^ cr[y, xr]))
                    else:
                        out[y, x, k] = invalid
    return out


def hamming_cost(
    census_left: np.ndarray,
    census_right: np.ndarray,
    n_disparities: int,
    min_disparity: int = 0,
    invalid_cost: int = 255,
    descending: bool = False,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Matching cost volume: Hamming distance between left and shifted right Census codes.

    census_left, census_right: (H, W) uint64 from ``census_transform``.
    Left pixel (y, x) at disparity ``d = min_disparity + k`` matches right pixel (y, x - d).
    Returns (H, W, n_disparities) uint8, ``invalid_cost`` where x - d falls outside the image;
    with ``descending`` the last axis runs from the largest disparity down (``d = min_disparity
    + n_disparities - 1 - k``, the layout ``sgm`` works in). ``out``: an (H, W, D) uint8
    C-contiguous array to reuse (a replica matches many pairs of one size: no page faults).
    """
    cl = np.ascontiguousarray(census_left, dtype=np.uint64)
    cr = np.ascontiguousarray(census_right, dtype=np.uint64)
    if cl.ndim != 2 or cl.shape != cr.shape:
        raise ValueError(
            f"census codes must be two 2-D arrays of one shape, got {cl.shape} and {cr.shape}"
        )
    if n_disparities < 1:
        raise ValueError(f"n_disparities must be >= 1, got {n_disparities}")
    shape = cl.shape + (int(n_disparities),)
    if out is None:
        out = np.empty(shape, np.uint8)
    elif out.shape != shape or out.dtype != np.uint8 or not out.flags.c_contiguous:
        raise ValueError(f"out must be a C-contiguous uint8 array of shape {shape}")
    return _hamming_volume(
        cl,
        cr,
        int(min_disparity),
        int(n_disparities),
        np.uint8(invalid_cost),
        bool(descending),
        out,
    )
