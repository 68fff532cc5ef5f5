"""The gray the camera node makes of a raw frame: half (2x2 mean) or full (edge-aware
demosaic), and the camera model that goes with each."""

from __future__ import annotations

import numpy as np
import pytest

from nodes.lib.calibration import CameraModel
from nodes.lib.debayer import full_gray8, gray8, half_gray8

# where R, G, B sit in the 2x2 cell of each pattern: (row, col) of R and of B
CELLS = {"RGGB": ((0, 0), (1, 1)), "BGGR": ((1, 1), (0, 0)), "GRBG": ((0, 1), (1, 0)),
         "GBRG": ((1, 0), (0, 1))}  # fmt: skip


def mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """The Bayer mosaic a camera of ``pattern`` takes of ``rgb`` (H, W, 3)."""
    (ry, rx), (by, bx) = CELLS[pattern]
    out = rgb[..., 1].copy()
    out[ry::2, rx::2] = rgb[ry::2, rx::2, 0]
    out[by::2, bx::2] = rgb[by::2, bx::2, 2]
    return out


def smooth_scene(h: int = 64, w: int = 80) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    r = 60 + 120 * x / w
    g = 90 + 80 * np.sin(y / 9.0) * np.cos(x / 13.0)
    b = 40 + 150 * y / h
    return np.stack([r, g, b], -1).round().clip(0, 255).astype(np.uint8)


@pytest.mark.parametrize("pattern", sorted(CELLS))
def test_full_gray_is_the_scenes_gray_at_every_pixel_for_each_pattern(pattern):
    rgb = smooth_scene()
    r, g, b = np.moveaxis(rgb.astype(int), -1, 0)
    want = (r + 2 * g + b) / 4
    got = full_gray8(mosaic(rgb, pattern), 8, pattern).astype(int)
    inner = (slice(3, -3), slice(3, -3))  # the demosaic's border rows are extrapolated
    assert got.shape == rgb.shape[:2]
    assert np.abs(got - want)[inner].max() <= 3
    # a pattern with G elsewhere is not the same image: the test can tell (R and B swapped
    # are, for this gray)
    other = {"RGGB": "GRBG", "GRBG": "RGGB", "BGGR": "GBRG", "GBRG": "BGGR"}[pattern]
    assert np.abs(full_gray8(mosaic(rgb, pattern), 8, other).astype(int) - want)[inner].max() > 8


def test_full_gray_binned_is_the_half_gray():
    raw = mosaic(smooth_scene(), "RGGB")
    full = full_gray8(raw).astype(np.float64)
    binned = full.reshape(32, 2, 40, 2).mean(axis=(1, 3))
    assert np.abs(binned - half_gray8(raw))[2:-2, 2:-2].max() <= 3


def test_sixteen_bit_frames_keep_their_top_eight_bits_and_gray_cameras_stay_as_they_are():
    raw8 = mosaic(smooth_scene(), "GRBG")
    raw12 = raw8.astype(np.uint16) << 4 | 0x9  # 12 significant bits
    assert (
        np.abs(full_gray8(raw12, 12, "GRBG").astype(int) - full_gray8(raw8, 8, "GRBG")).max() <= 1
    )
    mono = np.arange(48, dtype=np.uint16).reshape(6, 8) << 6
    assert np.array_equal(full_gray8(mono, 14, ""), (mono >> 6).astype(np.uint8))
    out = np.empty((6, 8), np.uint8)
    assert gray8(mono, "full", 14, "", out=out) is out and np.array_equal(out, mono >> 6)
    with pytest.raises(ValueError, match="resolution"):
        gray8(mono, "quarter", 14, "")
    with pytest.raises(ValueError, match="pattern"):
        full_gray8(raw8, 8, "RGBG")


def test_the_camera_model_of_an_image_follows_its_size():
    K = np.array([[1000.0, 0, 639.5], [0, 1000.0, 511.5], [0, 0, 1]])
    cam = CameraModel("c", 1280, 1024, K, np.zeros(5), np.eye(3), np.zeros(3))
    assert cam.for_image((1024, 1280)) is cam
    half = cam.for_image((512, 640))
    assert np.allclose(half.K, cam.half().K) and (half.width, half.height) == (640, 512)
    with pytest.raises(ValueError, match="neither full"):
        cam.for_image((500, 640))
