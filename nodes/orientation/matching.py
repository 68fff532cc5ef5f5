"""Candidate matches by normalised cross-correlation, refined by least-squares matching.

Least-squares matching (Gruen 1985; Ackermann 1984): the template patch g1 around a point
of image 1 is modelled as a linear radiometric transform of image 2 under an affine
geometric transform, g1(x) = r0 + r1 g2(A x + t), solved by Gauss-Newton for the six affine
and two radiometric parameters of every point at once (vectorised over the points). The
covariance of the matched position t is sigma0^2 (J^T J)^-1 of the final iteration.

Pixel convention: OpenCV's, x = column, y = row, pixel centres at integers.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba as nb
import numpy as np
from scipy import ndimage


def _check_gray(img: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim != 2 or not np.issubdtype(a.dtype, np.number):
        raise ValueError(
            f"{name} must be a 2-D numeric gray image, got shape {a.shape} dtype {a.dtype}"
        )
    return a


def _check_xy(xy: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(xy, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {a.shape}")
    return a


def ncc_match(
    img1: np.ndarray,
    xy1: np.ndarray,
    img2: np.ndarray,
    xy2_pred: np.ndarray,
    radius: int | np.ndarray = 24,
    half: int = 7,
    min_ncc: float = 0.7,
    min_margin: float = 0.05,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidate positions in image 2 of points of image 1 by normalised cross-correlation.

    img1, img2: (H, W) gray. xy1: (N, 2) points of image 1 (the template is centred on the
    nearest pixel). xy2_pred: (N, 2) predicted positions in image 2 (e.g. from nominal
    poses); the search covers +-``radius`` pixels around each: one int, or (N, 2) per-point
    half widths in x and y (e.g. the span of the epipolar segment over the relief).
    half: template half size.
    A candidate needs a peak NCC of at least ``min_ncc``, higher by ``min_margin`` than the
    best peak outside its 3x3 neighbourhood (a repeated texture is no match).

    Returns ``xy2`` (N, 2) the integer-pixel peak positions refined by a parabola, ``score``
    (N,) the peak NCC and ``ok`` (N,) bool.
    """
    g1 = _check_gray(img1, "img1").astype(np.float32)
    g2 = _check_gray(img2, "img2").astype(np.float32)
    p1 = np.rint(_check_xy(xy1, "xy1")).astype(int)
    p2 = np.rint(_check_xy(xy2_pred, "xy2_pred")).astype(int)
    if len(p1) != len(p2):
        raise ValueError(f"xy1 and xy2_pred differ in length ({len(p1)} vs {len(p2)})")
    n = len(p1)
    out = np.full((n, 2), np.nan)
    score = np.zeros(n)
    ok = np.zeros(n, bool)
    h1, w1 = g1.shape
    h2, w2 = g2.shape
    rad = np.broadcast_to(np.ceil(np.asarray(radius, np.float64)), (n, 2)).astype(int) + half
    for i in range(n):
        x1, y1 = p1[i]
        x2, y2 = p2[i]
        rx, ry = rad[i]
        if not (half <= x1 < w1 - half and half <= y1 < h1 - half):
            continue
        x0, x1b = max(x2 - rx, 0), min(x2 + rx + 1, w2)
        y0, y1b = max(y2 - ry, 0), min(y2 + ry + 1, h2)
        if x1b - x0 < 2 * half + 3 or y1b - y0 < 2 * half + 3:
            continue
        tpl = g1[y1 - half : y1 + half + 1, x1 - half : x1 + half + 1]
        if tpl.std() < 1e-3:
            continue
        res = cv2.matchTemplate(g2[y0:y1b, x0:x1b], tpl, cv2.TM_CCOEFF_NORMED)
        _, best, _, (bx, by) = cv2.minMaxLoc(res)
        if best < min_ncc or not (0 < bx < res.shape[1] - 1 and 0 < by < res.shape[0] - 1):
            continue
        # a texture that repeats within the window cannot be told apart: the second-best
        # local maximum must be clearly lower
        peaks = (res >= cv2.dilate(res, np.ones((3, 3), np.uint8))) & (res > min_ncc)
        peaks[by, bx] = False
        if peaks.any() and best - res[peaks].max() < min_margin:
            continue
        dx = _parabola(res[by, bx - 1], res[by, bx], res[by, bx + 1])
        dy = _parabola(res[by - 1, bx], res[by, bx], res[by + 1, bx])
        out[i] = (x0 + half + bx + dx, y0 + half + by + dy)
        score[i] = best
        ok[i] = True
    return out, score, ok


def _parabola(a: float, b: float, c: float) -> float:
    d = a - 2 * b + c
    return 0.0 if d >= 0 else float(np.clip(0.5 * (a - c) / d, -0.5, 0.5))


@dataclass
class LSMResult:
    xy2: np.ndarray  # (N, 2) matched positions in image 2, pixels
    cov: np.ndarray  # (N, 2, 2) covariance of xy2, pixels^2
    affine: np.ndarray  # (N, 2, 2) the geometric transform A
    radiometric: np.ndarray  # (N, 2) r0, r1
    sigma0: np.ndarray  # (N,) residual std of the gray values
    rho: np.ndarray  # (N,) correlation of template and resampled patch
    iterations: np.ndarray  # (N,) Gauss-Newton iterations used
    ok: np.ndarray  # (N,) converged and passed the checks


def lsm_refine(
    img1: np.ndarray,
    xy1: np.ndarray,
    img2: np.ndarray,
    xy2_init: np.ndarray,
    half: int = 7,
    max_iter: int = 20,
    tol: float = 1e-3,
    affine_init: np.ndarray | None = None,
    min_rho: float = 0.8,
    max_sigma_px: float = 0.1,
    scale_range: tuple[float, float] = (0.67, 1.5),
    coef1: np.ndarray | None = None,
    coef2: np.ndarray | None = None,
) -> LSMResult:
    """Least-squares matching of template patches of image 1 in image 2 (Gruen).

    img1, img2: (H, W) gray. xy1: (N, 2) template centres in image 1 (sampled exactly at
    these positions, so they may be sub-pixel). xy2_init: (N, 2) starting positions in
    image 2, within about a pixel. half: the patch is (2 half + 1)^2 pixels. affine_init:
    (N, 2, 2) or (2, 2) starting A (identity if None), e.g. from the nominal geometry.
    Iteration stops when the position update is below ``tol`` pixels. A match passes when it
    converged, the correlation after resampling is at least ``min_rho``, the standard
    deviation of both coordinates is at most ``max_sigma_px`` and the singular values of
    A are within ``scale_range``.

    coef1, coef2: the images' cubic B-spline coefficients (``scipy.ndimage.spline_filter``)
    when the caller matches one image many times and has them already.

    Image 2 is interpolated by cubic B-splines (bilinear interpolation biases sub-pixel
    positions toward pixel centres).
    """
    g1 = _check_gray(img1, "img1").astype(np.float64)
    g2 = _check_gray(img2, "img2").astype(np.float64)
    p1 = _check_xy(xy1, "xy1")
    t = _check_xy(xy2_init, "xy2_init").copy()
    if len(p1) != len(t):
        raise ValueError(f"xy1 and xy2_init differ in length ({len(p1)} vs {len(t)})")
    n = len(p1)
    dy, dx = np.mgrid[-half : half + 1, -half : half + 1].astype(np.float64)
    dx, dy = dx.ravel(), dy.ravel()
    c1 = ndimage.spline_filter(g1, order=3) if coef1 is None else np.asarray(coef1, np.float64)
    c2 = ndimage.spline_filter(g2, order=3) if coef2 is None else np.asarray(coef2, np.float64)
    if c1.shape != g1.shape or c2.shape != g2.shape:
        raise ValueError("coef1/coef2 must have the shapes of img1/img2")
    tpl = ndimage.map_coordinates(
        c1,
        [(p1[:, 1:] + dy).ravel(), (p1[:, :1] + dx).ravel()],
        order=3,
        mode="nearest",
        prefilter=False,
    ).reshape(n, dx.size)
    A = np.array(
        np.broadcast_to(
            np.eye(2) if affine_init is None else np.asarray(affine_init, np.float64), (n, 2, 2)
        ),
        order="C",
    )
    r = np.tile([0.0, 1.0], (n, 1))
    sigma0 = np.full(n, np.inf)
    cov = np.full((n, 2, 2), np.inf)
    rho = np.zeros(n)
    iters = np.zeros(n, np.int64)
    conv = np.zeros(n, np.bool_)
    _lsm_kernel(
        tpl,
        c2,
        dx,
        dy,
        A,
        t,
        r,
        sigma0,
        cov,
        rho,
        iters,
        conv,
        max_iter,
        tol,
        np.asarray(xy2_init, np.float64),
        3.0 + half,
    )
    sv = np.linalg.svd(A, compute_uv=False) if n else np.zeros((0, 2))
    with np.errstate(invalid="ignore"):
        sd = np.sqrt(np.maximum(cov[:, 0, 0], cov[:, 1, 1]))
    h2, w2 = g2.shape
    inside = (
        (t[:, 0] >= half + 2)
        & (t[:, 0] < w2 - half - 3)
        & (t[:, 1] >= half + 2)
        & (t[:, 1] < h2 - half - 3)
    )
    ok = (
        conv
        & (rho >= min_rho)
        & (sd <= max_sigma_px)
        & inside
        & (sv.min(axis=1) >= scale_range[0])
        & (sv.max(axis=1) <= scale_range[1])
    )
    return LSMResult(t, cov, A, r, sigma0, rho, iters, ok)


@nb.njit(cache=True, inline="always")
def _bspline(t):
    u = 1.0 - t
    t2 = t * t
    w0, w1 = u * u * u / 6.0, (3.0 * t2 * t - 6.0 * t2 + 4.0) / 6.0
    w2, w3 = (-3.0 * t2 * t + 3.0 * t2 + 3.0 * t + 1.0) / 6.0, t2 * t / 6.0
    d0, d1, d2, d3 = -0.5 * u * u, 1.5 * t2 - 2.0 * t, -1.5 * t2 + t + 0.5, 0.5 * t2
    return w0, w1, w2, w3, d0, d1, d2, d3


@nb.njit(cache=True)
def _sample(c, x, y):
    """Cubic B-spline value and gradient at (x, y) from prefiltered coefficients ``c``."""
    h, w = c.shape
    ix, iy = int(np.floor(x)), int(np.floor(y))
    wx = _bspline(x - ix)
    wy = _bspline(y - iy)
    v = gx = gy = 0.0
    for a in range(4):
        yy = min(max(iy - 1 + a, 0), h - 1)
        ra = rb = 0.0
        for b in range(4):
            xx = min(max(ix - 1 + b, 0), w - 1)
            cv = c[yy, xx]
            ra += wx[b] * cv
            rb += wx[4 + b] * cv
        v += wy[a] * ra
        gx += wy[a] * rb
        gy += wy[4 + a] * ra
    return v, gx, gy


@nb.njit(cache=True)
def _lsm_kernel(
    tpl, c2, dx, dy, A, t, r, sigma0, cov, rho, iters, conv, max_iter, tol, t0, max_move
):
    n, m = tpl.shape
    J = np.empty(8)
    g = np.empty(m)
    for k in range(n):
        for it in range(max_iter):
            N = np.zeros((8, 8))
            bvec = np.zeros(8)
            vv = 0.0
            for q in range(m):
                x = t[k, 0] + A[k, 0, 0] * dx[q] + A[k, 0, 1] * dy[q]
                y = t[k, 1] + A[k, 1, 0] * dx[q] + A[k, 1, 1] * dy[q]
                val, gx, gy = _sample(c2, x, y)
                g[q] = val
                s = r[k, 1]
                J[0] = s * gx * dx[q]
                J[1] = s * gx * dy[q]
                J[2] = s * gy * dx[q]
                J[3] = s * gy * dy[q]
                J[4] = s * gx
                J[5] = s * gy
                J[6] = 1.0
                J[7] = val
                v = tpl[k, q] - (r[k, 0] + s * val)
                vv += v * v
                for i in range(8):
                    bvec[i] += J[i] * v
                    for j in range(i, 8):
                        N[i, j] += J[i] * J[j]
            for i in range(8):
                for j in range(i):
                    N[i, j] = N[j, i]
            if np.abs(np.linalg.det(N)) < 1e-300:
                break
            Ninv = np.linalg.inv(N)
            d = Ninv @ bvec
            if not np.all(np.isfinite(d)):
                break
            A[k, 0, 0] += d[0]
            A[k, 0, 1] += d[1]
            A[k, 1, 0] += d[2]
            A[k, 1, 1] += d[3]
            t[k, 0] += d[4]
            t[k, 1] += d[5]
            r[k, 0] += d[6]
            r[k, 1] += d[7]
            iters[k] = it + 1
            s0 = vv / (m - 8)
            sigma0[k] = np.sqrt(s0)
            for i in range(2):
                for j in range(2):
                    cov[k, i, j] = s0 * Ninv[4 + i, 4 + j]
            if abs(t[k, 0] - t0[k, 0]) > max_move or abs(t[k, 1] - t0[k, 1]) > max_move:
                break
            if abs(d[4]) < tol and abs(d[5]) < tol:
                conv[k] = True
                break
        # correlation of the template with the patch resampled at the solution
        sa = sb = saa = sbb = sab = 0.0
        for q in range(m):
            x = t[k, 0] + A[k, 0, 0] * dx[q] + A[k, 0, 1] * dy[q]
            y = t[k, 1] + A[k, 1, 0] * dx[q] + A[k, 1, 1] * dy[q]
            val, _, _ = _sample(c2, x, y)
            a = tpl[k, q]
            sa += a
            sb += val
            saa += a * a
            sbb += val * val
            sab += a * val
        va = saa - sa * sa / m
        vb = sbb - sb * sb / m
        rho[k] = (sab - sa * sb / m) / np.sqrt(va * vb + 1e-12)
