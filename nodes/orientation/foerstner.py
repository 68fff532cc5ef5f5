"""Förstner interest points (Förstner & Gülch 1987) with sub-pixel location.

w = det N / tr N (the precision of the point) and q = 4 det N / (tr N)^2 (its roundness)
on the Gaussian-smoothed structure tensor N come from ``skimage.feature.corner_foerstner``.
The sub-pixel location is Förstner's own estimator: the point closest, in the least-squares
sense, to all edge lines in the window, x = (sum g g^T)^-1 sum g g^T p.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from skimage.feature import corner_foerstner, peak_local_max


def foerstner_points(
    image: np.ndarray,
    sigma: float = 1.5,
    q_min: float = 0.5,
    w_factor: float = 1.0,
    min_distance: int = 5,
    max_points: int | None = None,
    border: int = 12,
    grid: int = 1,
    sigma_subpix: float = 3.0,
    subpixel: str = "peak",
) -> tuple[np.ndarray, np.ndarray]:
    """Förstner points of a gray image.

    image: (H, W) gray, any numeric dtype. sigma: integration scale of the structure
    tensor in pixels. ``subpixel``: ``"corner"`` is Förstner's corner estimator (the point
    nearest all edge lines in a Gaussian window of ``sigma_subpix`` pixels; a wider window
    lessens its pull toward the inside of a corner, 0.05 px at 3 px), right for corners but
    not for the blob-like points of a natural texture; ``"peak"`` (default) fits a
    paraboloid to w around its maximum, which suits both. A point is kept where q > ``q_min``
    and w > ``w_factor`` * mean(w) (Förstner's threshold rule), at a local maximum of w at
    least ``min_distance`` pixels from any other, and ``border`` pixels from the image edge.
    ``max_points`` keeps the strongest, distributed over a ``grid`` x ``grid`` set of cells so
    that points cover the image evenly (one cell when ``grid`` is 1).

    Returns ``xy`` (N, 2) float64 sub-pixel positions (x = column, y = row, pixel centres at
    integers, OpenCV's convention) and ``w`` (N,) the precision measure at each point,
    strongest first within each cell.
    """
    img = np.asarray(image)
    if img.ndim != 2 or min(img.shape) < 2 * border + 3:
        raise ValueError(
            f"foerstner_points needs a 2-D image larger than the border, got {img.shape}"
        )
    if not np.issubdtype(img.dtype, np.number):
        raise ValueError(f"foerstner_points needs a numeric image, got dtype {img.dtype}")
    img = img.astype(np.float64)
    w, q = corner_foerstner(img, sigma=sigma)
    mask = (q > q_min) & (w > w_factor * w.mean())
    score = np.where(mask, w, 0.0)
    rc = peak_local_max(
        score, min_distance=min_distance, threshold_abs=1e-12, exclude_border=border
    )
    if len(rc) == 0:
        return np.zeros((0, 2)), np.zeros(0)
    if subpixel == "corner":
        xy = _subpixel(img, rc, sigma_subpix)
    elif subpixel == "peak":
        xy = _peak(score, rc)
    else:
        raise ValueError(f"subpixel must be 'corner' or 'peak', got {subpixel!r}")
    ww = score[rc[:, 0], rc[:, 1]]
    # the window estimator may jump to a neighbouring corner when two are close: keep it local
    ok = np.all(np.abs(xy - rc[:, ::-1]) <= 1.5, axis=1)
    xy, ww = xy[ok], ww[ok]
    if max_points is not None and len(xy) > max_points:
        xy, ww = _select(xy, ww, img.shape, max_points, grid)
    else:
        order = np.argsort(-ww)
        xy, ww = xy[order], ww[order]
    return xy, ww


def _subpixel(img: np.ndarray, rc: np.ndarray, sigma: float, iterations: int = 5) -> np.ndarray:
    gy, gx = np.gradient(img)
    yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]].astype(np.float64)
    # window sums of g g^T and g g^T p, Gaussian weighted as the structure tensor
    f = lambda a: ndimage.gaussian_filter(a, sigma)  # noqa: E731
    nxx, nxy, nyy = f(gx * gx), f(gx * gy), f(gy * gy)
    bx = f(gx * gx * xx + gx * gy * yy)
    by = f(gx * gy * xx + gy * gy * yy)
    # the estimate depends on where the window sits (the corner tip's mixed gradients pull
    # it): re-centre the window on the estimate until it stops moving
    maps = np.stack([nxx, nxy, nyy, bx, by])
    out = rc[:, ::-1].astype(np.float64)
    for _ in range(iterations):
        a, b, d, ux, uy = (
            ndimage.map_coordinates(m, [out[:, 1], out[:, 0]], order=1, mode="nearest")
            for m in maps
        )
        det = a * d - b * b
        det = np.where(np.abs(det) > 1e-12, det, np.nan)
        new = np.stack([(d * ux - b * uy) / det, (a * uy - b * ux) / det], axis=1)
        bad = ~np.all(np.isfinite(new), axis=1)
        new[bad] = out[bad]
        out = new
    return out


def _peak(w: np.ndarray, rc: np.ndarray) -> np.ndarray:
    r, c = rc[:, 0], rc[:, 1]
    out = rc[:, ::-1].astype(np.float64)
    for k, (dr, dc) in enumerate(((0, 1), (1, 0))):
        a, b, d = w[r - dr, c - dc], w[r, c], w[r + dr, c + dc]
        den = a - 2 * b + d
        with np.errstate(invalid="ignore", divide="ignore"):
            off = np.where(den < 0, 0.5 * (a - d) / den, 0.0)
        out[:, k] += np.clip(off, -0.5, 0.5)
    return out


def _select(xy, ww, shape, max_points, grid):
    h, w = shape
    cell = np.minimum((xy[:, 1] * grid / h).astype(int), grid - 1) * grid + np.minimum(
        (xy[:, 0] * grid / w).astype(int), grid - 1
    )
    per = int(np.ceil(max_points / (grid * grid)))
    keep = []
    for k in range(grid * grid):
        idx = np.flatnonzero(cell == k)
        keep.append(idx[np.argsort(-ww[idx])][:per])
    keep = np.concatenate(keep)
    keep = keep[np.argsort(-ww[keep])][:max_points]
    return xy[keep], ww[keep]
