"""Quality figures of a fused DEM against a truth raster, and of a blended landing site.

``dem_metrics`` is what the end-of-run report calls for ``dem/pel_dem.tif`` and
``dem/pel_dem_preview.tif`` against ``truth/height.tif`` (same grid). ``blend_metrics``
checks the inclusion of the site into the base DEM (issue #7's blend targets).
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


def blend_metrics(base: np.ndarray, smoothed: np.ndarray, blended: np.ndarray,
                  site: np.ndarray, vmask: np.ndarray, res: float,
                  hp_sigma_cells: float = 2.0) -> dict:
    """Figures of an inclusion on one grid (rows, cols), metres.

    base: u(0), the base DEM; smoothed: u(n); blended: w (eq. 5); site: v (the site DEM on
    the same grid, NaN outside); vmask: the tapering mask in [0, 1] (site = vmask > 0, full
    weight = vmask == 1). Returns ``slope_base_deg``, ``slope_blend_deg`` (plane of
    w - (v - mean v) vmask over the site: the base part of the blend, which is u(n)) and
    ``slope_error_deg`` (angle between the two planes' normals), ``slope_site_deg`` (v's own);
    ``noise_reduction`` (1 - RMS high-pass of u(n) / of u(0) inside the site, high-pass = minus
    a Gaussian of ``hp_sigma_cells``); ``detail_error`` (max |(w - u_n) - (v - mean v)| inside
    the full-weight mask); ``border_step`` (largest neighbour difference of w on the site's
    border ring) and ``base_relief`` (99th percentile of the base's neighbour differences).
    """
    vmask = np.asarray(vmask, np.float64)
    site_mask = vmask > 0
    full_mask = vmask >= 1.0 - 1e-9
    vz = np.where(site_mask, site, 0.0)
    vbar = float(np.mean(site[site_mask]))
    g0 = plane_gradient(base, site_mask, res)
    gw = plane_gradient(blended - (vz - vbar) * vmask, site_mask, res)
    gu = plane_gradient(smoothed, site_mask, res)
    gv = plane_gradient(vz, site_mask, res)

    def angle(a, b):
        na, nb = np.array([-a[0], -a[1], 1.0]), np.array([-b[0], -b[1], 1.0])
        c = na @ nb / np.linalg.norm(na) / np.linalg.norm(nb)
        return math.degrees(math.acos(min(1.0, c)))

    hp0 = highpass(base, hp_sigma_cells)[site_mask]
    hpn = highpass(smoothed, hp_sigma_cells)[site_mask]
    det = ((blended - smoothed) - (vz - vbar))[full_mask]
    from scipy import ndimage
    ring = site_mask ^ ndimage.binary_erosion(site_mask)
    dx = np.abs(np.diff(blended, axis=1))
    dy = np.abs(np.diff(blended, axis=0))
    across = np.zeros(blended.shape)
    # the step across the border: neighbour differences that touch a border cell
    across[:, 1:] = np.maximum(across[:, 1:], dx)
    across[:, :-1] = np.maximum(across[:, :-1], dx)
    across[1:, :] = np.maximum(across[1:, :], dy)
    across[:-1, :] = np.maximum(across[:-1, :], dy)
    relief = np.concatenate([np.abs(np.diff(base, axis=1)).ravel(),
                             np.abs(np.diff(base, axis=0)).ravel()])
    return {"slope_base_deg": math.degrees(math.atan(np.hypot(*g0))),
            "slope_site_deg": math.degrees(math.atan(np.hypot(*gv))),
            "slope_blend_deg": math.degrees(math.atan(np.hypot(*gw))),
            "slope_smoothed_deg": math.degrees(math.atan(np.hypot(*gu))),
            "slope_error_deg": angle(g0, gw),
            "noise_reduction": 1.0 - _rms(hpn) / _rms(hp0),
            "detail_error": float(np.max(np.abs(det))) if det.size else float("nan"),
            "border_step": float(across[ring].max()),
            "base_relief": float(np.percentile(relief, 99))}


def inclusion_metrics(inc, hp_sigma_cells: float = 2.0) -> dict:
    """The blend targets of issue #7 for an ``blend.Inclusion``.

    On the blend grid: ``slope_base_deg`` (plane of u(0) over the site's footprint),
    ``slope_smoothed_deg`` (of u(n)), ``slope_error_deg`` (angle between their normals),
    ``noise_reduction`` (1 - RMS high-pass of u(n) / of u(0) over the footprint). On the site
    tile: ``slope_blend_deg``/``slope_blend_error_deg`` (plane of w - (v - mean v) v_mask against
    the base's), ``detail_error`` (max |(w - u_n) - (v - mean v)| where v_mask == 1, metres),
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
    g0 = plane_gradient(u0, foot, inc.u0.res)
    gn = plane_gradient(un, foot, inc.u0.res)
    vm = inc.site_mask.data.astype(np.float64)
    v = inc.site_v.data.astype(np.float64)
    w = inc.site.data.astype(np.float64)
    ufine = inc.site_un.data.astype(np.float64)
    site = vm > 0
    full = vm >= 1.0 - 1e-6
    vbar = float(np.mean(v[site]))
    base_part = np.where(site, w - (np.where(site, v, vbar) - vbar) * vm, 0.0)
    gw = plane_gradient(base_part, site, inc.site.res)

    def angle(a, b):
        na, nb = np.array([-a[0], -a[1], 1.0]), np.array([-b[0], -b[1], 1.0])
        return math.degrees(math.acos(min(1.0, na @ nb / np.linalg.norm(na) / np.linalg.norm(nb))))

    hp0 = highpass(u0, hp_sigma_cells)[foot]
    hpn = highpass(un, hp_sigma_cells)[foot]
    det = (w - ufine - (v - vbar))[full]
    inside = np.isfinite(w)
    ring = inside & ~ndimage.binary_erosion(inside)
    X, Y = _centres(inc.site.x0, inc.site.y_top, inc.site.res, *inc.site.shape)
    under = _sample(inc.blend, X[ring], Y[ring], order=1)
    relief = np.concatenate([np.abs(np.diff(u0, axis=1)).ravel(),
                             np.abs(np.diff(u0, axis=0)).ravel()])
    deg = lambda g: math.degrees(math.atan(float(np.hypot(*g))))
    return {"slope_base_deg": deg(g0), "slope_smoothed_deg": deg(gn),
            "slope_error_deg": angle(g0, gn), "slope_blend_deg": deg(gw),
            "slope_blend_error_deg": angle(g0, gw),
            "noise_reduction": 1.0 - _rms(hpn) / _rms(hp0),
            "detail_error": float(np.max(np.abs(det))) if det.size else float("nan"),
            "border_step": float(np.nanmax(np.abs(w[ring] - under))),
            "base_relief": float(np.percentile(relief, 99))}
