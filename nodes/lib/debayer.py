"""Bayer mosaics to the gray half-resolution images the processing matches on."""

from __future__ import annotations

import numpy as np


def bayer_to_gray_half(bayer: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Gray image at half resolution: the mean of each 2x2 RGGB cell.

    bayer: (H, W) uint8 or uint16 RGGB mosaic, H and W even. Returns (H/2, W/2) of the
    same dtype, rounded, written into ``out`` if given (e.g. a publisher's shared-memory
    loan, so that the frame is sent without a copy). Half-resolution pixel (u, v) is centred on
    full-resolution (2u + 0.5, 2v + 0.5) (see ``nodes.lib.calibration.CameraModel.half``).
    """
    b = np.asarray(bayer)
    if b.ndim != 2 or b.shape[0] % 2 or b.shape[1] % 2:
        raise ValueError(f"a Bayer mosaic must be 2-D with even sides, got shape {b.shape}")
    h, w = b.shape
    s = b.reshape(h // 2, 2, w // 2, 2).astype(np.uint32).sum(axis=(1, 3))
    if out is None:
        out = np.empty((h // 2, w // 2), b.dtype)
    elif out.shape != (h // 2, w // 2) or out.dtype != b.dtype:
        raise ValueError(f"out must be {b.dtype}{(h // 2, w // 2)}, got {out.dtype}{out.shape}")
    s += 2
    return np.floor_divide(s, 4, out=out, casting="unsafe")


def half_gray8(raw: np.ndarray, bits: int = 8, out: np.ndarray | None = None) -> np.ndarray:
    """The 8-bit gray half-resolution image of a raw frame, Bayer or gray alike (the 2x2
    mean holds one cell of any Bayer pattern; of a gray camera it is 2x2 binning).

    raw: (H, W) uint8, or uint16 holding ``bits`` significant bits (Mono12, BayerRG16, ...).
    Returns (H/2, W/2) uint8, the top 8 of the ``bits`` bits, written into ``out`` if given.
    """
    b = np.asarray(raw)
    if b.dtype == np.uint8:
        return bayer_to_gray_half(b, out=out)
    if b.dtype != np.uint16 or not 8 < bits <= 16:
        raise ValueError(
            f"raw frames are uint8, or uint16 with 9..16 bits; got {b.dtype} with {bits} bits"
        )
    g = bayer_to_gray_half(b) >> np.uint16(bits - 8)
    if out is None:
        out = np.empty(g.shape, np.uint8)
    elif out.shape != g.shape or out.dtype != np.uint8:
        raise ValueError(f"out must be uint8{g.shape}, got {out.dtype}{out.shape}")
    return np.minimum(g, 255, out=out, casting="unsafe")
