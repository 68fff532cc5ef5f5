"""Quality figures of a fused DEM against a truth raster, and of a blended landing site.

``dem_metrics`` is what the end-of-run report calls for ``dem/pel_dem.tif`` and
``dem/pel_dem_preview.tif`` against ``truth/height.tif`` (same grid). ``inclusion_metrics``
checks the inclusion of the site into the base DEM (issue #7's blend targets); the fusion
node writes its result to ``tiles/blend_metrics.json``.
"""
from __future__ import annotations

import math

import numpy as np

from nodes.geotiff import Raster


def _array(a) -> np.ndarray:
    return np.asarray(a.data if isinstance(a, Raster) else a, dtype=np.float64)


def fit_plane(z: np.ndarray, mask: np.ndarray, res: float = 1.0) -> np.ndarray:
    """Least-squares plane ``p0 + p1 x + p2 y`` (x along cols, y along rows, both in units of
    ``res``) of ``z`` (rows, cols) over ``mask``; returns the plane evaluated on the grid."""
    rr, cc = np.nonzero(mask)
    if rr.size < 3:
        raise ValueError(f"a plane needs at least 3 cells, the mask has {rr.size}")
    A = np.column_stack([np.ones(rr.size), cc * res, rr * res])
    p, *_ = np.linalg.lstsq(A, z[rr, cc], rcond=None)
    R, Cc = np.mgrid[0:z.shape[0], 0:z.shape[1]]
    return p[0] + p[1] * Cc * res + p[2] * R * res


def plane_gradient(z: np.ndarray, mask: np.ndarray, res: float) -> np.ndarray:
    """Gradient (dz/dx east, dz/dy north) of the plane fitted to ``z`` over ``mask``; a north-up
    raster's rows run southwards."""
    rr, cc = np.nonzero(mask)
    A = np.column_stack([np.ones(rr.size), cc * res, rr * res])
    p, *_ = np.linalg.lstsq(A, z[rr, cc], rcond=None)
    return np.array([p[1], -p[2]])


def _rms(e):
    return float(np.sqrt(np.mean(e * e))) if e.size else float("nan")


def dem_metrics(dem, truth, usable=None, filled=None, edges=None, res: float | None = None,
                seam_width: int = 2, interior_distance: int = 8) -> dict:
    """Error figures of ``dem`` against ``truth``, both (rows, cols) metres on one grid.

    usable: bool mask of the area to score (default: where truth is finite).
    filled: bool mask of filled cells (quality layer); scored in coverage, not in the plane fit.
    edges: footprint-border counts (quality layer ``edges``); cells within ``seam_width`` of a
      border are the seams, cells farther than ``interior_distance`` the interior.
    Returns (metres and fractions): ``rmse`` and ``mean`` before any correction; after removing
    the best plane between DEM and truth (the datum): ``rmse_plane``, ``median_abs_plane``,
    ``p95_abs_plane``, ``max_abs_plane``, and the plane's ``offset`` and ``tilt_deg``;
    ``coverage``, ``filled_fraction``; ``seam_rmse``, ``interior_rmse``, ``seam_ratio``.
    """
    from scipy import ndimage
    d, t = _array(dem), _array(truth)
    if d.shape != t.shape:
        raise ValueError(f"DEM {d.shape} and truth {t.shape} are not on the same grid")
    if res is None:
        res = dem.res if isinstance(dem, Raster) else 1.0
    area = np.isfinite(t) if usable is None else (np.asarray(usable, bool) & np.isfinite(t))
    if not area.any():
        raise ValueError("no usable truth cell to score")
    fil = np.zeros(d.shape, bool) if filled is None else np.asarray(filled, bool)
    have = area & np.isfinite(d)
    meas = have & ~fil
    e = d - t
    out = {"n_cells": int(area.sum()), "coverage": float(have.sum() / area.sum()),
           "filled_fraction": float((area & fil).sum() / area.sum()),
           "rmse": _rms(e[have]), "mean": float(e[have].mean()) if have.any() else float("nan"),
           "median_abs": float(np.median(np.abs(e[have]))) if have.any() else float("nan")}
    if meas.sum() >= 3:
        plane = fit_plane(np.where(meas, e, 0.0), meas, res)
        ep = e - plane
        a = np.abs(ep[have])
        g = plane_gradient(np.where(meas, e, 0.0), meas, res)
        out.update(rmse_plane=_rms(ep[have]), median_abs_plane=float(np.median(a)),
                   p95_abs_plane=float(np.percentile(a, 95)), max_abs_plane=float(a.max()),
                   offset=float(plane[d.shape[0] // 2, d.shape[1] // 2]),
                   tilt_deg=float(math.degrees(math.atan(np.hypot(*g)))))
        if edges is not None:
            border = np.asarray(edges) > 0
            dist = ndimage.distance_transform_edt(~border)
            seam = meas & (dist <= seam_width)
            inner = meas & (dist > interior_distance)
            out["seam_rmse"] = _rms(ep[seam])
            out["interior_rmse"] = _rms(ep[inner])
            out["seam_ratio"] = (out["seam_rmse"] / out["interior_rmse"]
                                 if inner.any() and seam.any() else float("nan"))
    return out


def highpass(z: np.ndarray, sigma_cells: float) -> np.ndarray:
    """``z`` minus its Gaussian low-pass of ``sigma_cells`` (reflecting borders)."""
    from scipy import ndimage
    return z - ndimage.gaussian_filter(z, sigma_cells, mode="reflect")


def normal_angle_deg(g1, g2) -> float:
    """Angle (degrees) between the normals of two planes given by their gradients (dz/dx, dz/dy)."""
    n1 = np.array([-g1[0], -g1[1], 1.0])
    n2 = np.array([-g2[0], -g2[1], 1.0])
    return math.degrees(math.acos(min(1.0, n1 @ n2 / np.linalg.norm(n1) / np.linalg.norm(n2))))


def inclusion_metrics(inc, hp_sigma_cells: float = 2.0) -> dict:
    """The blend targets of issue #7 for an ``blend.Inclusion``.

    Slopes, on the site tile's cells: ``slope_base_deg`` (plane of u(0), upsampled),
    ``slope_smoothed_deg`` (of u(n)), ``slope_error_deg`` (angle between their normals),
    ``slope_blend_deg``/``slope_blend_error_deg`` (plane of w - (v - mean v) v_mask against
    the base's). On the blend grid: ``noise_reduction`` (1 - RMS high-pass of u(n) / of u(0)
    over the site's footprint). On the site tile: ``detail_error`` (max |(w - u_n) - (v - mean v)| where v_mask == 1, metres),
    ``border_step`` (max |w - blend tile| on the site's outer ring: the step the renderer sees
    where the site tile ends) and ``base_relief`` (99th percentile of the base's neighbour
    differences on the blend grid). Targets: slope errors <= 0.1 deg, noise_reduction >= 0.9,
    detail_error ~ 0 (float32), border_step <= base_relief.
    """
    from scipy import ndimage
    from nodes.fusion.blend import _centres, _sample
    foot = np.asarray(inc.mask_coarse.data) > 0
    u0 = inc.u0.data.astype(np.float64)
    un = inc.u_n.data.astype(np.float64)
    vm = inc.site_mask.data.astype(np.float64)
    v = inc.site_v.data.astype(np.float64)
    w = inc.site.data.astype(np.float64)
    ufine = inc.site_un.data.astype(np.float64)
    site = vm > 0
    full = vm >= 1.0 - 1e-6
    vbar = float(np.mean(v[site]))
    base_part = np.where(site, w - (np.where(site, v, vbar) - vbar) * vm, 0.0)
    gw = plane_gradient(base_part, site, inc.site.res)
    X, Y = _centres(inc.site.x0, inc.site.y_top, inc.site.res, *inc.site.shape)
    u0_fine = np.zeros(site.shape)
    u0_fine[site] = _sample(inc.u0, X[site], Y[site], order=3)
    g0f = plane_gradient(u0_fine, site, inc.site.res)
    gn = plane_gradient(np.where(site, ufine, 0.0), site, inc.site.res)

    hp0 = highpass(u0, hp_sigma_cells)[foot]
    hpn = highpass(un, hp_sigma_cells)[foot]
    det = (w - ufine - (v - vbar))[full]
    inside = np.isfinite(w)
    ring = inside & ~ndimage.binary_erosion(inside)
    under = _sample(inc.blend, X[ring], Y[ring], order=1)
    relief = np.concatenate([np.abs(np.diff(u0, axis=1)).ravel(),
                             np.abs(np.diff(u0, axis=0)).ravel()])
    deg = lambda g: math.degrees(math.atan(float(np.hypot(*g))))
    return {"slope_base_deg": deg(g0f), "slope_smoothed_deg": deg(gn),
            "slope_error_deg": normal_angle_deg(g0f, gn), "slope_blend_deg": deg(gw),
            "slope_blend_error_deg": normal_angle_deg(g0f, gw),
            "noise_reduction": 1.0 - _rms(hpn) / _rms(hp0),
            "detail_error": float(np.max(np.abs(det))) if det.size else float("nan"),
            "border_step": float(np.nanmax(np.abs(w[ring] - under))),
            "base_relief": float(np.percentile(relief, 99))}
