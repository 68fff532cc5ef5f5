"""Stereo accuracy measures of the Middlebury benchmark, and its test pairs.

The teddy pair (``data/stereo/middlebury2003/teddy``, quarter size) ships without an
occlusion mask: a left pixel is non-occluded where its ground-truth disparity agrees within
1 px with the right ground truth at column x - d (the data's README).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from nodes.lib.datasets import TEDDY  # noqa: E402


def load_teddy(folder: str | Path = TEDDY) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(left gray uint8, right gray uint8, GT left disparity float32 px (NaN unknown),
    non-occluded mask bool)."""
    folder = Path(folder)
    imgs = []
    for name in ("im2.png", "im6.png"):
        im = cv2.imread(str(folder / name), cv2.IMREAD_GRAYSCALE)
        if im is None:
            raise FileNotFoundError(f"cannot read Middlebury image {folder / name}")
        imgs.append(im)
    gts = []
    for name in ("disp2.pgm", "disp6.pgm"):
        g = cv2.imread(str(folder / name), cv2.IMREAD_UNCHANGED)
        if g is None:
            raise FileNotFoundError(f"cannot read Middlebury ground truth {folder / name}")
        g = g.astype(np.float32) / 4.0
        g[g == 0] = np.nan
        gts.append(g)
    return imgs[0], imgs[1], gts[0], nonoccluded_mask(gts[0], gts[1])


def nonoccluded_mask(gt_left: np.ndarray, gt_right: np.ndarray, tol: float = 1.0) -> np.ndarray:
    """Left pixels whose GT disparity d agrees within ``tol`` px with the right GT at x - d."""
    h, w = gt_left.shape
    xs = np.arange(w)[None, :] - np.rint(np.nan_to_num(gt_left, nan=-1e6)).astype(np.int64)
    inside = (xs >= 0) & (xs < w) & np.isfinite(gt_left)
    xr = np.clip(xs, 0, w - 1)
    gr = gt_right[np.arange(h)[:, None], xr]
    return inside & np.isfinite(gr) & (np.abs(gr - gt_left) <= tol)


def bad_pixels(disp: np.ndarray, gt: np.ndarray, mask: np.ndarray, threshold: float = 2.0) -> dict:
    """Middlebury bad-`threshold` over ``mask``: share of pixels off by more than ``threshold``
    px, with invalid (non-finite) counted as bad (``bad``) and over valid ones only
    (``bad_valid``), and the invalid share (``invalid``); all in percent."""
    m = mask & np.isfinite(gt)
    n = int(m.sum())
    if n == 0:
        raise ValueError("bad_pixels: the mask selects no pixel with ground truth")
    d = disp[m]
    valid = np.isfinite(d)
    err = np.abs(d[valid] - gt[m][valid])
    nbad = int((err > threshold).sum())
    return {
        "bad": 100.0 * (nbad + int((~valid).sum())) / n,
        "bad_valid": 100.0 * nbad / max(int(valid.sum()), 1),
        "invalid": 100.0 * float((~valid).mean()),
        "n": n,
    }


def distort(image: np.ndarray, seed: int = 0) -> np.ndarray:
    """The issue's radiometric distortion: I' = 0.7 I (1 - 0.3 r^2) + 20 + N(0, 2),
    r = 1 at the image corners; returns uint8."""
    h, w = image.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    cy, cx = (h - 1) / 2.0, (w - 1) / 2.0
    r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (cx**2 + cy**2)
    rng = np.random.default_rng(seed)
    out = (
        0.7 * image.astype(np.float64) * (1.0 - 0.3 * r2) + 20.0 + rng.normal(0.0, 2.0, image.shape)
    )
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
