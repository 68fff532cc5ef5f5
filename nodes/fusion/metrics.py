"""Quality figures of a fused DEM against a truth raster, and of a blended landing site.

``dem_metrics`` is what the end-of-run report calls for ``dem/pel_dem.tif`` and
``dem/pel_dem_preview.tif`` against ``truth/height.tif`` (same grid). ``inclusion_metrics``
checks the inclusion of the site into the base DEM (issue #7's blend targets); the fusion
node writes its result to ``tiles/blend_metrics.json``.
"""

from __future__ import annotations

import math

import numpy as np

from nodes.lib.geotiff import Raster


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
    R, Cc = np.mgrid[0 : z.shape[0], 0 : z.shape[1]]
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


def dem_metrics(
    dem,
    truth,
    usable=None,
    filled=None,
    edges=None,
    res: float | None = None,
    seam_width: int = 2,
    interior_distance: int = 8,
) -> dict:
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
    out = {
        "n_cells": int(area.sum()),
        "coverage": float(have.sum() / area.sum()),
        "filled_fraction": float((area & fil).sum() / area.sum()),
        "rmse": _rms(e[have]),
        "mean": float(e[have].mean()) if have.any() else float("nan"),
        "median_abs": float(np.median(np.abs(e[have]))) if have.any() else float("nan"),
    }
    if meas.sum() >= 3:
        plane = fit_plane(np.where(meas, e, 0.0), meas, res)
        ep = e - plane
        a = np.abs(ep[have])
        g = plane_gradient(np.where(meas, e, 0.0), meas, res)
        out.update(
            rmse_plane=_rms(ep[have]),
            median_abs_plane=float(np.median(a)),
            p95_abs_plane=float(np.percentile(a, 95)),
            max_abs_plane=float(a.max()),
            offset=float(plane[d.shape[0] // 2, d.shape[1] // 2]),
            tilt_deg=float(math.degrees(math.atan(np.hypot(*g)))),
        )
        if edges is not None:
            border = np.asarray(edges) > 0
            dist = ndimage.distance_transform_edt(~border)
            seam = meas & (dist <= seam_width)
            inner = meas & (dist > interior_distance)
            out["seam_rmse"] = _rms(ep[seam])
            out["interior_rmse"] = _rms(ep[inner])
            out["seam_ratio"] = (
                out["seam_rmse"] / out["interior_rmse"]
                if inner.any() and seam.any()
                else float("nan")
            )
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
    over the site's footprint). On the site tile: ``detail_error`` (max |(w - u_n) -
    (v - mean v)| where v_mask == 1, metres),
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
    relief = np.concatenate(
        [np.abs(np.diff(u0, axis=1)).ravel(), np.abs(np.diff(u0, axis=0)).ravel()]
    )

    def deg(g):
        return math.degrees(math.atan(float(np.hypot(*g))))

    return {
        "slope_base_deg": deg(g0f),
        "slope_smoothed_deg": deg(gn),
        "slope_error_deg": normal_angle_deg(g0f, gn),
        "slope_blend_deg": deg(gw),
        "slope_blend_error_deg": normal_angle_deg(g0f, gw),
        "noise_reduction": 1.0 - _rms(hpn) / _rms(hp0),
        "detail_error": float(np.max(np.abs(det))) if det.size else float("nan"),
        "border_step": float(np.nanmax(np.abs(w[ring] - under))),
        "base_relief": float(np.percentile(relief, 99)),
    }


# ---------------------------------------------------------------------------- resolution


def square_window(valid: np.ndarray) -> tuple[slice, slice]:
    """The largest square centred in the bounding box of ``valid`` (rows, cols bool)."""
    rr, cc = np.nonzero(valid)
    if rr.size == 0:
        raise ValueError("no valid cell for a resolution window")
    r0, r1, c0, c1 = rr.min(), rr.max() + 1, cc.min(), cc.max() + 1
    n = min(r1 - r0, c1 - c0)
    i0, j0 = r0 + (r1 - r0 - n) // 2, c0 + (c1 - c0 - n) // 2
    return slice(i0, i0 + n), slice(j0, j0 + n)


def transfer_curve(dem, truth, res: float, bins_per_octave: int = 6) -> dict:
    """How much of the truth's relief the DEM reproduces in place, wavelength by wavelength.

    dem, truth: (rows, cols) metres on one grid of ``res`` metres. On the largest square
    window in the truth's finite area, the best plane is removed from each, both are tapered
    by a 2-D Hann window, and their spectra are summed over rings of wavelength
    (``bins_per_octave`` per halving, from the window's quarter to the grid's Nyquist 2 res).
    Per ring: ``transfer`` = |sum D T*| / sum |T|^2 (1 = all of the truth's relief there, in
    place; a DEM equal to the truth blurred by a Gaussian of s metres gives
    exp(-2 pi^2 s^2 / wavelength^2)); ``coherence`` = |sum D T*|^2 / (sum |D|^2 sum |T|^2);
    the rms in the ring of truth, DEM and DEM - truth (m). DEM cells that are not finite
    count as the DEM's plane (their share is ``dem_missing``).
    Returns lists ordered from long to short wavelengths (``wavelength_mm``, ring centres)
    plus ``window_cells``.
    """
    d, t = np.asarray(dem, np.float64), np.asarray(truth, np.float64)
    if d.shape != t.shape:
        raise ValueError(f"DEM {d.shape} and truth {t.shape} are not on the same grid")
    win = square_window(np.isfinite(t))
    dw, tw = d[win], t[win]
    n = tw.shape[0]
    if n < 32 or not np.isfinite(tw).all():
        raise ValueError(f"the resolution window needs a finite square of >= 32 cells, got {n}")
    have = np.isfinite(dw)
    if have.sum() < 3:
        raise ValueError("the DEM has no finite cell in the resolution window")
    tw = tw - fit_plane(tw, np.ones_like(have), res)
    dw = np.where(have, dw - fit_plane(np.where(have, dw, 0.0), have, res), 0.0)
    taper = np.outer(np.hanning(n), np.hanning(n))
    T, D = np.fft.rfft2(tw * taper), np.fft.rfft2(dw * taper)
    f = np.hypot(*np.meshgrid(np.fft.fftfreq(n, res), np.fft.rfftfreq(n, res), indexing="ij"))
    # rfft2 holds the half plane: columns other than 0 (and n/2) stand for two coefficients
    wgt = np.full(T.shape, 2.0)
    wgt[:, 0] = 1.0
    if n % 2 == 0:
        wgt[:, -1] = 1.0
    lam_max, lam_min = n * res / 4.0, 2.0 * res
    n_bins = int(math.floor(bins_per_octave * math.log2(lam_max / lam_min)))
    edges = lam_max * 2.0 ** (-np.arange(n_bins + 1) / bins_per_octave)
    lam = 1.0 / np.maximum(f, 1e-300)
    ring = np.floor(bins_per_octave * np.log2(lam_max / lam)).astype(np.int64)
    ring[(ring < 0) | (ring >= n_bins) | (f == 0)] = n_bins  # outside every ring
    norm = n**4 * float(np.mean(taper**2))  # Parseval with the taper
    sel, w = ring.ravel(), wgt.ravel()
    Tr, Dr = T.ravel(), D.ravel()

    def total(v):
        return np.bincount(sel, v, minlength=n_bins + 1)[:n_bins]

    # over the whole plane of a real field a ring's sum of D T* is real (pairs conjugate)
    cross = total(w * (Dr * np.conj(Tr)).real)
    pt, pd = total(w * np.abs(Tr) ** 2), total(w * np.abs(Dr) ** 2)
    pe = total(w * np.abs(Dr - Tr) ** 2)
    ok = pt > 0
    H = np.where(ok, np.abs(cross) / np.where(ok, pt, 1.0), np.nan)
    coh = np.where(
        ok & (pd > 0), np.abs(cross) ** 2 / np.where(ok & (pd > 0), pt * pd, 1.0), np.nan
    )
    centre = np.sqrt(edges[:-1] * edges[1:])
    return {
        "wavelength_mm": (centre * 1e3).tolist(),
        "transfer": H.tolist(),
        "coherence": coh.tolist(),
        "truth_rms": np.sqrt(pt / norm).tolist(),
        "dem_rms": np.sqrt(pd / norm).tolist(),
        "error_rms": np.sqrt(pe / norm).tolist(),
        "window_cells": int(n),
        "dem_missing": float(1.0 - have.mean()),
    }


def half_transfer_mm(curve: dict, level: float = 0.5) -> float:
    """The shortest wavelength (mm) down to which ``curve["transfer"]`` stays >= ``level``,
    walking from long to short wavelengths and interpolating in log wavelength at the first
    ring below it; the shortest ring's wavelength when none is below."""
    lam = np.asarray(curve["wavelength_mm"], np.float64)
    H = np.asarray(curve["transfer"], np.float64)
    below = np.nonzero(~(H >= level))[0]  # NaN counts as lost
    if below.size == 0:
        return float(lam[-1])
    i = int(below[0])
    if i == 0 or not np.isfinite(H[i]):
        return float(lam[i])
    s = (H[i - 1] - level) / (H[i - 1] - H[i])
    return float(np.exp(np.log(lam[i - 1]) + s * (np.log(lam[i]) - np.log(lam[i - 1]))))


def transfer_at(curve: dict, wavelengths_mm) -> list[float]:
    """``transfer`` interpolated (in log wavelength) at ``wavelengths_mm``; NaN outside."""
    lam = np.log(np.asarray(curve["wavelength_mm"], np.float64))[::-1]
    H = np.asarray(curve["transfer"], np.float64)[::-1]
    q = np.log(np.asarray(wavelengths_mm, np.float64))
    return np.interp(q, lam, H, left=np.nan, right=np.nan).tolist()


def _feature_cells(f: dict, xc: np.ndarray, yc: np.ndarray, res: float):
    """Index window and normalised radius (1 = footprint edge) of a feature on a grid with
    cell centres ``xc`` (cols) and ``yc`` (rows, both increasing), or None when its
    surroundings (2.5x the footprint) leave the grid."""
    cx, cy = f["centre"]
    if f["kind"] == "crater":
        a = b = f["diameter"] / 2.0
        ang = 0.0
    else:
        a, b = f["semi_axes"]
        ang = math.radians(f["angle_deg"])
    reach = 2.5 * max(a, b) + res
    if not (
        xc[0] <= cx - reach
        and cx + reach <= xc[-1]
        and yc[0] <= cy - reach
        and cy + reach <= yc[-1]
    ):
        return None
    j = np.nonzero(np.abs(xc - cx) <= reach)[0]
    i = np.nonzero(np.abs(yc - cy) <= reach)[0]
    sl = (slice(i[0], i[-1] + 1), slice(j[0], j[-1] + 1))
    dx, dy = xc[sl[1]][None, :] - cx, yc[sl[0]][:, None] - cy
    c, s = math.cos(ang), math.sin(ang)
    rho = np.hypot((c * dx + s * dy) / a, (-s * dx + c * dy) / b)
    return sl, rho


def feature_relief(z: np.ndarray, f: dict, xc: np.ndarray, yc: np.ndarray, res: float) -> float:
    """What a height grid ``z`` (metres; cell centres ``xc``, ``yc``) shows of feature ``f``
    (an entry of ``truth/features.json``), metres: the surroundings are the plane fitted to
    the ring 1.5-2.5 footprints out (past a crater's rim and most of its ejecta; a plane, so
    that features on slopes and bowl walls are measured from their own ground); a stone's
    relief is its highest cell on its footprint above that plane, a crater's the plane above
    its lowest cell within 0.35 radii (at least the cell nearest its centre). NaN when the
    grid does not hold the feature or a cell there is not finite."""
    w = _feature_cells(f, xc, yc, res)
    if w is None:
        return float("nan")
    sl, rho = w
    zz = z[sl]
    ring = (rho >= 1.5) & (rho <= 2.5)
    inner = rho <= (1.0 if f["kind"] == "stone" else 0.35)
    inner[np.unravel_index(np.argmin(rho), rho.shape)] = True
    if not (np.isfinite(zz[ring]).all() and np.isfinite(zz[inner]).all()):
        return float("nan")
    ground = fit_plane(np.where(ring, zz, 0.0), ring)
    rel = np.where(inner, zz - ground, np.nan)
    return float(np.nanmax(rel)) if f["kind"] == "stone" else -float(np.nanmin(rel))


def feature_figures(
    dem,
    truth,
    grid_x0: float,
    grid_y_top: float,
    res: float,
    features: list[dict],
    min_size: float = 0.02,
) -> dict:
    """Per-feature recovery of the stones and craters of ``features`` (``truth/features.json``)
    of at least ``min_size`` metres, in a DEM against the truth raster (both (rows, cols)
    metres on the grid whose top-left corner is (``grid_x0``, ``grid_y_top``), rows
    southwards).

    A feature's relief (``feature_relief``) is measured the same way in the DEM and in the
    truth raster, and its ratio is the DEM's over the truth raster's: 1 is all the grid can
    hold. Features whose relief in the truth raster is less than half of what the generator
    placed (a stone's ``height``, a crater's ``depth``: covered by later ones, or too small
    for the grid) are left out and counted in ``n_altered``. Returns
    ``stone_height_ratio_median``, ``_p10``, ``stone_recall`` (share of stones whose DEM
    relief reaches half their height in the truth raster), ``crater_depth_ratio_median``,
    ``_p10``, counts, and ``features``: one dict per scored feature (index into the list,
    kind, group, size, generator, truth-raster and DEM relief, ratio).
    """
    d, t = np.asarray(dem, np.float64), np.asarray(truth, np.float64)
    rows, cols = t.shape
    xc = grid_x0 + (np.arange(cols) + 0.5) * res
    yc = grid_y_top - (np.arange(rows) + 0.5) * res
    # the row axis runs southwards; flip it so that yc grows with the index like xc
    d, t, yc = d[::-1], t[::-1], yc[::-1]
    scored, altered = [], 0
    for k, f in enumerate(features):
        size = f["diameter"] if f["kind"] == "crater" else f["size"]
        if size < min_size:
            continue
        true = f["depth"] if f["kind"] == "crater" else f["height"]
        rt = feature_relief(t, f, xc, yc, res)
        if not math.isfinite(rt):
            continue
        if rt < 0.5 * true:
            altered += 1
            continue
        rd = feature_relief(d, f, xc, yc, res)
        if not math.isfinite(rd):
            continue
        scored.append(
            {
                "index": k,
                "kind": f["kind"],
                "group": f.get("group", ""),
                "size": size,
                "true": true,
                "truth_raster": rt,
                "dem": rd,
                "ratio": rd / rt,
            }
        )
    out: dict = {"n_altered": altered, "min_size_m": min_size}
    for kind, name in (("stone", "stone_height_ratio"), ("crater", "crater_depth_ratio")):
        r = np.array([s["ratio"] for s in scored if s["kind"] == kind])
        out[f"n_{kind}s"] = int(r.size)
        out[f"{name}_median"] = float(np.median(r)) if r.size else float("nan")
        out[f"{name}_p10"] = float(np.percentile(r, 10)) if r.size else float("nan")
        if kind == "stone":
            out["stone_recall"] = float(np.mean(r >= 0.5)) if r.size else float("nan")
    out["features"] = scored
    return out


#: the wavelengths (mm) of issue #14's table, where ``resolution_figures`` reads the curve
KEEPS_AT_MM = (156.0, 42.5, 24.6, 17.3, 10.0)


def band_rms(curve: dict, lo_mm: float, hi_mm: float) -> dict:
    """rms (m) of truth, DEM and DEM - truth over the rings with centres in [lo, hi] mm."""
    lam = np.asarray(curve["wavelength_mm"])
    sel = (lam >= lo_mm) & (lam <= hi_mm)
    return {
        k: float(np.sqrt(np.sum(np.asarray(curve[k])[sel] ** 2)))
        for k in ("truth_rms", "dem_rms", "error_rms")
    }


def resolution_figures(dem, truth, features: list[dict] | None = None) -> dict:
    """The resolution of a DEM (``Raster``) against the truth raster on its grid: the
    transfer curve (``transfer_curve``), ``half_transfer_mm``, ``keeps`` (transfer at
    ``KEEPS_AT_MM``), ``band_20_40mm`` (rms, m) and, with the features of
    ``truth/features.json``, the per-feature figures of ``feature_figures``."""
    curve = transfer_curve(dem.data, truth.data, dem.res)
    out = {
        "half_transfer_mm": half_transfer_mm(curve),
        "keeps": dict(
            zip((f"{w:g}" for w in KEEPS_AT_MM), transfer_at(curve, KEEPS_AT_MM), strict=True)
        ),
        "band_20_40mm": band_rms(curve, 20.0, 40.0),
        "curve": curve,
    }
    if features is not None:
        out.update(feature_figures(dem.data, truth.data, dem.x0, dem.y_top, dem.res, features))
    return out
