"""One stereo job, end to end: rectify, match, depth (what a matcher replica does per pair)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from nodes.stereo.depth import depth_fields
from nodes.stereo.rectify import Rectification, rectify_pair
from nodes.stereo.sgm import MatchParams, match


def invalidate_outside(disp: np.ndarray, left_ok: np.ndarray, right_ok: np.ndarray) -> np.ndarray:
    """NaN where the left pixel or its match x - d lies outside the source images' footprint
    in the rectified frame (there the images are black and a match is a guess); in place."""
    h, w = disp.shape
    ok = np.isfinite(disp)
    ys, xs = np.nonzero(ok)
    xr = np.rint(xs - disp[ys, xs]).astype(np.int64)
    good = left_ok[ys, xs] & (xr >= 0) & (xr < w)
    good[good] &= right_ok[ys[good], xr[good]]
    disp[ys[~good], xs[~good]] = np.nan
    return disp


@dataclass
class PairResult:
    rect: Rectification
    disparity: np.ndarray  # (h, w) float32 px on the left rectified grid, NaN invalid
    min_disparity: int
    n_disparities: int
    fields: dict  # depth_map scalar fields (without the job's ids)
    arrays: dict  # depth_map arrays
    timings: dict = field(default_factory=dict)


def match_pair(
    left: np.ndarray,
    right: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    R_left: np.ndarray,
    C_left: np.ndarray,
    R_right: np.ndarray,
    C_right: np.ndarray,
    z_range: tuple[float, float],
    params: MatchParams = MatchParams(),
    margin_px: float = 4.0,
    max_disparities: int = 256,
    workspace: dict | None = None,
) -> PairResult:
    """Depth of the left image of a pair of frames of one camera.

    left, right: (h, w) uint8 half-resolution gray frames; K, dist: their camera model;
    R_*, C_*: poses (bin -> camera, centre metres); z_range: (z_min, z_max) bin-frame terrain
    heights in metres (nominal height -+ relief), which set the disparity search range, at
    most ``max_disparities`` wide. Returns the rectification, the disparity and the
    depth_map fields and arrays.
    """
    left, right = np.asarray(left), np.asarray(right)
    if (
        left.ndim != 2
        or left.dtype != np.uint8
        or right.shape != left.shape
        or right.dtype != np.uint8
    ):
        raise ValueError(
            f"match_pair needs two uint8 gray images of one shape, got "
            f"{left.dtype} {left.shape} and {right.dtype} {right.shape}"
        )
    t0 = time.perf_counter()
    h, w = left.shape
    rect = rectify_pair(K, dist, R_left, C_left, R_right, C_right, (w, h))
    d0, nd = rect.disparity_range(float(z_range[0]), float(z_range[1]), margin_px)
    if nd > max_disparities:
        raise ValueError(
            f"disparity range {nd} px (from {d0}) exceeds max_disparities "
            f"{max_disparities}: check the poses and the terrain height range {z_range}"
        )
    L, R = rect.apply(left, right)
    t1 = time.perf_counter()
    disp = match(L, R, nd, d0, params, workspace)
    invalidate_outside(disp, *rect.footprints(left.shape))
    t2 = time.perf_counter()
    arrays, extra = depth_fields(rect, disp)
    fields = {"min_disparity": d0, "n_disparities": nd, **extra}
    return PairResult(
        rect,
        disp,
        d0,
        nd,
        fields,
        arrays,
        {"rectify_s": t1 - t0, "match_s": t2 - t1, "total_s": time.perf_counter() - t0},
    )
