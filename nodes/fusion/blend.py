"""Inclusion of the bin DEM into a lunar base DEM (paper section 3.4, eq. 1-5).

The bin DEM ``v`` is scaled by ``scale`` (100: 3 mm cells become 0.3 m, heights x100) and
placed at a landing site (lat, lon, heading) in the base DEM's CRS. The base ``u`` is smoothed
on a blend grid (``blend_res``, default about 10 m) around the site by the paper's anisotropic
diffusion with annealing (eq. 3), iterated explicitly (eq. 4):

    u_i = u_{i-1} + tau [ (grad a . grad u_{i-1}) a^k + a lap(u_{i-1}) ],   i = 1..n

with gradients by the Sobel operator / 8, the 5-point Laplacian, mirrored borders (MATLAB's
'symmetric'), cell units. The listing in the paper multiplies by ``tau`` as well (eq. 4 with
``tau = 1``); ``tau`` is kept. Since ``a lap(u)`` vanishes on a plane and ``grad a`` vanishes
where ``a`` is flat, the large-scale slope is kept; large ``k`` attenuates the transport term
where the conductivity tapers. Then eq. 5:

    w = u_n + (v - mean(v)) v_mask

on the 0.3 m site tile (``u_n`` upsampled by cubic splines) and on the blend grid (the site's
detail block-averaged), with the tapering mask ``v_mask`` (1 inside, cosine to 0 at the site's
edge over ``taper_m``).

Stability of the explicit scheme (von Neumann, centred differences, unit cells) needs
``tau * a <= 1/4`` (diffusion, 5-point stencil in 2-D) and ``tau * |a^k grad a|^2 <= 2 a``
(centred transport damped by diffusion) in every cell; ``check_tau`` refuses a ``tau`` that
breaks either.

``keep_plane`` (default on) is this implementation's addition between eq. 4 and eq. 5: the
plane of ``u(0) - u(n)`` fitted over the site's footprint is added back, weighted by ``a``.
On a base whose relief has the size of the site (a 500 m crater inside a 600 m site) eq. 3-4
alone change the site's fitted slope by a few tenths of a degree; with it the slope of the
base over the site is kept exactly. ``keep_plane=False`` is the paper's eq. 3-5 unchanged.

Heading: the azimuth, clockwise from grid north, of the bin frame's +y axis; 0 puts bin +x
east and +y north. The bin DEM's centre (or of ``usable``) goes to the site's (lat, lon).
The projection's scale factor is not applied (below 1e-4 near the projection centre).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit

from nodes.fusion.blend_params import BLEND_PARAMS
from nodes.lib.geotiff import Raster, write_raster
from nodes.runtime.atomic import write_text
from nodes.runtime.params import defaults

DEFAULTS = defaults(BLEND_PARAMS)  # name -> value; help and units in blend_params.py


class BlendError(ValueError):
    """Bad input to the inclusion; the message names what is wrong."""


# --------------------------------------------------------------------------- eq. 3 and 4


def _sobel(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(d/dcol, d/drow) of ``a`` by Sobel / 8 with mirrored borders, per cell."""
    from scipy import ndimage

    return (
        ndimage.sobel(a, axis=1, mode="nearest") / 8.0,
        ndimage.sobel(a, axis=0, mode="nearest") / 8.0,
    )


def check_tau(a: np.ndarray, k: float, tau: float) -> float:
    """Raise ``BlendError`` if ``tau`` breaks the explicit scheme's stability; returns the
    largest stable ``tau`` for this conductivity map ``a`` (rows, cols) in [0, 1] and ``k``."""
    a = np.asarray(a, np.float64)
    if not np.all(np.isfinite(a)) or a.min() < 0:
        raise BlendError("conductivity map must be finite and non-negative")
    if tau <= 0:
        raise BlendError(f"tau must be > 0, got {tau}")
    ax, ay = _sobel(a)
    b2 = (ax * ax + ay * ay) * a ** (2 * k)
    limit_diff = 0.25 / a.max() if a.max() > 0 else math.inf
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(b2 > 0, 2 * a / b2, np.inf)
    limit_adv = float(ratio.min())
    limit = min(limit_diff, limit_adv)
    if tau > limit:
        which = (
            "diffusion: tau * max(a) <= 1/4"
            if limit_diff <= limit_adv
            else f"transport: tau * |a^k grad a|^2 <= 2 a (raise k={k} or widen the taper)"
        )
        raise BlendError(
            f"tau={tau} is unstable for this conductivity map; the limit is {limit:.4g} ({which})"
        )
    return limit


@njit(cache=True)
def _diffuse(u, a, ak_ax, ak_ay, tau, n):
    rows, cols = u.shape
    cur = u.copy()
    nxt = np.empty_like(u)
    for _ in range(n):
        for i in range(rows):
            im = i - 1 if i > 0 else 0
            ip = i + 1 if i < rows - 1 else rows - 1
            for j in range(cols):
                jm = j - 1 if j > 0 else 0
                jp = j + 1 if j < cols - 1 else cols - 1
                if a[i, j] == 0.0 and ak_ax[i, j] == 0.0 and ak_ay[i, j] == 0.0:
                    nxt[i, j] = cur[i, j]
                    continue
                # Sobel / 8 of u, with the same mirrored borders as for a
                ux = (
                    (cur[im, jp] - cur[im, jm])
                    + 2.0 * (cur[i, jp] - cur[i, jm])
                    + (cur[ip, jp] - cur[ip, jm])
                ) / 8.0
                uy = (
                    (cur[ip, jm] - cur[im, jm])
                    + 2.0 * (cur[ip, j] - cur[im, j])
                    + (cur[ip, jp] - cur[im, jp])
                ) / 8.0
                lap = cur[im, j] + cur[ip, j] + cur[i, jm] + cur[i, jp] - 4.0 * cur[i, j]
                nxt[i, j] = cur[i, j] + tau * (ak_ax[i, j] * ux + ak_ay[i, j] * uy + a[i, j] * lap)
        cur, nxt = nxt, cur
    return cur


def anisotropic_diffusion(
    u: np.ndarray,
    a: np.ndarray,
    k: float = DEFAULTS["k"],
    n: int = DEFAULTS["n"],
    tau: float = DEFAULTS["tau"],
    snapshots: tuple[int, ...] = (),
) -> tuple[np.ndarray, dict]:
    """Eq. 3 iterated by eq. 4: ``u`` (rows, cols) metres, conductivity ``a`` (rows, cols) in
    [0, 1], annealing exponent ``k``, ``n`` iterations of step ``tau`` (cell units).

    Returns ``(u_n, {i: u_i})`` with the iterates listed in ``snapshots`` (for figures).
    """
    u = np.asarray(u, np.float64)
    a = np.asarray(a, np.float64)
    if u.ndim != 2 or u.shape != a.shape:
        raise BlendError(f"u {u.shape} and a {a.shape} must be 2-D of one shape")
    if not np.all(np.isfinite(u)):
        raise BlendError("the base DEM has nodata inside the blend tile; fill it first")
    if n < 0 or int(n) != n:
        raise BlendError(f"n must be a non-negative integer, got {n}")
    check_tau(a, k, tau)
    ax, ay = _sobel(a)
    ak = a**k
    akx, aky = np.ascontiguousarray(ax * ak), np.ascontiguousarray(ay * ak)
    snaps, cur, done = {}, u, 0
    for s in sorted(set(int(i) for i in snapshots if 0 <= i <= n)) + [int(n)]:
        cur = _diffuse(cur, a, akx, aky, float(tau), s - done)
        done = s
        snaps[s] = cur.copy()
    return cur, {i: snaps[i] for i in snapshots if i in snaps}


def diffusion_reference(u, a, k, n, tau):
    """Plain numpy/scipy eq. 3/4 (for the benchmark and as a check of the kernel)."""
    u = np.asarray(u, np.float64).copy()
    a = np.asarray(a, np.float64)
    from scipy import ndimage

    ax, ay = _sobel(a)
    ak = a**k
    lap_k = np.array([[0, 1, 0], [1, -4, 1], [0, 1, 0]], np.float64)
    for _ in range(n):
        ux, uy = _sobel(u)
        u = u + tau * ((ax * ux + ay * uy) * ak + a * ndimage.convolve(u, lap_k, mode="nearest"))
    return u


def blend_eq5(u_n: np.ndarray, v: np.ndarray, v_mask: np.ndarray) -> np.ndarray:
    """Eq. 5: ``w = u_n + (v - mean(v)) v_mask``; ``v`` NaN outside the site, mean over
    ``v_mask > 0``. All (rows, cols) metres."""
    inside = (np.asarray(v_mask) > 0) & np.isfinite(v)
    if not inside.any():
        raise BlendError("the site does not overlap the grid")
    vbar = float(np.mean(v[inside]))
    return u_n + np.where(inside, (np.where(inside, v, vbar) - vbar) * v_mask, 0.0)


def cosine_ramp(d: np.ndarray, start: float, width: float) -> np.ndarray:
    """1 for ``d <= start``, 0 for ``d >= start + width``, a half cosine between."""
    if width <= 0:
        return (d <= start).astype(np.float64)
    t = np.clip((d - start) / width, 0.0, 1.0)
    return 0.5 * (1.0 + np.cos(np.pi * t))


# --------------------------------------------------------------------------- placement


def geographic_crs(crs: str):
    """The lat/lon CRS on the body of a projected lunar ``crs`` (IAU code or WKT)."""
    from rasterio.crs import CRS

    if crs.upper().startswith("IAU_2015:301"):
        return CRS.from_string("IAU_2015:30100")
    c = CRS.from_string(crs)
    p = c.to_dict()
    if "R" in p:
        return CRS.from_proj4(f"+proj=longlat +R={p['R']} +no_defs")
    if "a" in p:
        b = p.get("b", p["a"])
        return CRS.from_proj4(f"+proj=longlat +a={p['a']} +b={b} +no_defs")
    raise BlendError(f"cannot tell the body of CRS {crs[:80]!r}: give an IAU_2015 code")


def site_xy(crs: str, lat: float, lon: float) -> tuple[float, float]:
    """Projected (x, y) metres of (lat, lon) degrees (planetocentric) in ``crs``."""
    from rasterio.crs import CRS
    from rasterio.warp import transform

    if not (-90 <= lat <= 90):
        raise BlendError(f"latitude {lat} out of [-90, 90]")
    try:
        xs, ys = transform(geographic_crs(crs), CRS.from_string(crs), [lon], [lat])
    except Exception as e:  # rasterio raises its own CPLE_* errors
        raise BlendError(
            f"site ({lat}, {lon}) cannot be projected in the base CRS {crs[:60]!r}: {e}"
        ) from None
    if not (math.isfinite(xs[0]) and math.isfinite(ys[0])):
        raise BlendError(f"site ({lat}, {lon}) cannot be projected in {crs[:60]}")
    return float(xs[0]), float(ys[0])


def body_radius(crs: str) -> float:

    p = geographic_crs(crs).to_dict()
    return float(p.get("R", p.get("a", 1737400.0))) if p else 1737400.0


def _sample(r: Raster, X: np.ndarray, Y: np.ndarray, order: int) -> np.ndarray:
    """Values of raster ``r`` at CRS points (X, Y); NaN outside."""
    from scipy import ndimage

    col = (X - r.x0) / r.res - 0.5
    row = (r.y_top - Y) / r.res - 0.5
    data = r.data.astype(np.float64)
    bad = ~np.isfinite(data)
    if bad.any():
        data = np.where(bad, np.nanmean(data), data)
    out = ndimage.map_coordinates(
        data, [row.ravel(), col.ravel()], order=order, mode="nearest", prefilter=order > 1
    ).reshape(X.shape)
    if bad.any():
        nb = ndimage.map_coordinates(
            bad.astype(np.float64), [row.ravel(), col.ravel()], order=1, mode="nearest"
        ).reshape(X.shape)
        out[nb > 0.01] = np.nan
    outside = (row < -0.5) | (row > r.shape[0] - 0.5) | (col < -0.5) | (col > r.shape[1] - 0.5)
    out[outside] = np.nan
    return out


def _weighted_plane(z: np.ndarray, wt: np.ndarray) -> np.ndarray:
    """The least-squares plane of ``z`` (rows, cols) with cell weights ``wt``, on the grid."""
    rr, cc = np.nonzero(wt > 0)
    sw = np.sqrt(wt[rr, cc])
    A = np.column_stack([np.ones(rr.size), cc, rr]) * sw[:, None]
    p, *_ = np.linalg.lstsq(A, z[rr, cc] * sw, rcond=None)
    R, C = np.mgrid[0 : z.shape[0], 0 : z.shape[1]]
    return p[0] + p[1] * C + p[2] * R


def _centres(x0, y_top, res, rows, cols):
    xs = x0 + (np.arange(cols) + 0.5) * res
    ys = y_top - (np.arange(rows) + 0.5) * res
    return np.meshgrid(xs, ys)


@dataclass
class Inclusion:
    """Everything the inclusion produced; rasters in the base CRS."""

    site: Raster  # w on the 0.3 m site tile (NaN outside the site)
    site_v: Raster  # v: scaled bin DEM on the site tile (NaN outside)
    site_mask: Raster  # v_mask on the site tile
    site_un: Raster  # u_n upsampled (cubic) to the site tile
    blend: Raster  # w on the blend grid (the low-res tile under the site)
    u0: Raster  # base on the blend grid
    u_n: Raster  # smoothed base on the blend grid
    a: Raster  # conductivity on the blend grid
    v_coarse: Raster  # (v - mean v) v_mask block-averaged on the blend grid
    mask_coarse: Raster  # v_mask block-averaged on the blend grid
    centre: tuple[float, float, float]  # site centre x, y (CRS) and w there
    snapshots: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)


def bin_to_crs(dx, dy, x: float, y: float, scale: float, heading_deg: float):
    """CRS coordinates of bin offsets (dx, dy) metres from the placed bin point, which sits at
    CRS (x, y): scaled by ``scale`` and turned clockwise by ``heading_deg``."""
    h = math.radians(heading_deg)
    ch, sh = math.cos(h), math.sin(h)
    return x + scale * (dx * ch + dy * sh), y + scale * (-dx * sh + dy * ch)


def include_site(
    dem: Raster,
    base: Raster,
    lat: float,
    lon: float,
    heading_deg: float = 0.0,
    usable: tuple[float, float, float, float] | None = None,
    snapshots: tuple[int, ...] = (),
    **params,
) -> Inclusion:
    """Scale the bin DEM ``dem`` (Raster, bin frame, metres) by ``scale``, place its centre at
    (``lat``, ``lon``) with ``heading_deg`` in ``base``'s CRS, and blend (eq. 3-5).

    ``usable`` (xmin, ymin, xmax, ymax) bin metres limits the site to part of the bin DEM.
    Parameters (``DEFAULTS``): scale, k, n, tau, blend_size_m, blend_res, a_margin_m,
    a_taper_m, taper_m, keep_plane. Raises ``BlendError`` when the site or blend tile leaves the
    base.
    """
    from scipy import ndimage

    p = {**DEFAULTS, **params}
    unknown = set(params) - set(DEFAULTS)
    if unknown:
        raise BlendError(f"unknown blend parameters {sorted(unknown)}; known {sorted(DEFAULTS)}")
    if base.crs == "bin":
        raise BlendError("the base DEM must carry a lunar CRS, got the bin frame")
    if dem.crs != "bin":
        raise BlendError(f"the site DEM must be in the bin frame, got {dem.crs}")
    scale = float(p["scale"])
    if scale <= 0:
        raise BlendError(f"scale must be > 0, got {scale}")
    xs, ys = site_xy(base.crs, lat, lon)
    bxmin, bymin, bxmax, bymax = dem.bounds if usable is None else usable
    cbx, cby = (bxmin + bxmax) / 2, (bymin + bymax) / 2
    h = math.radians(heading_deg)
    ch, sh = math.cos(h), math.sin(h)
    corners = [
        bin_to_crs(x - cbx, y - cby, xs, ys, scale, heading_deg)
        for x in (bxmin, bxmax)
        for y in (bymin, bymax)
    ]
    cx = [c[0] for c in corners]
    cy = [c[1] for c in corners]
    # --- the 0.3 m site tile, north-up, on a lattice of its own resolution
    sres = dem.res * scale
    sx0 = math.floor(min(cx) / sres) * sres
    sy1 = math.ceil(max(cy) / sres) * sres
    scols = int(math.ceil((max(cx) - sx0) / sres))
    srows = int(math.ceil((sy1 - min(cy)) / sres))
    X, Y = _centres(sx0, sy1, sres, srows, scols)
    dX, dY = (X - xs) / scale, (Y - ys) / scale
    bx = cbx + dX * ch - dY * sh
    by = cby + dX * sh + dY * ch
    v = _sample(dem, bx, by, order=1) * scale
    inside = np.isfinite(v) & (bx >= bxmin) & (bx <= bxmax) & (by >= bymin) & (by <= bymax)
    v[~inside] = np.nan
    if not inside.any():
        raise BlendError("the site DEM has no valid cell inside the usable area")
    dist_in = ndimage.distance_transform_edt(np.pad(inside, 1))[1:-1, 1:-1] * sres
    # 0 at the site's outer cell edge, 1 from taper_m inwards
    v_mask = np.where(
        inside, 1.0 - cosine_ramp(dist_in - 0.5 * sres, 0.0, float(p["taper_m"])), 0.0
    )
    # --- the blend grid: a square on the base lattice, cells base.res / m
    m = max(1, int(math.ceil(base.res / float(p["blend_res"]) - 1e-9)))
    bres = base.res / m
    half = float(p["blend_size_m"]) / 2
    gx0 = base.x0 + math.floor((xs - half - base.x0) / base.res) * base.res
    gy1 = base.y_top - math.floor((base.y_top - (ys + half)) / base.res) * base.res
    gn = int(math.ceil(2 * half / bres))
    GX, GY = _centres(gx0, gy1, bres, gn, gn)
    u0 = _sample(base, GX, GY, order=1 if m == 1 else 3)
    if not np.all(np.isfinite(u0)):
        raise BlendError(
            f"the blend tile ({2 * half:.0f} m around the site at x={xs:.0f}, "
            f"y={ys:.0f}) leaves the base DEM or meets nodata; base bounds "
            f"{tuple(round(b) for b in base.bounds)}"
        )
    # site footprint on the blend grid and distance to it (metres)
    foot = np.zeros((gn, gn), np.float64)
    gi = np.clip(((gy1 - Y[inside]) / bres).astype(np.int64), 0, gn - 1)
    gj = np.clip(((X[inside] - gx0) / bres).astype(np.int64), 0, gn - 1)
    foot[gi, gj] = 1
    dist_out = ndimage.distance_transform_edt(foot == 0) * bres
    a = cosine_ramp(dist_out, float(p["a_margin_m"]), float(p["a_taper_m"]))
    edge = np.concatenate([a[0], a[-1], a[:, 0], a[:, -1]])
    if edge.max() > 0:
        # a > 0 on the tile's edge would change the base there: a step to the tiles around
        raise BlendError(
            f"blend_size_m={2 * half:.0f} m is too small for the site "
            f"({scols * sres:.0f} x {srows * sres:.0f} m) plus a_margin_m + "
            f"a_taper_m = {p['a_margin_m'] + p['a_taper_m']:.0f} m on each side"
        )
    u_n, snaps = anisotropic_diffusion(
        u0, a, float(p["k"]), int(p["n"]), float(p["tau"]), snapshots
    )
    if p["keep_plane"]:
        # craters and roughness of the site's size tilt the base's plane over the site; the
        # diffusion removes them with their tilt. Adding back the plane of u(0) - u(n) over
        # the footprint, weighted by a (1 there, 0 where the base is untouched), keeps the
        # base's slope over the site exactly and adds no high frequency.
        # weighted by the share of each cell the site covers, so it is the site's plane
        cover = np.bincount(gi * gn + gj, minlength=gn * gn).reshape(gn, gn) * (sres / bres) ** 2
        u_n = u_n + a * _weighted_plane(u0 - u_n, np.minimum(cover, 1.0))
    # --- eq. 5 on the site tile, u_n by cubic splines
    un_fine = ndimage.map_coordinates(
        u_n,
        [((gy1 - Y) / bres - 0.5).ravel(), ((X - gx0) / bres - 0.5).ravel()],
        order=3,
        mode="nearest",
    ).reshape(X.shape)
    vbar = float(np.mean(v[inside]))
    w_fine = np.where(inside, un_fine + (np.where(inside, v, vbar) - vbar) * v_mask, np.nan)
    # --- eq. 5 on the blend grid, the site's detail block-averaged (area-weighted by fine cells)
    flat = gi * gn + gj
    nb = np.bincount(flat, minlength=gn * gn).astype(np.float64)
    det = np.bincount(flat, weights=((v[inside] - vbar) * v_mask[inside]), minlength=gn * gn)
    msk = np.bincount(flat, weights=v_mask[inside], minlength=gn * gn)
    # mean over the whole coarse cell, the part outside the site counting as 0
    per_cell = np.maximum(nb, (bres / sres) ** 2)
    det_c, msk_c = (det / per_cell).reshape(gn, gn), (msk / per_cell).reshape(gn, gn)
    w_coarse = u_n + det_c
    ci = int(np.clip((sy1 - ys) / sres, 0, srows - 1))
    cj = int(np.clip((xs - sx0) / sres, 0, scols - 1))
    zc = float(w_fine[ci, cj]) if np.isfinite(w_fine[ci, cj]) else float(np.nanmean(w_fine))
    crs = base.crs
    tags = {
        "scale": scale,
        "lat": lat,
        "lon": lon,
        "heading_deg": heading_deg,
        "bin_centre_x": cbx,
        "bin_centre_y": cby,
        **{
            f"blend_{k}": p[k]
            for k in ("k", "n", "tau", "a_margin_m", "a_taper_m", "taper_m", "keep_plane")
        },
    }

    def R(d, x0, y1, r):
        return Raster(np.asarray(d, np.float32), x0, y1, r, crs, dict(tags))

    return Inclusion(
        R(w_fine, sx0, sy1, sres),
        R(v, sx0, sy1, sres),
        R(v_mask, sx0, sy1, sres),
        R(un_fine, sx0, sy1, sres),
        R(w_coarse, gx0, gy1, bres),
        R(u0, gx0, gy1, bres),
        R(u_n, gx0, gy1, bres),
        R(a, gx0, gy1, bres),
        R(det_c, gx0, gy1, bres),
        R(msk_c, gx0, gy1, bres),
        (xs, ys, zc),
        {i: R(s, gx0, gy1, bres) for i, s in snaps.items()},
        p,
    )


# --------------------------------------------------------------------------- tiles


def write_tiles(
    out_dir: str | os.PathLike,
    inc: Inclusion,
    base: Raster,
    tile_m: float = DEFAULTS["tile_m"],
    radius_m: float | None = 8000.0,
    global_dem: Raster | None = None,
) -> Path:
    """Write the tiles and ``index.json`` (format in nodes/README.md) into ``out_dir``.

    Priority 1: the base DEM within ``radius_m`` of the site (None: all of it) as ``tile_m``
    squares of a lattice of the base CRS, on the blend grid's cells (the base's own when
    ``blend_res`` does not refine it), the blended heights inside the blend tile: so the
    tiles under the site are the low-resolution blend, and all priority-1 tiles share one
    grid (the lander camera mosaics equal priorities). Priority 2: the 0.3 m site tile.
    Priority 0: ``global_dem`` (a coarse layer under everything) as one tile, if given.
    Returns the index path (written last, atomically).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    xs, ys, zs = inc.centre
    bl = inc.blend
    res = bl.res
    m = int(round(base.res / res))
    # the lattice of the blend grid, over the base
    cols_all = int(round(base.shape[1] * base.res / res))
    rows_all = int(round(base.shape[0] * base.res / res))
    xmin, ymin, xmax, ymax = base.bounds
    if radius_m is not None:
        xmin, xmax = max(xmin, xs - radius_m), min(xmax, xs + radius_m)
        ymin, ymax = max(ymin, ys - radius_m), min(ymax, ys + radius_m)
    entries = []
    if global_dem is not None:
        write_raster(out / "global.tif", global_dem, cog=True)
        entries.append(_entry("global", global_dem, 0))
    # the blend grid's cell offset on the lattice
    bc0 = int(round((bl.x0 - base.x0) / res))
    br0 = int(round((base.y_top - bl.y_top) / res))
    for tx in np.arange(math.floor(xmin / tile_m) * tile_m, xmax, tile_m):
        for ty in np.arange(math.floor(ymin / tile_m) * tile_m, ymax, tile_m):
            # the lattice cells whose centres fall in the square: tiles do not overlap
            c0 = max(0, int(math.ceil((tx - base.x0) / res - 0.5)))
            c1 = min(cols_all, int(math.ceil((tx + tile_m - base.x0) / res - 0.5)))
            r0 = max(0, int(math.ceil((base.y_top - (ty + tile_m)) / res - 0.5)))
            r1 = min(rows_all, int(math.ceil((base.y_top - ty) / res - 0.5)))
            if c1 - c0 < 2 or r1 - r0 < 2:
                continue
            x0, y1 = base.x0 + c0 * res, base.y_top - r0 * res
            if m == 1:
                data = base.data[r0:r1, c0:c1].astype(np.float32).copy()
            else:
                X, Y = _centres(x0, y1, res, r1 - r0, c1 - c0)
                data = _sample(base, X, Y, order=3).astype(np.float32)
            # the blend grid's cells in this tile, copied exactly (same lattice)
            a0, a1 = max(c0, bc0), min(c1, bc0 + bl.shape[1])
            b0, b1 = max(r0, br0), min(r1, br0 + bl.shape[0])
            if a1 > a0 and b1 > b0:
                data[b0 - r0 : b1 - r0, a0 - c0 : a1 - c0] = bl.data[
                    b0 - br0 : b1 - br0, a0 - bc0 : a1 - bc0
                ]
            ix, iy = int(round(tx / tile_m)), int(round(ty / tile_m))
            name = f"base_{ix}_{iy}"
            r = Raster(
                data, x0, y1, res, base.crs, {"layer": "base", "blended": int(a1 > a0 and b1 > b0)}
            )
            write_raster(out / f"{name}.tif", r, cog=True)
            entries.append(_entry(name, r, 1))
    write_raster(out / "site.tif", inc.site, cog=True)
    entries.append(_entry("site", inc.site, 2))
    heading = float(inc.site.tags.get("heading_deg", 0.0))
    index = {
        "crs": base.crs,
        "radius_m": body_radius(base.crs),
        "site": {
            "lat": float(inc.site.tags["lat"]),
            "lon": float(inc.site.tags["lon"]),
            "heading_deg": heading,
            "x": xs,
            "y": ys,
            "z": zs,
            # the bin point placed at (x, y) and the upscaling: bin -> CRS mapping
            "scale": float(inc.site.tags["scale"]),
            "bin_centre": [
                float(inc.site.tags["bin_centre_x"]),
                float(inc.site.tags["bin_centre_y"]),
            ],
        },
        "tiles": entries,
    }
    return write_text(out / "index.json", json.dumps(index, indent=1))


def _entry(name: str, r: Raster, priority: int) -> dict:
    return {
        "name": name,
        "path": f"{name}.tif",
        "bounds": [float(b) for b in r.bounds],
        "resolution": float(r.res),
        "priority": priority,
        "shape": list(r.shape),
    }
