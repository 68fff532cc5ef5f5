"""Multi-image refinement of a fused DEM in object space: each cell's height moved to where
all the frames that see it agree.

A depth map comes from one pair of frames one or two stations apart (a baseline of 0.12-0.24
of the camera's height), and the median across maps keeps their matching noise at a few
cells' wavelength. Every cell is seen by many more frames, with baselines up to the whole
footprint. Here the frames are matched directly on the ground, the classic multiphoto
matching of photogrammetry: a small patch of the DEM around the cell (its shape that of the
DEM smoothed, so that the patch does not carry the DEM's own noise) is raised and lowered by
``delta``; at each offset it is projected into every frame that sees it, and the offset of
highest mean pairwise normalised cross-correlation between the frames' samples is the new
height (a parabola through the best three offsets). Perspective, the frames' distortion and
long baselines are exact in this geometry, where a matching window in the image would warp.

Frames that do not see the whole patch, cells that fewer than ``min_views`` frames see and
cells whose best offset is at the end of the longest search keep the fused height. The refined
height comes with its standard error (least squares on the correlation), and the fusion node
takes the precision-weighted mean of it and the median (``precision_weighted``). Occlusion
is not modelled: a frame that sees a patch hidden behind a stone lowers that offset's
correlation for every candidate alike.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numba import njit, prange

from nodes.fusion.dem import MAD_TO_SIGMA, DemGrid, FusedDem

STEP_M = 0.25e-3  # refine_heights' default step of the offsets tried (m)


@dataclass(frozen=True)
class View:
    """One frame: gray ``image`` (h, w) uint8; its camera ``K`` 3x3 (pixels), ``dist`` (5,)
    OpenCV k1 k2 p1 p2 k3; pose ``R`` bin -> camera, centre ``C`` (3,) metres."""

    image: np.ndarray
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    C: np.ndarray


@dataclass(frozen=True)
class Refinement:
    """``height`` (rows, cols) float32 m; ``n_views`` (rows, cols) int16, the frames that saw
    the cell's patch (0: kept, e.g. at the grid's border); ``score`` (rows, cols) float32,
    the best mean pairwise correlation, and ``sigma`` (rows, cols) float32 m, the height's
    standard error from the correlation's curvature and residual (NaN where kept)."""

    height: np.ndarray
    n_views: np.ndarray
    score: np.ndarray
    sigma: np.ndarray


@njit(cache=True, inline="always")
def _project(K, dist, R, C, X, Y, Z):
    """Pixel (u, v) and camera-frame depth of the bin-frame point, OpenCV's model."""
    x = X - C[0]
    y = Y - C[1]
    z = Z - C[2]
    xc = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z
    yc = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z
    zc = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z
    if zc <= 0.0:
        return -1.0, -1.0, zc
    a = xc / zc
    b = yc / zc
    r2 = a * a + b * b
    radial = 1.0 + r2 * (dist[0] + r2 * (dist[1] + r2 * dist[4]))
    xd = a * radial + 2.0 * dist[2] * a * b + dist[3] * (r2 + 2.0 * a * a)
    yd = b * radial + dist[2] * (r2 + 2.0 * b * b) + 2.0 * dist[3] * a * b
    return K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2], zc


@njit(cache=True, inline="always")
def _bilinear(img, u, v):
    j = int(u)
    i = int(v)
    fa = u - j
    fb = v - i
    top = img[i, j] * (1.0 - fa) + img[i, j + 1] * fa
    bottom = img[i + 1, j] * (1.0 - fa) + img[i + 1, j + 1] * fa
    return top * (1.0 - fb) + bottom * fb


BLOCK = 32  # cells: the frames that may see a cell are listed per block of the grid


@njit(cache=True, parallel=True)
def _block_candidates(height, x0, y_top, res, margin, Ks, dists, Rs, Cs, W, H, reach):
    """(blocks down, blocks across, frames) bool: the frame may see some cell of the block
    (not all eight corners of the block's box of heights project beyond one image edge)."""
    rows, cols = height.shape
    nbr = (rows + BLOCK - 1) // BLOCK
    nbc = (cols + BLOCK - 1) // BLOCK
    n_img = Ks.shape[0]
    cand = np.zeros((nbr, nbc, n_img), np.bool_)
    for br in prange(nbr):
        for bc in range(nbc):
            r0, c0 = br * BLOCK, bc * BLOCK
            r1, c1 = min(r0 + BLOCK, rows), min(c0 + BLOCK, cols)
            lo, hi = np.inf, -np.inf
            for r in range(r0, r1):
                for c in range(c0, c1):
                    z = height[r, c]
                    if math.isfinite(z):
                        lo = min(lo, z)
                        hi = max(hi, z)
            if lo > hi:
                continue
            xs = (x0 + c0 * res - margin, x0 + c1 * res + margin)
            ys = (y_top - r0 * res + margin, y_top - r1 * res - margin)
            zs = (lo - reach, hi + reach)
            for k in range(n_img):
                left = right = above = below = 0
                for X in xs:
                    for Y in ys:
                        for Z in zs:
                            u, v, zc = _project(Ks[k], dists[k], Rs[k], Cs[k], X, Y, Z)
                            if zc <= 0.0:
                                continue
                            left += u < 0.0
                            right += u > W - 1.0
                            above += v < 0.0
                            below += v > H - 1.0
                cand[br, bc, k] = max(left, right, above, below) < 8
    return cand


@njit(cache=True, fastmath=True)
def _ncc(images, seen, nv, U, V, dU, dV, d, weights, sw, sample, total):
    """Mean pairwise NCC of the ``nv`` frames' patch samples at height offset ``d``."""
    P = weights.shape[0]
    for p in range(P):
        total[p] = 0.0
    for m in range(nv):
        img = images[seen[m]]
        mean = 0.0
        for p in range(P):
            g = _bilinear(img, U[m, p] + dU[m, p] * d, V[m, p] + dV[m, p] * d)
            sample[p] = g
            mean += g * weights[p]
        ss = 0.0
        for p in range(P):
            sample[p] = (sample[p] - mean) * sw[p]
            ss += sample[p] * sample[p]
        inv = 1.0 / math.sqrt(ss + 1e-3)  # a flat patch adds nothing, not NaN
        for p in range(P):
            total[p] += sample[p] * inv
    s2 = 0.0
    for p in range(P):
        s2 += total[p] * total[p]
    # |sum of unit vectors|^2 = n + 2 sum_{i<j} ncc_ij
    return (s2 - nv) / (nv * (nv - 1.0))


@njit(cache=True, parallel=True, fastmath=True)
def _refine_kernel(
    height, shape, weights, x0, y_top, res, images, Ks, dists, Rs, Cs, cand, radius, deltas,
    n_first,
    min_views,
    out, n_views, score, sigma,
):  # fmt: skip
    rows, cols = height.shape
    n_img, H, W = images.shape
    side = 2 * radius + 1
    P = side * side
    nd = deltas.shape[0]
    mid = nd // 2  # deltas[mid] = 0
    reach = deltas[nd - 1] + 1e-3  # a patch seen at the highest offset is seen at every one
    sw = np.sqrt(weights)
    p_eff = 1.0 / np.sum(weights * weights)  # samples a weighted patch is worth
    for r in prange(rows):
        U = np.empty((n_img, P))
        V = np.empty((n_img, P))
        dU = np.empty((n_img, P))
        dV = np.empty((n_img, P))
        seen = np.empty(n_img, np.int64)
        sample = np.empty(P)
        total = np.empty(P)
        ncc = np.empty(nd)
        for c in range(cols):
            z0 = height[r, c]
            out[r, c] = z0
            n_views[r, c] = 0
            score[r, c] = np.nan
            sigma[r, c] = np.nan
            if not math.isfinite(z0) or r < radius or c < radius:
                continue
            if r >= rows - radius or c >= cols - radius:
                continue
            yc = y_top - (r + 0.5) * res
            xc = x0 + (c + 0.5) * res
            s0 = shape[r, c]
            nv = 0
            blocks = cand[r // BLOCK, c // BLOCK]
            for k in range(n_img):
                if not blocks[k]:
                    continue
                u, v, zc = _project(Ks[k], dists[k], Rs[k], Cs[k], xc, yc, z0)
                if zc <= 0.0 or u < 0.0 or v < 0.0 or u > W - 1.0 or v > H - 1.0:
                    continue  # the cheap test first: most frames do not see the cell
                inside = True
                p = 0
                for di in range(-radius, radius + 1):
                    for dj in range(-radius, radius + 1):
                        z = z0 + shape[r + di, c + dj] - s0
                        if not math.isfinite(z):
                            z = z0
                        X = xc + dj * res
                        Y = yc - di * res
                        u0, v0, _ = _project(Ks[k], dists[k], Rs[k], Cs[k], X, Y, z - reach)
                        u1, v1, _ = _project(Ks[k], dists[k], Rs[k], Cs[k], X, Y, z + reach)
                        lo_u, hi_u = min(u0, u1), max(u0, u1)
                        lo_v, hi_v = min(v0, v1), max(v0, v1)
                        if lo_u < 0.0 or lo_v < 0.0 or hi_u >= W - 1.0 or hi_v >= H - 1.0:
                            inside = False
                        # within a few mm of 2.5 m the projection is linear in the height
                        U[nv, p] = 0.5 * (u0 + u1)
                        V[nv, p] = 0.5 * (v0 + v1)
                        dU[nv, p] = (u1 - u0) / (2.0 * reach)
                        dV[nv, p] = (v1 - v0) / (2.0 * reach)
                        p += 1
                if inside:
                    seen[nv] = k
                    nv += 1
            n_views[r, c] = nv
            if nv < min_views:
                continue
            # every other offset of the first range, then on outward while the correlation
            # grows at its end, then the two beside the best: the peak is several steps wide
            # (a pixel of parallax over the widest baseline)
            for q in range(nd):
                ncc[q] = np.nan
            lo, hi = mid - n_first, mid + n_first
            bi = lo
            for q in range(lo, hi + 1, 2):
                ncc[q] = _ncc(images, seen, nv, U, V, dU, dV, deltas[q], weights, sw, sample, total)
                if ncc[q] > ncc[bi]:
                    bi = q
            way = -1 if bi == lo else (1 if bi == hi else 0)
            q = bi + 2 * way
            while way != 0 and 0 <= q < nd:
                ncc[q] = _ncc(images, seen, nv, U, V, dU, dV, deltas[q], weights, sw, sample, total)
                if ncc[q] <= ncc[bi]:
                    break
                bi = q
                q += 2 * way
            for q in (bi - 1, bi + 1):
                if 0 <= q < nd:
                    ncc[q] = _ncc(
                        images, seen, nv, U, V, dU, dV, deltas[q], weights, sw, sample, total
                    )
            for q in (bi - 1, bi + 1):
                if 0 <= q < nd and ncc[q] > ncc[bi]:
                    bi = q
            best = ncc[bi]
            if bi <= 0 or bi >= nd - 1 or math.isnan(ncc[bi - 1]) or math.isnan(ncc[bi + 1]):
                continue  # the best offset at the end of the longest search: not found, kept
            step = deltas[bi + 1] - deltas[bi]
            a, b, e = ncc[bi - 1], ncc[bi], ncc[bi + 1]
            curv = (a - 2.0 * b + e) / (step * step)  # d2 ncc / dz2, per m2
            if curv >= 0.0:
                continue
            dz = deltas[bi] + 0.5 * (a - e) / (curv * step)
            out[r, c] = z0 + dz
            score[r, c] = best
            # least squares: the cost (n - 1)(1 - ncc) is a sum of squared residuals of
            # about (n - 1)(p_eff - 1) degrees of freedom, its second derivative twice the
            # normal matrix: var = 2 cost_min / (dof * cost'')
            sigma[r, c] = math.sqrt(
                2.0 * max(1.0 - best, 1e-6) / ((p_eff - 1.0) * (nv - 1.0) * -curv)
            )


def median_sigma(mad: np.ndarray, count: np.ndarray) -> np.ndarray:
    """The standard error (m) of a per-cell median of ``count`` heights of median absolute
    deviation ``mad`` (m), as for normal errors (``MAD_TO_SIGMA`` x MAD, sqrt(pi / 2n)); inf
    where fewer than 2 heights or no MAD."""
    n = np.asarray(count, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = MAD_TO_SIGMA * np.asarray(mad, np.float64) * np.sqrt(np.pi / (2.0 * n))
    return np.where((n >= 2) & np.isfinite(s), s, np.inf)


def precision_weighted(
    height: np.ndarray, sigma: np.ndarray, ref: Refinement, gate: float = 3.0
) -> np.ndarray:
    """The inverse-variance mean of ``height`` (standard error ``sigma``, inf: unknown) and
    ``ref``'s height (``ref.sigma``; NaN: not refined, ``height`` alone); (rows, cols)
    float32 m. Where the frames' baselines are short (few frames, or close stations) the
    refined height is the noisier one and the median counts the more. Where the two differ
    by more than ``gate`` times their joint standard error, ``height`` is biased, not noisy
    (a median's MAD sees its maps' spread, not the stone they all flattened): the refined
    height alone."""
    h = np.asarray(height, np.float64)
    var = np.asarray(sigma, np.float64) ** 2
    var_r = ref.sigma.astype(np.float64) ** 2
    ok = np.isfinite(var_r) & np.isfinite(h)
    with np.errstate(invalid="ignore"):
        diff = ref.height - h
        biased = diff * diff > gate * gate * (var + var_r)
        w = np.where(np.isinf(var) | biased, 1.0, var / (var + var_r))
    out = h.copy()
    out[ok] += w[ok] * diff[ok]
    return out.astype(np.float32)


def gaussian_weights(radius: int, sigma_cells: float) -> np.ndarray:
    """((2 radius + 1)^2,) weights summing to 1 over the patch, row-major."""
    i = np.arange(-radius, radius + 1, dtype=np.float64)
    w = np.exp(-(i[:, None] ** 2 + i[None, :] ** 2) / (2.0 * sigma_cells**2)).ravel()
    return w / w.sum()


def _five(dist) -> np.ndarray:
    """OpenCV's k1 k2 p1 p2 k3 of a distortion vector of 0-5 (or more) coefficients."""
    d = np.asarray(dist, np.float64).ravel()[:5]
    return np.concatenate([d, np.zeros(5 - d.size)])


def refine_heights(
    height: np.ndarray,
    grid: DemGrid,
    views: list[View],
    radius: int = 2,
    sigma_cells: float = 1.0,
    shape_sigma_cells: float = 1.0,
    search_m: float = 3e-3,
    step_m: float = STEP_M,
    max_search_m: float = 6e-3,
    min_views: int = 3,
) -> Refinement:
    """The DEM ``height`` (grid.shape, metres, NaN = none) refined on the ``views``.

    radius: the patch's half width in cells; sigma_cells: its Gaussian weights; shape: the
    DEM smoothed by a Gaussian of ``shape_sigma_cells``, the patch's shape around its centre;
    search_m, step_m: the offsets tried first, -search .. +search in steps (metres), and on
    outward up to ``max_search_m`` while the best is at an end (a stone the median flattened
    by more); min_views: fewer frames seeing a patch keep its height. All frames of one size.
    """
    import cv2

    height = np.asarray(height)
    if height.shape != grid.shape:
        raise ValueError(f"refine: height {height.shape} is not the grid's {grid.shape}")
    if radius < 1 or sigma_cells <= 0 or step_m <= 0 or search_m < step_m or min_views < 2:
        raise ValueError(
            f"refine: radius {radius} >= 1, sigma {sigma_cells} > 0, 0 < step {step_m} <= "
            f"search {search_m}, min_views {min_views} >= 2 needed"
        )
    if not views:
        raise ValueError("refine: no views")
    if any(np.asarray(v.image).dtype != np.uint8 for v in views):
        raise ValueError("refine: views of 8-bit gray images needed")
    sizes = {v.image.shape for v in views}
    if len(sizes) != 1 or len(next(iter(sizes))) != 2:
        raise ValueError(f"refine: views of one 2-D size needed, got {sorted(sizes)}")
    z = height.astype(np.float64)
    finite = np.isfinite(z)
    if shape_sigma_cells > 0 and finite.any():
        filled = np.where(finite, z, np.nanmedian(z))
        shape = cv2.GaussianBlur(filled, (0, 0), shape_sigma_cells)
        shape[~finite] = np.nan
    else:
        shape = z.copy()
    n_first = int(round(search_m / step_m))
    n = max(int(round(max_search_m / step_m)), n_first)
    deltas = np.arange(-n, n + 1, dtype=np.float64) * step_m
    images = np.stack([np.asarray(v.image) for v in views])  # uint8: a quarter of float32
    out = np.empty_like(z)
    n_views = np.empty(z.shape, np.int16)
    score = np.empty(z.shape, np.float64)
    sigma = np.empty(z.shape, np.float64)
    Ks = np.stack([np.asarray(v.K, np.float64) for v in views])
    dists = np.stack([_five(v.dist) for v in views])
    Rs = np.stack([np.asarray(v.R, np.float64) for v in views])
    Cs = np.stack([np.asarray(v.C, np.float64).ravel() for v in views])
    h, w = images.shape[1:]
    x0, y_top, res = float(grid.x0), float(grid.y_top), float(grid.res)
    margin = (radius + 1) * res  # a border cell's patch
    cand = _block_candidates(z, x0, y_top, res, margin, Ks, dists, Rs, Cs, w, h, deltas[-1])
    _refine_kernel(
        z,
        shape,
        gaussian_weights(radius, sigma_cells),
        x0,
        y_top,
        res,
        images,
        Ks,
        dists,
        Rs,
        Cs,
        cand,
        int(radius),
        deltas,
        n_first,
        int(min_views),
        out,
        n_views,
        score,
        sigma,
    )
    return Refinement(
        out.astype(np.float32), n_views, score.astype(np.float32), sigma.astype(np.float32)
    )


def refine_fused(
    fused: FusedDem,
    grid: DemGrid,
    views: list[View],
    passes: int = 1,
    later_search_m: float | None = None,
    **settings,
) -> Refinement:
    """The fusion node's final step: ``fused``'s median refined on ``views``
    (``refine_heights`` with ``settings``), then the precision-weighted mean of the two
    (``precision_weighted``; the filled cells' median has no standard error). Returns the
    refinement with that mean as its ``height``.

    passes: refinements in a row; each after the first starts from the last one's DEM (its
    patches take that sharper DEM's shape, where the median's blurs the small stones a patch
    spans, and search around its heights) and is weighted with the median like the first (the
    last pass's weighted again would add up each pass's matching noise). later_search_m: the
    later passes' first range of offsets (``refine_heights``' search_m), narrower than the
    first's as they start near the peak (None: the first's); they search on outward as it does."""
    if isinstance(passes, bool) or not isinstance(passes, int) or passes < 1:
        raise ValueError(f"refine: passes must be an integer >= 1, got {passes!r}")
    step = settings.get("step_m", STEP_M)
    if later_search_m is not None and not later_search_m >= step:
        # checked before the first pass, not after it
        raise ValueError(f"refine: later_search_m {later_search_m} must be >= step {step}")
    sigma = median_sigma(fused.mad, fused.count)
    sigma[fused.filled] = np.inf
    height = fused.height
    for k in range(passes):
        later = {} if k == 0 or later_search_m is None else {"search_m": later_search_m}
        ref = refine_heights(height, grid, views, **{**settings, **later})
        height = precision_weighted(fused.height, sigma, ref)
    return replace(ref, height=height)
