"""Bayer mosaics to the gray images the processing matches on: half resolution (the mean of
each 2x2 cell) or full (OpenCV's edge-aware demosaic)."""

from __future__ import annotations

import numpy as np

# OpenCV names a Bayer pattern by its second row's first two pixels: RGGB is its "BG"
_EA_CODES = {
    "RGGB": "COLOR_BayerBG2BGR_EA",
    "GRBG": "COLOR_BayerGB2BGR_EA",
    "GBRG": "COLOR_BayerGR2BGR_EA",
    "BGGR": "COLOR_BayerRG2BGR_EA",
}
RESOLUTIONS = ("half", "full")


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
    b = _checked_raw(raw, bits)
    if b.dtype == np.uint8:
        return bayer_to_gray_half(b, out=out)
    return _to_uint8(bayer_to_gray_half(b) >> np.uint16(bits - 8), out)


def _checked_raw(raw: np.ndarray, bits: int) -> np.ndarray:
    """``raw`` as an array, or ``ValueError`` when it is not uint8 or uint16 of 9..16 bits."""
    b = np.asarray(raw)
    if b.dtype != np.uint8 and (b.dtype != np.uint16 or not 8 < bits <= 16):
        raise ValueError(
            f"raw frames are uint8, or uint16 with 9..16 bits; got {b.dtype} with {bits} bits"
        )
    return b


def _to_uint8(g: np.ndarray, out: np.ndarray | None) -> np.ndarray:
    """``g`` clipped to 255 as uint8, into ``out`` (checked) if given."""
    if out is None:
        out = np.empty(g.shape, np.uint8)
    elif out.shape != g.shape or out.dtype != np.uint8:
        raise ValueError(f"out must be uint8{g.shape}, got {out.dtype}{out.shape}")
    return np.minimum(g, 255, out=out, casting="unsafe")


def gray_shape(raw_shape: tuple[int, ...], resolution: str) -> tuple[int, int]:
    """The (rows, cols) of the gray image ``gray8`` makes of a raw frame of ``raw_shape``."""
    d = 2 if resolution == "half" else 1
    return raw_shape[0] // d, raw_shape[1] // d


def full_gray8(
    raw: np.ndarray, bits: int = 8, pattern: str = "RGGB", out: np.ndarray | None = None
) -> np.ndarray:
    """The 8-bit gray full-resolution image of a raw frame: a Bayer mosaic demosaiced
    edge-aware (OpenCV's ``_EA``), its gray the mean of R, G, G, B as in ``half_gray8``;
    a gray camera's (``pattern`` "") as it is.

    raw: (H, W) uint8, or uint16 holding ``bits`` significant bits; pattern: the Bayer cell
    (RGGB, GRBG, GBRG, BGGR) or "". Returns (H, W) uint8, the top 8 of the ``bits`` bits,
    written into ``out`` if given.
    """
    b = _checked_raw(raw, bits)
    if b.ndim != 2 or b.shape[0] % 2 or b.shape[1] % 2:
        raise ValueError(f"a raw frame must be 2-D with even sides, got shape {b.shape}")
    if pattern and pattern not in _EA_CODES:
        raise ValueError(f"Bayer pattern {pattern!r}: one of {sorted(_EA_CODES)} or ''")
    if pattern:
        import cv2  # here: the nodes that import this module for half_gray8 start faster

        bgr = cv2.demosaicing(b, getattr(cv2, _EA_CODES[pattern])).astype(np.uint32)
        g = (bgr[..., 0] + 2 * bgr[..., 1] + bgr[..., 2] + 2) // 4
    else:
        g = b.astype(np.uint32)
    if b.dtype == np.uint16:
        g >>= bits - 8
    return _to_uint8(g, out)


def gray8(
    raw: np.ndarray,
    resolution: str,
    bits: int = 8,
    pattern: str = "RGGB",
    out: np.ndarray | None = None,
) -> np.ndarray:
    """``half_gray8`` or ``full_gray8`` of ``raw`` by ``resolution`` ("half" | "full");
    ``out`` (the right shape, uint8) receives it."""
    if resolution == "half":
        return half_gray8(raw, bits, out=out)
    if resolution != "full":
        raise ValueError(f"resolution {resolution!r}: one of {RESOLUTIONS}")
    return full_gray8(raw, bits, pattern, out)
