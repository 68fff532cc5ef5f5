"""Disparity to depth on the rectified reference camera (the depth_map contract).

``depth_map`` (nodes/README.md): ``K`` the rectified pinhole (dist all zero), ``R``, ``C``
its pose (bin -> rectified camera, centre), ``depth`` the z distance in metres, NaN where
``valid`` is false. With both rectified cameras sharing K and R, Z = f B / d.
"""

from __future__ import annotations

import numpy as np

from nodes.stereo.rectify import Rectification


def disparity_to_depth(
    disparity: np.ndarray, focal: float, baseline: float, min_disparity: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """(depth (H, W) float32 metres, NaN invalid; valid (H, W) bool).

    disparity: (H, W) pixels, NaN/inf invalid; focal: pixels; baseline: metres. Disparities
    below ``min_disparity`` px (points at or beyond infinity) are invalid."""
    d = np.asarray(disparity, np.float32)
    if d.ndim != 2:
        raise ValueError(f"disparity must be 2-D, got shape {d.shape}")
    if not (focal > 0 and baseline > 0):
        raise ValueError(f"focal ({focal} px) and baseline ({baseline} m) must be > 0")
    valid = np.isfinite(d) & (d >= min_disparity)
    depth = np.full(d.shape, np.nan, np.float32)
    depth[valid] = np.float32(focal * baseline) / d[valid]
    return depth, valid


def depth_fields(rect: Rectification, disparity: np.ndarray) -> tuple[dict, dict]:
    """The arrays and the geometry fields of a ``depth_map`` message from a disparity map on
    ``rect``'s left rectified grid: ({depth, valid, K, dist, R, C}, {valid_fraction})."""
    depth, valid = disparity_to_depth(disparity, rect.focal, rect.baseline)
    arrays = {
        "depth": depth,
        "valid": valid,
        "K": rect.K.astype(np.float64),
        "dist": np.zeros(5),
        "R": rect.R.astype(np.float64),
        "C": rect.C_left.astype(np.float64),
    }
    return arrays, {"valid_fraction": float(valid.mean()) if valid.size else 0.0}
