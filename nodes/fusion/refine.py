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
is not modelled there: a frame that sees a patch hidden behind a stone lowers that offset's
correlation for every candidate alike.

Before that, at height steps (a stone's or a plateau's wall), the matcher's windows spread
the top over the foot beside it (foreground fattening), by centimetres of height, far beyond
any offset search. There ``reassign_at_steps`` lets each cell take the height of a
neighbouring cell instead, where the frames that see the cell at that height (a ray to each
camera that clears the DEM) agree on it better than on the cell's own height.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numba import njit, prange

from nodes.fusion.dem import DemGrid, FusedDem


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
    standard error from the correlation's curvature and residual (NaN where kept);
    ``reassigned``: the cells ``reassign_at_steps`` moved (None: not run)."""

    height: np.ndarray
    n_views: np.ndarray
    score: np.ndarray
    sigma: np.ndarray
    reassigned: np.ndarray | None = None  # (rows, cols) bool: took a neighbour's height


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


@njit(cache=True, inline="always")
def _clears(height, x0, y_top, res, X, Y, Z, C, top, tol, start):
    """The ray from the bin-frame point (X, Y, Z) to the camera centre ``C`` passes above
    ``height`` (nearest cell, ``tol`` m of slack) from ``start`` cells out, or up to ``top``
    (the DEM's highest height): the camera sees the point. The cells next to a step are the
    ones in doubt, so the march starts beyond them."""
    dx, dy, dz = C[0] - X, C[1] - Y, C[2] - Z
    run = math.sqrt(dx * dx + dy * dy)
    if run < 1e-9:
        return True
    rows, cols = height.shape
    for s in range(start, int(run / res) + 2):
        t = s * res / run
        if t > 1.0:
            return True
        z = Z + dz * t
        if z > top:
            return True
        c = int((X + dx * t - x0) / res)
        r = int((y_top - (Y + dy * t)) / res)
        if r < 0 or c < 0 or r >= rows or c >= cols:
            return True
        h = height[r, c]
        if math.isfinite(h) and h > z + tol:
            return False
    return True


@njit(cache=True, fastmath=True)
def _surface_ncc(
    height, r, c, z, xc, yc, res, radius, tol, slope, min_on, images, Ks, dists, Rs, Cs, seen,
    nv, zs, wts, sample, total,
):  # fmt: skip
    """Mean pairwise NCC of the frames ``seen[:nv]`` on the patch of the surface through
    height ``z`` at cell (r, c): the patch's cells within ``tol`` + ``slope`` x distance of
    ``z`` at their own heights, the others left out; -2 when they are fewer than ``min_on`` or
    a sample falls outside a frame."""
    P = zs.shape[0]
    p = 0
    n_on = 0
    for di in range(-radius, radius + 1):
        for dj in range(-radius, radius + 1):
            hz = height[r + di, c + dj]
            if di == 0 and dj == 0:
                zs[p] = z
                wts[p] = 1.0
                n_on += 1
            elif math.isfinite(hz) and abs(hz - z) < tol + slope * res * max(abs(di), abs(dj)):
                zs[p] = hz
                wts[p] = 1.0
                n_on += 1
            else:
                zs[p] = z
                wts[p] = 0.0
            p += 1
    if n_on < min_on:
        return -2.0
    H, W = images.shape[1], images.shape[2]
    for p in range(P):
        total[p] = 0.0
    for m in range(nv):
        k = seen[m]
        mean = 0.0
        p = 0
        for di in range(-radius, radius + 1):
            for dj in range(-radius, radius + 1):
                u, v, _ = _project(
                    Ks[k], dists[k], Rs[k], Cs[k], xc + dj * res, yc - di * res, zs[p]
                )
                if u < 0.0 or v < 0.0 or u >= W - 1.0 or v >= H - 1.0:
                    return -2.0
                sample[p] = _bilinear(images[k], u, v)
                mean += sample[p] * wts[p]
                p += 1
        mean /= n_on
        ss = 0.0
        for p in range(P):
            sample[p] = (sample[p] - mean) * wts[p]
            ss += sample[p] * sample[p]
        inv = 1.0 / math.sqrt(ss + 1e-3)
        for p in range(P):
            total[p] += sample[p] * inv
    s2 = 0.0
    for p in range(P):
        s2 += total[p] * total[p]
    return (s2 - nv) / (nv * (nv - 1.0))


@njit(cache=True, parallel=True, fastmath=True)
def _steps_kernel(
    height, step, x0, y_top, res, images, Ks, dists, Rs, Cs, reach, radius, tol, slope,
    vis_tol, vis_start, min_views, min_score, margin, min_on,
    out, moved,
):  # fmt: skip
    rows, cols = height.shape
    n_img, H, W = images.shape
    P = (2 * radius + 1) ** 2
    top = -np.inf
    for r in range(rows):
        for c in range(cols):
            if height[r, c] > top:
                top = height[r, c]
    border = max(reach, radius)
    for r in prange(rows):
        cands = np.empty(8 * reach + 9)
        zs = np.empty(P)
        wts = np.empty(P)
        sample = np.empty(P)
        total = np.empty(P)
        seen = np.empty(n_img, np.int64)
        for c in range(cols):
            z0 = height[r, c]
            out[r, c] = z0
            moved[r, c] = False
            if not step[r, c] or not math.isfinite(z0):
                continue
            if r < border or c < border or r >= rows - border or c >= cols - border:
                continue
            # the heights of the ring next to the cell and of the ring ``reach`` out: both
            # sides of a step a few cells wide
            nc = 0
            for di in range(-reach, reach + 1):
                for dj in range(-reach, reach + 1):
                    ring = max(abs(di), abs(dj))
                    h = height[r + di, c + dj]
                    if (ring != 1 and ring != reach) or not math.isfinite(h) or abs(h - z0) < tol:
                        continue
                    new = True
                    for q in range(nc):
                        if abs(cands[q] - h) < tol:
                            new = False
                            break
                    if new and nc < cands.size:
                        cands[nc] = h
                        nc += 1
            yc = y_top - (r + 0.5) * res
            xc = x0 + (c + 0.5) * res
            best_gain = margin
            for q in range(nc):
                z = cands[q]
                nv = 0
                for k in range(n_img):
                    u, v, zc = _project(Ks[k], dists[k], Rs[k], Cs[k], xc, yc, z)
                    if zc <= 0.0 or u < 2.0 or v < 2.0 or u > W - 3.0 or v > H - 3.0:
                        continue
                    if _clears(height, x0, y_top, res, xc, yc, z, Cs[k], top, vis_tol, vis_start):
                        seen[nv] = k
                        nv += 1
                if nv < min_views:
                    continue
                args = (res, radius, tol, slope, min_on, images, Ks, dists, Rs, Cs, seen, nv)
                score = _surface_ncc(height, r, c, z, xc, yc, *args, zs, wts, sample, total)
                if score < min_score:
                    continue
                # the cell's own height judged by the same frames: a height in the air beside
                # a stone is seen by more frames than the foot under it, and matches none
                own = _surface_ncc(height, r, c, z0, xc, yc, *args, zs, wts, sample, total)
                if score - own > best_gain:
                    best_gain = score - own
                    out[r, c] = z
                    moved[r, c] = True


def reassign_at_steps(
    height: np.ndarray,
    grid: DemGrid,
    views: list[View],
    step_m: float = 0.015,
    reach: int = 3,
    radius: int = 2,
    tol_m: float = 0.004,
    slope: float = 2.0,
    visibility_tol_m: float = 0.005,
    visibility_start: int = 2,
    min_views: int = 3,
    min_score: float = 0.3,
    margin: float = 0.05,
    support: float = 0.5,
    passes: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """At height steps of the DEM ``height`` (grid.shape, metres), each cell given the height
    of a neighbouring cell where the frames agree on that better; returns (height float32,
    moved bool), both grid.shape.

    A cell is at a step where its (2 reach + 1)^2 neighbourhood spans more than ``step_m``.
    Its candidates: the heights of the ring of cells next to it and of the ring ``reach``
    out, more than ``tol_m`` from its own and from each other. A candidate is judged by the
    frames that see the cell at that height (a ray clearing the DEM by ``visibility_tol_m``
    from ``visibility_start`` cells out) and need at least ``min_views`` of them: the mean
    pairwise NCC on a (2 radius + 1)^2 patch of the surface through it (the cells within
    ``tol_m`` + ``slope`` x their distance, at their own heights). The cell takes the
    candidate whose NCC, at least ``min_score``, beats that of its own height on the same
    frames by the most, and by more than ``margin``.
    """
    import cv2

    height = np.asarray(height)
    if height.shape != grid.shape:
        raise ValueError(f"steps: height {height.shape} is not the grid's {grid.shape}")
    if step_m <= 0 or reach < 1 or radius < 1 or min_views < 2 or tol_m <= 0:
        raise ValueError(
            f"steps: step {step_m} > 0, reach {reach} >= 1, radius {radius} >= 1, "
            f"tol {tol_m} > 0, min_views {min_views} >= 2 needed"
        )
    images, Ks, dists, Rs, Cs = _stacked(views)
    z = height.astype(np.float64)
    kernel = np.ones((2 * reach + 1, 2 * reach + 1), np.uint8)
    # NaN spreads through dilate and erode: the comparison then says no step
    with np.errstate(invalid="ignore"):
        step = cv2.dilate(z, kernel) - cv2.erode(z, kernel) > step_m
    min_on = max(2, int(math.ceil(support * (2 * radius + 1) ** 2)))
    moved = np.zeros(z.shape, np.bool_)
    for _ in range(passes):
        out = np.empty_like(z)
        now = np.empty(z.shape, np.bool_)
        _steps_kernel(
            z, step, float(grid.x0), float(grid.y_top), float(grid.res), images, Ks, dists, Rs,
            Cs, int(reach), int(radius), float(tol_m), float(slope), float(visibility_tol_m),
            int(visibility_start), int(min_views), float(min_score), float(margin), min_on,
            out, now,
        )  # fmt: skip
        z = out
        moved |= now
    return z.astype(np.float32), moved


def median_sigma(mad: np.ndarray, count: np.ndarray) -> np.ndarray:
    """The standard error (m) of a per-cell median of ``count`` heights of median absolute
    deviation ``mad`` (m), as for normal errors (1.4826 MAD, sqrt(pi / 2n)); inf where fewer
    than 2 heights or no MAD."""
    n = np.asarray(count, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = 1.4826 * np.asarray(mad, np.float64) * np.sqrt(np.pi / (2.0 * n))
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


def _stacked(views: list[View]) -> tuple[np.ndarray, ...]:
    """(images (n, h, w) uint8, Ks (n, 3, 3), dists (n, 5), Rs (n, 3, 3), Cs (n, 3)) of
    ``views``, checked: at least one, 8-bit gray of one size."""
    if not views:
        raise ValueError("refine: no views")
    if any(np.asarray(v.image).dtype != np.uint8 for v in views):
        raise ValueError("refine: views of 8-bit gray images needed")
    sizes = {v.image.shape for v in views}
    if len(sizes) != 1 or len(next(iter(sizes))) != 2:
        raise ValueError(f"refine: views of one 2-D size needed, got {sorted(sizes)}")
    return (
        np.stack([np.asarray(v.image) for v in views]),  # uint8: a quarter of float32
        np.stack([np.asarray(v.K, np.float64) for v in views]),
        np.stack([_five(v.dist) for v in views]),
        np.stack([np.asarray(v.R, np.float64) for v in views]),
        np.stack([np.asarray(v.C, np.float64).ravel() for v in views]),
    )


def refine_heights(
    height: np.ndarray,
    grid: DemGrid,
    views: list[View],
    radius: int = 2,
    sigma_cells: float = 1.0,
    shape_sigma_cells: float = 1.0,
    search_m: float = 3e-3,
    step_m: float = 0.25e-3,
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
    images, Ks, dists, Rs, Cs = _stacked(views)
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
    out = np.empty_like(z)
    n_views = np.empty(z.shape, np.int16)
    score = np.empty(z.shape, np.float64)
    sigma = np.empty(z.shape, np.float64)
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
    fused: FusedDem, grid: DemGrid, views: list[View], steps_m: float = 0.015, **settings
) -> Refinement:
    """The fusion node's final step: at height steps of more than ``steps_m`` (0: not)
    ``fused``'s median takes its neighbours' heights where the frames agree on them better
    (``reassign_at_steps``), is refined on ``views`` (``refine_heights`` with ``settings``),
    then the precision-weighted mean of the two (``precision_weighted``; the median of a filled
    or reassigned cell has no standard error). Returns the refinement with that mean as its
    ``height``."""
    height, moved = fused.height, np.zeros(fused.height.shape, bool)
    if steps_m > 0:
        height, moved = reassign_at_steps(height, grid, views, step_m=steps_m)
    ref = refine_heights(height, grid, views, **settings)
    sigma = median_sigma(fused.mad, fused.count)
    sigma[fused.filled | moved] = np.inf
    return replace(ref, height=precision_weighted(height, sigma, ref), reassigned=moved)
