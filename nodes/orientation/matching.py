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
import numpy as np
from scipy import ndimage


def _check_gray(img: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim != 2 or not np.issubdtype(a.dtype, np.number):
        raise ValueError(f"{name} must be a 2-D numeric gray image, got shape {a.shape} dtype {a.dtype}")
    return a


def _check_xy(xy: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(xy, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {a.shape}")
    return a


def ncc_match(img1: np.ndarray, xy1: np.ndarray, img2: np.ndarray, xy2_pred: np.ndarray,
              radius: int = 24, half: int = 7, min_ncc: float = 0.7,
              min_margin: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidate positions in image 2 of points of image 1 by normalised cross-correlation.

    img1, img2: (H, W) gray. xy1: (N, 2) points of image 1 (the template is centred on the
    nearest pixel). xy2_pred: (N, 2) predicted positions in image 2 (e.g. from nominal
    poses); the search covers +-``radius`` pixels around each. half: template half size.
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
    r = radius + half
    for i in range(n):
        x1, y1 = p1[i]
        x2, y2 = p2[i]
        if not (half <= x1 < w1 - half and half <= y1 < h1 - half):
            continue
        x0, x1b = max(x2 - r, 0), min(x2 + r + 1, w2)
        y0, y1b = max(y2 - r, 0), min(y2 + r + 1, h2)
        if x1b - x0 < 2 * half + 3 or y1b - y0 < 2 * half + 3:
            continue
        tpl = g1[y1 - half:y1 + half + 1, x1 - half:x1 + half + 1]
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
    xy2: np.ndarray        # (N, 2) matched positions in image 2, pixels
    cov: np.ndarray        # (N, 2, 2) covariance of xy2, pixels^2
    affine: np.ndarray     # (N, 2, 2) the geometric transform A
    radiometric: np.ndarray  # (N, 2) r0, r1
    sigma0: np.ndarray     # (N,) residual std of the gray values
    rho: np.ndarray        # (N,) correlation of template and resampled patch
    iterations: np.ndarray  # (N,) Gauss-Newton iterations used
    ok: np.ndarray         # (N,) converged and passed the checks


def lsm_refine(img1: np.ndarray, xy1: np.ndarray, img2: np.ndarray, xy2_init: np.ndarray,
               half: int = 7, max_iter: int = 20, tol: float = 1e-3, affine_init: np.ndarray | None = None,
               min_rho: float = 0.8, max_sigma_px: float = 0.1,
               scale_range: tuple[float, float] = (0.67, 1.5)) -> LSMResult:
    """Least-squares matching of template patches of image 1 in image 2 (Gruen).

    img1, img2: (H, W) gray. xy1: (N, 2) template centres in image 1 (sampled exactly at
    these positions, so they may be sub-pixel). xy2_init: (N, 2) starting positions in
    image 2, within about a pixel. half: the patch is (2 half + 1)^2 pixels. affine_init:
    (N, 2, 2) or (2, 2) starting A (identity if None), e.g. from the nominal geometry.
    Iteration stops when the position update is below ``tol`` pixels. A match passes when it
    converged, the correlation after resampling is at least ``min_rho``, the standard
    deviation of both coordinates is at most ``max_sigma_px`` and the singular values of
    A are within ``scale_range``.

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
    dy, dx = np.mgrid[-half:half + 1, -half:half + 1].astype(np.float64)
    dx, dy = dx.ravel(), dy.ravel()
    m = dx.size
    c1 = ndimage.spline_filter(g1, order=3)
    c2 = ndimage.spline_filter(g2, order=3)
    gy2, gx2 = np.gradient(g2)
    cgx, cgy = ndimage.spline_filter(gx2, order=3), ndimage.spline_filter(gy2, order=3)

    def sample(coef, x, y):
        return ndimage.map_coordinates(coef, [y.ravel(), x.ravel()], order=3, mode="nearest",
                                       prefilter=False).reshape(x.shape)

    tpl = sample(c1, p1[:, :1] + dx, p1[:, 1:] + dy)                  # (n, m)
    A = np.broadcast_to(np.eye(2) if affine_init is None else np.asarray(affine_init, float),
                        (n, 2, 2)).copy()
    r = np.tile([0.0, 1.0], (n, 1))
    active = np.ones(n, bool)
    iters = np.zeros(n, int)
    conv = np.zeros(n, bool)
    sigma0 = np.full(n, np.inf)
    cov = np.full((n, 2, 2), np.inf)
    for it in range(max_iter):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        Ai, ti, ri = A[idx], t[idx], r[idx]
        x = ti[:, :1] + Ai[:, 0, :1] * dx + Ai[:, 0, 1:] * dy
        y = ti[:, 1:] + Ai[:, 1, :1] * dx + Ai[:, 1, 1:] * dy
        g = sample(c2, x, y)
        gx, gy = sample(cgx, x, y), sample(cgy, x, y)
        v = tpl[idx] - (ri[:, :1] + ri[:, 1:] * g)
        s = ri[:, 1:]
        J = np.stack([s * gx * dx, s * gx * dy, s * gy * dx, s * gy * dy, s * gx, s * gy,
                      np.ones_like(g), g], axis=2)                     # (k, m, 8)
        N = np.einsum("kmi,kmj->kij", J, J)
        b = np.einsum("kmi,km->ki", J, v)
        try:
            Ninv = np.linalg.inv(N)
        except np.linalg.LinAlgError:
            Ninv = np.linalg.pinv(N)
        d = np.einsum("kij,kj->ki", Ninv, b)
        A[idx, 0, 0] += d[:, 0]
        A[idx, 0, 1] += d[:, 1]
        A[idx, 1, 0] += d[:, 2]
        A[idx, 1, 1] += d[:, 3]
        t[idx] += d[:, 4:6]
        r[idx] += d[:, 6:8]
        iters[idx] += 1
        s0 = np.sqrt(np.einsum("km,km->k", v, v) / (m - 8))
        sigma0[idx] = s0
        cov[idx] = (s0 ** 2)[:, None, None] * Ninv[:, 4:6, 4:6]
        done = np.abs(d[:, 4:6]).max(axis=1) < tol
        conv[idx[done]] = True
        lost = ~np.all(np.isfinite(d), axis=1) | (np.abs(t[idx] - xy2_init[idx]).max(axis=1) > 3 + half)
        active[idx[done | lost]] = False
        conv[idx[lost]] = False
    # correlation of the template with the resampled patch at the solution
    x = t[:, :1] + A[:, 0, :1] * dx + A[:, 0, 1:] * dy
    y = t[:, 1:] + A[:, 1, :1] * dx + A[:, 1, 1:] * dy
    g = sample(c2, x, y)
    a0 = tpl - tpl.mean(1, keepdims=True)
    b0 = g - g.mean(1, keepdims=True)
    rho = np.einsum("km,km->k", a0, b0) / np.sqrt(np.einsum("km,km->k", a0, a0)
                                                   * np.einsum("km,km->k", b0, b0) + 1e-12)
    sv = np.linalg.svd(A, compute_uv=False) if n else np.zeros((0, 2))
    with np.errstate(invalid="ignore"):
        sd = np.sqrt(np.maximum(cov[:, 0, 0], cov[:, 1, 1]))
    h2, w2 = g2.shape
    inside = (t[:, 0] >= half) & (t[:, 0] < w2 - half - 1) & (t[:, 1] >= half) & (t[:, 1] < h2 - half - 1)
    ok = (conv & (rho >= min_rho) & (sd <= max_sigma_px) & inside
          & (sv.min(axis=1) >= scale_range[0]) & (sv.max(axis=1) <= scale_range[1]))
    return LSMResult(t, cov, A, r, sigma0, rho, iters, ok)
