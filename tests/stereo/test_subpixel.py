"""Sub-pixel refinement on the images (``refine_continuous``) against known disparities."""

import cv2
import numpy as np
import pytest

from nodes.stereo.sgm import MatchParams, match
from nodes.stereo.subpixel import refine_continuous
from tests.stereo.synthetic import texture

BASE = 14.0  # px, the plane's disparity


def bump_pair(seed=5, amp=1.0, sigma=2.0):
    """Left texture and right view of a plane of disparity BASE with 15 Gaussian bumps
    (``amp`` px high, ``sigma`` px wide: stones a fraction of a pixel of disparity)."""
    left = texture(seed, 300)[:200, :300]
    h, w = left.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    centres = [(50 + 50 * i, 60 + 50 * j) for i in range(3) for j in range(5)]

    def disparity(x, y):
        d = np.full(x.shape, BASE, np.float32)
        for cy, cx in centres:
            d += amp * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma**2))
        return d

    x = xx.copy()
    for _ in range(6):  # the left point x seen at right pixel x' solves x - d(x) = x'
        x = xx + disparity(x, yy)
    right = cv2.remap(left, x, yy, cv2.INTER_CUBIC)
    return left, right, disparity(xx, yy), centres


def test_refinement_on_the_images_keeps_small_bumps():
    left, right, truth, centres = bump_pair()
    inner = (slice(8, -8), slice(40, -8))
    flat = np.abs(truth - BASE)[inner] < 0.01
    got = {}
    for r in (0, 1):
        d = match(left, right, 32, 0, MatchParams(subpixel_radius=2, refine_radius=r))
        peak = np.nanmedian([d[cy, cx] - BASE for cy, cx in centres])
        rms = float(np.sqrt(np.nanmean((d - truth)[inner][flat] ** 2)))
        got[r] = (peak, rms, np.isfinite(d[inner]).mean())
    # the Census window cost (5 x 5) averages a bump over 9 x 7 + 5 x 5 px: measured 0.45 of
    # its height and 0.045 px rms on the plane; on the images' 3 x 3 window 0.72 and 0.003
    assert got[1][0] > 0.65 and got[1][0] > 1.4 * got[0][0], got
    assert got[1][1] < 0.02 and got[1][1] < 0.5 * got[0][1], got
    assert got[1][2] >= got[0][2] > 0.97, got


def test_refinement_bad_input_named():
    d = np.zeros((10, 12), np.float32)
    img = np.zeros((10, 12), np.uint8)
    with pytest.raises(ValueError, match="float32"):
        refine_continuous(d.astype(np.float64), img, img)
    with pytest.raises(ValueError, match="do not match"):
        refine_continuous(d, img[:, :10], img)
    with pytest.raises(ValueError, match="radius"):
        refine_continuous(d, img, img, radius=0)
