"""Semi-Global Matching (Hirschmüller 2008) over 8 paths, in two raster sweeps.

The cost of every path r is aggregated as

    L_r(p, d) = C(p, d) + min(L_r(p-r, d), L_r(p-r, d+-1) + P1, min_k L_r(p-r, k) + P2(p, r))
                - min_k L_r(p-r, k)

with ``P2(p, r) = max(P1 + 1, P2 / (1 + |I(p) - I(p-r)| / p2_gamma))`` (intensity-adaptive:
weaker where the image has an edge, where depth edges are likely). The four paths that come
from the left and from above are swept top-down and their sum stored in one uint16 volume
``S``; the four others are swept bottom-up and added in place (no path volumes are kept);
then winner-take-all with sub-pixel lines or a parabola, and the right image's disparity as
the minimum along the volume's diagonal, for the left-right check. ``match`` adds Census
(``census.py``), the check, the sub-pixel refinement on the window cost (``subpixel.py``) and
speckle removal. Memory: the uint8 cost volume, one uint16 volume and row buffers: 3 H W D
bytes plus O(W D) (with ``threads=2``, 5 H W D).

Kernels: numba, one thread each (replicas use the cores); the path steps in int16 lanes
(``_simd``), the volume laid out disparity-descending so that the right image's diagonal runs
forward in memory. The whole matcher: Middlebury teddy bad-2.0 6.3 % clean, 9.4 % with the
issue's radiometric distortion (OpenCV MODE_HH 16.1 % / 20.0 %).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import cv2
import numba as nb
import numpy as np

from nodes.stereo._simd import add_, min_, or_, shl_, sub_
from nodes.stereo.census import census_transform, hamming_cost
from nodes.stereo.settings import MatchParams
from nodes.stereo.subpixel import refine_continuous, refine_subpixel

_BIG = 16383  # sentinel of the padded disparity ends: BIG + P1 must still fit int16


@nb.njit(cache=True, nogil=True, inline="always")
def _step(L, r, pp, xp, pc, xc, mp, cost, y, x, p1, p2, nd):
    """One step of path r: L[r, pc, xc, 1:nd+1] from L[r, pp, xp, :] (padded with _BIG at
    both ends, minimum mp) and cost[y, x, :]; returns the minimum of the new costs.

    All int16 (the _simd intrinsics): 16 or 32 disparities a vector instruction. Indices,
    not views: making a view costs two atomic reference counts, a dozen times a pixel."""
    m = np.int16(_BIG)
    base = add_(mp, p2)
    for k in range(nd):
        v = min_(
            min_(L[r, pp, xp, k + 1], add_(min_(L[r, pp, xp, k], L[r, pp, xp, k + 2]), p1)), base
        )
        v = sub_(add_(v, np.int16(cost[y, x, k])), mp)
        L[r, pc, xc, k + 1] = v
        m = min_(m, v)
    return m


_NO_DISP = -(1 << 30)  # disp_right where no left pixel maps


@nb.njit(cache=True, nogil=True)
def _path_buffers(w, nd):
    """L[path, parity, x + 1, k + 1] int16 and the minima M[path, parity, x + 1].

    Paths 0..2 come from the previous row (x = -1 and x = w stay zero: path starts); path 3
    runs along the row, its two pixel buffers at L[3, parity, 0]. k = -1 and nd hold _BIG.
    """
    L = np.zeros((4, 2, w + 2, nd + 2), np.int16)
    L[:, :, :, 0] = _BIG
    L[:, :, :, nd + 1] = _BIG
    M = np.zeros((3, 2, w + 2), np.int16)
    return L, M


@nb.njit(cache=True, nogil=True)
def _sweep_forward(cost, img, p1, p2tab, S):
    """Paths from the left, top-left, top and top-right; S[y, x, :] = their sum (uint16)."""
    h, w, nd = cost.shape
    L, M = _path_buffers(w, nd)
    for y in range(h):
        cur = y & 1
        prv = 1 - cur
        L[3, 1, 0, 1 : nd + 1] = 0
        mh = np.int16(0)
        for x in range(w):
            iv = np.int32(img[y, x])
            hc = x & 1
            p2 = p2tab[abs(iv - np.int32(img[y, x - 1]))] if x > 0 else p2tab[0]
            mh = _step(L, 3, 1 - hc, 0, hc, 0, mh, cost, y, x, p1, p2, nd)
            if y > 0:
                p2a = p2tab[abs(iv - np.int32(img[y - 1, x - 1]))] if x > 0 else p2tab[0]
                p2b = p2tab[abs(iv - np.int32(img[y - 1, x]))]
                p2c = p2tab[abs(iv - np.int32(img[y - 1, x + 1]))] if x < w - 1 else p2tab[0]
            else:
                p2a = p2b = p2c = p2tab[0]
            M[0, cur, x + 1] = _step(
                L, 0, prv, x, cur, x + 1, M[0, prv, x], cost, y, x, p1, p2a, nd
            )
            M[1, cur, x + 1] = _step(
                L, 1, prv, x + 1, cur, x + 1, M[1, prv, x + 1], cost, y, x, p1, p2b, nd
            )
            M[2, cur, x + 1] = _step(
                L, 2, prv, x + 2, cur, x + 1, M[2, prv, x + 2], cost, y, x, p1, p2c, nd
            )
            for k in range(nd):
                S[y, x, k] = np.uint16(
                    add_(
                        add_(L[3, hc, 0, k + 1], L[0, cur, x + 1, k + 1]),
                        add_(L[1, cur, x + 1, k + 1], L[2, cur, x + 1, k + 1]),
                    )
                )
    return S


@nb.njit(cache=True, nogil=True)
def _sweep_backward(cost, img, p1, p2tab, S, accumulate):
    """Paths from the right, bottom-right, bottom and bottom-left: added to S in place
    (``accumulate``) or written to S (to run beside the forward sweep in another thread).

    (The same sweep as _sweep_forward mirrored; one function for both directions made LLVM
    drop the vectorisation of the path steps.)
    """
    h, w, nd = cost.shape
    L, M = _path_buffers(w, nd)
    for i in range(h):
        y = h - 1 - i
        cur = y & 1
        prv = 1 - cur
        L[3, 1, 0, 1 : nd + 1] = 0
        mh = np.int16(0)
        for j in range(w):
            # a plain range, not range(w - 1, -1, -1): LLVM vectorises the steps only so
            x = w - 1 - j
            iv = np.int32(img[y, x])
            hc = j & 1
            p2 = p2tab[abs(iv - np.int32(img[y, x + 1]))] if j > 0 else p2tab[0]
            mh = _step(L, 3, 1 - hc, 0, hc, 0, mh, cost, y, x, p1, p2, nd)
            if i > 0:
                p2a = p2tab[abs(iv - np.int32(img[y + 1, x + 1]))] if j > 0 else p2tab[0]
                p2b = p2tab[abs(iv - np.int32(img[y + 1, x]))]
                p2c = p2tab[abs(iv - np.int32(img[y + 1, x - 1]))] if x > 0 else p2tab[0]
            else:
                p2a = p2b = p2c = p2tab[0]
            M[0, cur, x + 1] = _step(
                L, 0, prv, x + 2, cur, x + 1, M[0, prv, x + 2], cost, y, x, p1, p2a, nd
            )
            M[1, cur, x + 1] = _step(
                L, 1, prv, x + 1, cur, x + 1, M[1, prv, x + 1], cost, y, x, p1, p2b, nd
            )
            M[2, cur, x + 1] = _step(
                L, 2, prv, x, cur, x + 1, M[2, prv, x], cost, y, x, p1, p2c, nd
            )
            if accumulate:
                for k in range(nd):
                    S[y, x, k] = np.uint16(
                        add_(
                            add_(
                                add_(np.int16(S[y, x, k]), L[3, hc, 0, k + 1]),
                                add_(L[0, cur, x + 1, k + 1], L[1, cur, x + 1, k + 1]),
                            ),
                            L[2, cur, x + 1, k + 1],
                        )
                    )
            else:
                for k in range(nd):
                    S[y, x, k] = np.uint16(
                        add_(
                            add_(L[3, hc, 0, k + 1], L[0, cur, x + 1, k + 1]),
                            add_(L[1, cur, x + 1, k + 1], L[2, cur, x + 1, k + 1]),
                        )
                    )
    return S


@nb.njit(cache=True, nogil=True, inline="always")
def _subpixel(cm, c0, cp, kind):
    """Offset of the minimum from the winner's disparity given the costs at d - 1, d, d + 1:
    kind 0 a parabola, 1 equiangular lines (less pixel-locking on Census/L1-like costs)."""
    if kind == 0:
        den = cm + cp - 2 * c0
        return 0.5 * (cm - cp) / den if den > 0 else 0.0
    den = max(cm, cp) - c0
    return 0.5 * (cm - cp) / den if den > 0 else 0.0


@nb.njit(cache=True, parallel=True, nogil=True)
def _winner_take_all(S, S2, two, d0, disp, disp_right, subpix):
    """Winner-take-all on the aggregated volume S (disparity-descending, cost[y, x, k] for
    d = d0 + nd - 1 - k), with parabolic sub-pixel; and the right image's winner along the
    volume's diagonal xr = x - d. With ``two``, the volume is S + S2 (the sweeps ran in two
    threads, each into its own).

    disp: (h, w) float32 sub-pixel left disparity (NaN where no disparity is possible);
    disp_right: (h, w) int32 integer disparity of the right image (_NO_DISP unknown).
    """
    h, w, nd = S.shape
    sixteen = np.int32(16)
    # best_r[xr + off]: right pixels xr = x - d from -(d0 + nd - 1) to w - 1 - d0
    off = max(0, d0 + nd - 1)
    nb_r = off + w + max(0, -d0) + 1
    for y in nb.prange(h):
        best_r = np.full(nb_r, 0x7FFFFFFF, np.int32)
        keys = np.empty(nd, np.int32)
        for x in range(w):
            # disparity of index k: d0 + nd - 1 - k; possible where x - d >= 0
            k0 = max(0, d0 + nd - 1 - x)
            if k0 >= nd:
                disp[y, x] = np.nan
                continue
            # key = cost << 16 | k: one vectorised min gives the winner and its index, for
            # the left pixel and, along the diagonal xr = x - d, for each right pixel; with
            # the disparities descending, xr runs forward with k
            # (unsigned indices: numba's negative-index wrap-around would turn each load
            # into a scalar gather)
            kb = np.int32(0x7FFFFFFF)
            s = S[y, x]
            if two:
                s2 = S2[y, x]
                for k in range(k0, nd):
                    key = or_(
                        shl_(add_(np.int32(s[np.uint64(k)]), np.int32(s2[np.uint64(k)])), sixteen),
                        np.int32(k),
                    )
                    keys[np.uint64(k)] = key
                    kb = min_(kb, key)
            else:
                for k in range(k0, nd):
                    key = or_(shl_(np.int32(s[np.uint64(k)]), sixteen), np.int32(k))
                    keys[np.uint64(k)] = key
                    kb = min_(kb, key)
            o = x - d0 - nd + 1 + off
            for k in range(k0, nd):  # a loop of its own: together LLVM vectorises neither
                i = np.uint64(o + k)
                best_r[i] = min_(best_r[i], keys[np.uint64(k)])
            kbest = kb & 0xFFFF
            best = kb >> 16
            d = d0 + nd - 1 - kbest
            if k0 < kbest < nd - 1:
                cm = np.int32(S[y, x, kbest + 1])  # disparity d - 1
                cp = np.int32(S[y, x, kbest - 1])  # disparity d + 1
                if two:
                    cm += np.int32(S2[y, x, kbest + 1])
                    cp += np.int32(S2[y, x, kbest - 1])
                disp[y, x] = d + _subpixel(cm, best, cp, subpix)
            else:
                disp[y, x] = d
        for x in range(w):
            b = best_r[x + off]
            disp_right[y, x] = d0 + nd - 1 - (b & 0xFFFF) if b != 0x7FFFFFFF else _NO_DISP


@nb.njit(cache=True, parallel=True, nogil=True)
def _lr_check(disp, disp_right, max_diff, edge_radius, edge_spread):
    """Left-right check in place: NaN where |d_right(x - d) - d| > max_diff + 0.5 px, and
    where > 0.5 px if the left disparity spans more than ``edge_spread`` px within
    ``edge_radius`` columns (a step or an occlusion ramp; ``edge_radius`` 0: never).

    The spread is taken before the check (a row copy), so that a pixel removed does not
    change its neighbours' tolerance."""
    h, w = disp.shape
    for y in nb.prange(h):
        row = disp[y].copy() if edge_radius > 0 else disp[y]
        for x in range(w):
            d = row[x]
            if np.isnan(d):
                continue
            tol = max_diff + 0.5
            if edge_radius > 0:
                lo = d
                hi = d
                for k in range(max(0, x - edge_radius), min(w, x + edge_radius + 1)):
                    v = row[k]
                    if v < lo:  # NaN compares false
                        lo = v
                    if v > hi:
                        hi = v
                if hi - lo > edge_spread:
                    tol = 0.5
            xr = x - int(np.floor(d + 0.5))
            if xr < 0 or xr >= w or abs(disp_right[y, xr] - d) > tol:
                disp[y, x] = np.nan


def p2_table(p1: int, p2: int, p2_gamma: float) -> np.ndarray:
    """P2 as a function of the grey-value step |dI| = 0..255 (int16 table, >= P1 + 1)."""
    di = np.arange(256, dtype=np.float64)
    tab = p2 / (1.0 + di / p2_gamma) if p2_gamma > 0 else np.full(256, float(p2))
    return np.maximum(np.rint(tab), p1 + 1).astype(np.int16)


def sgm(
    cost: np.ndarray,
    image: np.ndarray,
    *,
    P1: int = 10,
    P2: int = 120,
    p2_gamma: float = 0.0,
    min_disparity: int = 0,
    descending: bool = False,
    workspace: dict | None = None,
    threads: int = 1,
    subpixel: str = "equiangular",
) -> tuple[np.ndarray, np.ndarray]:
    """8-path SGM with winner-take-all and sub-pixel interpolation.

    cost: (H, W, D) uint8 matching cost, ``cost[y, x, k]`` for disparity ``min_disparity + k``
        (``hamming_cost``); with ``descending``, ``cost[y, x, k]`` is for disparity
        ``min_disparity + D - 1 - k`` (the kernels' own layout: no copy).
        image: (H, W) uint8 left image, steers the adaptive P2.
    P1, P2: penalties in cost units for a 1-pixel and a larger disparity step; P2 is lowered
        across grey-value edges when ``p2_gamma`` (grey levels) > 0.
    workspace: a dict kept by the caller between calls, to reuse the aggregation volume.
    threads: 1, or 2 to run the two sweeps side by side (memory: one more uint16 volume).
    subpixel: "equiangular" (lines through the three costs around the winner) or "parabola".
    Returns (disparity (H, W) float32 pixels, NaN where x - d leaves the image for every d;
    right-image integer disparity (H, W) int32, < -2**29 unknown), both before any check.
    """
    cost = np.ascontiguousarray(cost)
    img = np.ascontiguousarray(image)
    if cost.ndim != 3 or cost.dtype != np.uint8:
        raise ValueError(f"cost must be an (H, W, D) uint8 volume, got {cost.dtype} {cost.shape}")
    if img.shape != cost.shape[:2] or img.dtype != np.uint8:
        raise ValueError(
            f"image must be uint8 of shape {cost.shape[:2]}, got {img.dtype} {img.shape}"
        )
    if not (0 < P1 < P2 <= 3000):  # 8 (255 + P2) must fit int16
        raise ValueError(f"SGM penalties need 0 < P1 < P2 <= 3000, got P1={P1}, P2={P2}")
    if not descending:
        cost = np.ascontiguousarray(cost[:, :, ::-1])
    h, w, nd = cost.shape
    S = _buffer(workspace, "S", (h, w, nd), np.uint16)
    tab = p2_table(P1, P2, p2_gamma)
    disp = np.empty((h, w), np.float32)
    disp_right = np.empty((h, w), np.int32)
    d0 = int(min_disparity)
    p1 = np.int16(P1)
    if subpixel not in ("parabola", "equiangular"):
        raise ValueError(f"subpixel must be 'parabola' or 'equiangular', got {subpixel!r}")
    sp = 0 if subpixel == "parabola" else 1
    if threads >= 2:
        # the two sweeps side by side, each into its own volume (one more H W D uint16)
        S2 = _buffer(workspace, "S2", (h, w, nd), np.uint16)
        with ThreadPoolExecutor(2) as pool:
            jobs = [
                pool.submit(_sweep_forward, cost, img, p1, tab, S),
                pool.submit(_sweep_backward, cost, img, p1, tab, S2, False),
            ]
            for j in jobs:
                j.result()
        _winner_take_all(S, S2, True, d0, disp, disp_right, sp)
    else:
        _sweep_forward(cost, img, p1, tab, S)
        _sweep_backward(cost, img, p1, tab, S, True)
        _winner_take_all(S, S, False, d0, disp, disp_right, sp)
    return disp, disp_right


def _buffer(workspace: dict | None, name: str, shape: tuple, dtype) -> np.ndarray:
    """An uninitialised array, reused from ``workspace`` when one of that shape is there."""
    if workspace is None:
        return np.empty(shape, dtype)
    a = workspace.get(name)
    if a is None or a.shape != shape or a.dtype != dtype:
        a = workspace[name] = np.empty(shape, dtype)
    return a


def match(
    left: np.ndarray,
    right: np.ndarray,
    n_disparities: int,
    min_disparity: int = 0,
    params: MatchParams = MatchParams(),
    workspace: dict | None = None,
) -> np.ndarray:
    """Dense left disparity of a rectified pair: Census, 8-path SGM, LR check, speckle removal.

    left, right: (H, W) uint8 grey, rectified (a scene point at left column x is at right
    column x - d, same row). Disparities searched: min_disparity .. min_disparity + n - 1.
    workspace: a dict the caller keeps between calls (one per thread) so that the volumes
    (3 H W D bytes) are allocated once, not paged in anew for every pair.
    Returns (H, W) float32 disparity in pixels, NaN where invalid.
    """
    left = np.asarray(left)
    right = np.asarray(right)
    if left.ndim != 2 or left.shape != right.shape:
        raise ValueError(
            f"match needs two grey images of one shape, got {left.shape} and {right.shape}"
        )
    if left.dtype != np.uint8 or right.dtype != np.uint8:
        raise ValueError(f"match needs uint8 images, got {left.dtype} and {right.dtype}")
    if n_disparities < 2:
        raise ValueError(f"n_disparities must be >= 2, got {n_disparities}")
    # the parallel kernels (Census, cost, WTA) follow ``threads`` too: on a loaded machine a
    # parallel region waits for its slowest thread, and replicas are the way to use cores
    before = nb.get_num_threads()
    nb.set_num_threads(max(1, min(int(params.threads), nb.config.NUMBA_NUM_THREADS)))  # type: ignore[attr-defined]
    try:
        return _match(left, right, int(n_disparities), int(min_disparity), params, workspace)
    finally:
        nb.set_num_threads(before)


def _match(left, right, n_disparities, min_disparity, params, workspace):
    p = params
    if p.prefilter_sigma > 0:
        left = cv2.GaussianBlur(left, (0, 0), p.prefilter_sigma)
        right = cv2.GaussianBlur(right, (0, 0), p.prefilter_sigma)
    cl = census_transform(
        left, p.census_window, threshold=p.census_threshold, variant=p.census_variant
    )
    cr = census_transform(
        right, p.census_window, threshold=p.census_threshold, variant=p.census_variant
    )
    h, w = left.shape
    cost = hamming_cost(
        cl,
        cr,
        n_disparities,
        min_disparity,
        descending=True,
        out=_buffer(workspace, "cost", (h, w, int(n_disparities)), np.uint8),
    )
    disp, disp_right = sgm(
        cost,
        left,
        P1=p.P1,
        P2=p.P2,
        p2_gamma=p.p2_gamma,
        min_disparity=min_disparity,
        descending=True,
        workspace=workspace,
        threads=p.threads,
        subpixel=p.subpixel,
    )
    if p.lr_max_diff >= 0:
        _lr_check(
            disp, disp_right, int(p.lr_max_diff), int(p.lr_edge_radius), float(p.lr_edge_spread)
        )
    if p.subpixel_radius > 0:
        refine_subpixel(disp, cost, min_disparity, p.subpixel_radius)
    del cost
    if p.refine_radius > 0:
        refine_continuous(disp, left, right, p.refine_radius, min_texture=p.refine_min_texture)
    if p.speckle_size > 0:
        remove_speckles(disp, p.speckle_size, p.speckle_range)
    return disp


def remove_speckles(disp: np.ndarray, max_size: int, max_diff: float) -> np.ndarray:
    """Invalidate (NaN) connected regions smaller than ``max_size`` pixels, in place.

    A region: 4-connected pixels whose disparities differ by at most ``max_diff`` pixels
    (cv2.filterSpeckles on the disparity in 1/16 pixel).
    """
    if disp.dtype != np.float32 or disp.ndim != 2:
        raise ValueError(
            f"remove_speckles needs a 2-D float32 disparity, got {disp.dtype} {disp.shape}"
        )
    d16 = _fixed16(disp)
    cv2.filterSpeckles(d16, -1, int(max_size), int(round(max_diff * 16)))
    _invalidate(disp, d16)
    return disp


@nb.njit(cache=True, nogil=True)
def _fixed16(disp):
    """Disparity in 1/16 px, shifted so that every valid one is >= 1 (-1 invalid): int16."""
    lo = np.inf
    for v in disp.ravel():
        if v < lo:  # NaN compares false
            lo = v
    out = np.empty(disp.shape, np.int16)
    for y in range(disp.shape[0]):
        for x in range(disp.shape[1]):
            v = disp[y, x]
            out[y, x] = -1 if np.isnan(v) else min(int(np.rint((v - lo) * 16.0)) + 16, 32767)
    return out


@nb.njit(cache=True, nogil=True)
def _invalidate(disp, d16):
    for y in range(disp.shape[0]):
        for x in range(disp.shape[1]):
            if d16[y, x] < 0:
                disp[y, x] = np.nan
