"""Base lunar DEMs: a synthetic Kaguya-like 10 m DEM, a coarse global-like layer, the real
LOLA Kepler file, and the projection maths of a polar site.

Coordinates. Heights are metres above the 1737.4 km reference sphere. Rasters are in a
projected IAU_2015 CRS; for a polar site that is ``IAU_2015:30135``, the south polar
stereographic projection of the Moon (2015) sphere (R = 1737400 m, true scale at the pole,
central meridian 0). For latitude phi and longitude lambda (planetocentric, radians):

    rho = 2 R tan(pi/4 + phi/2)          (distance from the south pole in the plane)
    x = rho sin(lambda),  y = rho cos(lambda)

and back: lambda = atan2(x, y), phi = 2 atan(rho / 2R) - pi/2. The scale factor at
latitude phi is k = 2 / (1 - sin(phi)) (1 at the pole, 1.000024 at the paper's site
-89.4427 N, -137.3979 E), so metres on the grid are metres on the ground to 3e-5 there.
``latlon_to_xy`` / ``xy_to_latlon`` do this through PROJ (``rasterio.warp.transform``), for
any IAU_2015 CRS; ``polar_stereographic_xy`` is the closed form above, for checking.

Layers (priorities of the tile index in nodes/README.md): ``make_global_dem`` is the coarse
layer (100 m over 200 km: large craters and long-wavelength relief); ``make_base_dem`` the
10 m Kaguya-like layer over >= 20 km, built from the global layer beneath it plus the
detail a 10 m stereo product shows (power-law craters with rims, fractal roughness,
regional slope) and that product's defects (correlated noise, a seam, spikes, pits and
smoothly filled voids), so the two layers agree where they overlap.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy import ndimage

from nodes.lib import datasets
from nodes.lib.geotiff import Raster, read_raster, write_raster

MOON_RADIUS = 1737400.0
POLAR_CRS = "IAU_2015:30135"
GEOGRAPHIC_CRS = "IAU_2015:30100"
SITE_LAT, SITE_LON = -89.4427, -137.3979
KEPLER = str(datasets.KEPLER)


def latlon_to_xy(lat, lon, crs: str = POLAR_CRS) -> tuple[np.ndarray, np.ndarray]:
    """Projected x, y (metres) in ``crs`` of planetocentric lat, lon (degrees), via PROJ."""
    from rasterio.warp import transform

    lat, lon = np.broadcast_arrays(np.asarray(lat, np.float64), np.asarray(lon, np.float64))
    x, y = transform(GEOGRAPHIC_CRS, crs, lon.ravel().tolist(), lat.ravel().tolist())
    return np.asarray(x).reshape(lat.shape), np.asarray(y).reshape(lat.shape)


def xy_to_latlon(x, y, crs: str = POLAR_CRS) -> tuple[np.ndarray, np.ndarray]:
    """Planetocentric lat, lon (degrees) of projected x, y (metres) in ``crs``, via PROJ."""
    from rasterio.warp import transform

    x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
    lon, lat = transform(crs, GEOGRAPHIC_CRS, x.ravel().tolist(), y.ravel().tolist())
    return np.asarray(lat).reshape(x.shape), np.asarray(lon).reshape(x.shape)


def polar_stereographic_xy(lat, lon, radius: float = MOON_RADIUS, south: bool = True):
    """Closed-form polar stereographic x, y (metres) on a sphere (see the module docstring)."""
    phi, lam = np.radians(lat), np.radians(lon)
    if south:
        rho = 2.0 * radius * np.tan(np.pi / 4 + phi / 2)
        return rho * np.sin(lam), rho * np.cos(lam)
    rho = 2.0 * radius * np.tan(np.pi / 4 - phi / 2)
    return rho * np.sin(lam), -rho * np.cos(lam)


# ------------------------------------------------------------------------ synthesis


def fractal_surface(
    rng: np.random.Generator,
    shape: tuple[int, int],
    res: float,
    hurst: float = 0.8,
    rms: float = 1.0,
    min_wavelength: float = 0.0,
    max_wavelength: float = np.inf,
) -> np.ndarray:
    """Gaussian fractal (fBm) heights by spectral synthesis: power ~ k^-(2H + 2), with
    wavelengths outside [min_wavelength, max_wavelength] metres removed; scaled to ``rms``."""
    r, c = shape
    ky = np.fft.fftfreq(r, res)[:, None]
    kx = np.fft.rfftfreq(c, res)[None, :]
    k = np.hypot(kx, ky)
    k[0, 0] = np.inf
    amp = k ** (-(hurst + 1.0))
    amp[(k > 1.0 / max(min_wavelength, 1e-12)) | (k < 1.0 / max_wavelength)] = 0.0
    amp[0, 0] = 0.0
    spec = amp * (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape))
    z = np.fft.irfft2(spec, s=shape)
    sd = z.std()
    return (z / (sd if sd > 0 else 1.0) * rms).astype(np.float32)


def add_craters(
    z: np.ndarray,
    res: float,
    rng: np.random.Generator,
    n: int,
    d_min: float,
    d_max: float,
    fresh_fraction: float = 0.3,
    slope: float = 2.0,
) -> None:
    """Add ``n`` craters (diameters from N(>D) ~ D^-slope in [d_min, d_max] metres) to the
    grid ``z`` in place: fresh ones 0.2 D deep with a 0.04 D rim, degraded ones shallower,
    wider-rimmed and smoothed (older craters are softened by later impacts)."""
    from sim.terrain import crater_profile, power_law_diameters

    rows, cols = z.shape
    for d in power_law_diameters(rng, n, d_min, d_max, slope):
        R = d / 2.0
        cy, cx = rng.uniform(-3 * R, rows * res + 3 * R), rng.uniform(-3 * R, cols * res + 3 * R)
        fresh = rng.random() < fresh_fraction
        depth = 0.2 * d if fresh else d * rng.uniform(0.04, 0.14)
        rim = 0.04 * d if fresh else d * rng.uniform(0.005, 0.025)
        j0, j1 = max(0, int((cx - 3 * R) / res)), min(cols, int((cx + 3 * R) / res) + 2)
        i0, i1 = max(0, int((cy - 3 * R) / res)), min(rows, int((cy + 3 * R) / res) + 2)
        if j0 >= j1 or i0 >= i1:
            continue
        xs = (np.arange(j0, j1) + 0.5) * res
        ys = (np.arange(i0, i1) + 0.5) * res
        rr = np.hypot(xs[None, :] - cx, ys[:, None] - cy) / R
        prof = crater_profile(rr, depth, rim)
        if not fresh and R > 2 * res:
            prof = ndimage.gaussian_filter(prof, 0.15 * R / res)
        z[i0:i1, j0:j1] += prof.astype(np.float32)


def _grid_for(lat: float, lon: float, size_m: float, res: float, crs: str):
    """Origin (x0, y_top) and shape of a res-aligned square grid centred on lat, lon."""
    x, y = latlon_to_xy(lat, lon, crs)
    n = int(math.ceil(size_m / res))
    x0 = math.floor((float(x) - n * res / 2) / res) * res
    y_top = math.floor((float(y) + n * res / 2) / res) * res
    return x0, y_top, (n, n)


def make_global_dem(
    lat: float = SITE_LAT,
    lon: float = SITE_LON,
    size_m: float = 204800.0,
    res: float = 100.0,
    seed: int = 0,
    crs: str = POLAR_CRS,
    slope_deg: float = 2.5,
    slope_sigma_m: float = 30000.0,
    ridge: bool = True,
) -> Raster:
    """Coarse global-like layer centred on (lat, lon): long-wavelength fractal relief of a
    few kilometres, large power-law craters (1-40 km), and a regional slope of
    ``slope_deg`` around the site (a tilted plane under a Gaussian window of
    ``slope_sigma_m``, so it is the site's region that tilts, not the whole layer). With
    ``ridge`` the site sits on a ridge crest (``site_ridge``). float32 metres, north-up Raster."""
    x0, y_top, shape = _grid_for(lat, lon, size_m, res, crs)
    rng = np.random.default_rng([seed, 5150])
    z = fractal_surface(rng, shape, res, hurst=0.9, rms=900.0, min_wavelength=4 * res)
    sx, sy = (float(v) for v in latlon_to_xy(lat, lon, crs))
    dx = (x0 + (np.arange(shape[1]) + 0.5) * res - sx)[None, :]
    dy = (y_top - (np.arange(shape[0]) + 0.5) * res - sy)[:, None]
    az = rng.uniform(0, 2 * np.pi)
    z += (
        math.tan(math.radians(slope_deg))
        * (np.cos(az) * dx + np.sin(az) * dy)
        * np.exp(-(dx * dx + dy * dy) / (2 * slope_sigma_m**2))
    ).astype(np.float32)
    area_km2 = (shape[0] * res / 1e3) * (shape[1] * res / 1e3)
    # N(>1 km) ~ 0.01 per km^2 on heavily cratered terrain
    add_craters(z, res, rng, rng.poisson(0.01 * area_km2), 1000.0, 40000.0, fresh_fraction=0.2)
    if ridge:
        z += site_ridge(z, dx, dy, res, rng)
    return Raster(
        z.astype(np.float32),
        x0,
        y_top,
        res,
        crs,
        {"layer": "global", "seed": seed, "synthetic": "regolab sim.lunar"},
    )


def site_ridge(
    z: np.ndarray,
    dx: np.ndarray,
    dy: np.ndarray,
    res: float,
    rng: np.random.Generator,
    half_width_m: float = 6000.0,
    length_m: float = 30000.0,
    clearance_m: float = 300.0,
) -> np.ndarray:
    """A ridge through the site, high enough that the site clears its surroundings.

    Polar landing sites are chosen where the sun, 1-2 degrees high, reaches: on ridges
    between large craters (the paper's model 5 site is one). Random terrain puts the site
    in a low as often as not, where the whole descent ends in shadow. The ridge is an
    anisotropic Gaussian along a random azimuth whose height lifts the site
    ``clearance_m`` above the 95th percentile of the terrain within ``half_width_m * 2``.
    dx, dy: (1, cols) and (rows, 1) offsets from the site, metres. Returns the increment.
    """
    az = rng.uniform(0, np.pi)
    along = np.cos(az) * dx + np.sin(az) * dy
    across = -np.sin(az) * dx + np.cos(az) * dy
    shape = np.exp(-0.5 * (across / half_width_m) ** 2 - 0.5 * (along / length_m) ** 2)
    r0, c0 = int(np.argmin(np.abs(dy[:, 0]))), int(np.argmin(np.abs(dx[0, :])))
    near = (dx * dx + dy * dy) < (2 * half_width_m) ** 2
    # the site's own height relative to what surrounds it, before the ridge
    need = float(np.percentile(z[near], 95)) - float(z[r0, c0]) + clearance_m
    # the ridge lifts the surroundings too (by its shape there): solve for the amplitude
    lift = 1.0 - float(np.percentile(shape[near], 95))
    amplitude = max(0.0, need / max(lift, 0.2))
    return (amplitude * shape).astype(np.float32)


def make_base_dem(
    lat: float = SITE_LAT,
    lon: float = SITE_LON,
    size_m: float = 20480.0,
    res: float = 10.0,
    seed: int = 0,
    crs: str = POLAR_CRS,
    coarse: Raster | None = None,
    noise_m: float = 0.8,
) -> Raster:
    """Kaguya-like base DEM centred on (lat, lon): the coarse layer beneath (made with the
    same seed when not given, carrying the regional slope) interpolated, plus craters
    of 20 m - 2 km with rims, fractal roughness below 400 m, and stereo-product defects:
    correlated noise of ``noise_m`` rms (0.8 m), a seam between two strips, a few spikes and pits,
    and voids filled by smooth interpolation. float32 metres, north-up Raster."""
    if size_m < 1000 or res <= 0:
        raise ValueError(f"size_m must be >= 1 km and res > 0, got {size_m}, {res}")
    x0, y_top, shape = _grid_for(lat, lon, size_m, res, crs)
    if coarse is None:
        coarse = make_global_dem(lat, lon, max(4 * size_m, 102400.0), 100.0, seed, crs)
    rng = np.random.default_rng([seed, 6161])
    r, c = shape
    xs = x0 + (np.arange(c) + 0.5) * res
    ys = y_top - (np.arange(r) + 0.5) * res
    fc = (xs - coarse.x0) / coarse.res - 0.5
    fr = (coarse.y_top - ys) / coarse.res - 0.5
    if (
        fc.min() < 0
        or fr.min() < 0
        or fc.max() > coarse.shape[1] - 1
        or fr.max() > coarse.shape[0] - 1
    ):
        raise ValueError("the coarse layer does not cover the base DEM's extent")
    R_, C_ = np.meshgrid(fr, fc, indexing="ij")
    z = ndimage.map_coordinates(
        coarse.data.astype(np.float64), [R_, C_], order=3, mode="nearest"
    ).astype(np.float32)
    z += fractal_surface(rng, shape, res, hurst=0.8, rms=2.5, max_wavelength=400.0)
    area_km2 = (r * res / 1e3) * (c * res / 1e3)
    # N(>20 m) ~ 60 per km^2: near the equilibrium density of a mature surface
    add_craters(z, res, rng, rng.poisson(60.0 * area_km2), 20.0, 2000.0, fresh_fraction=0.3)
    z = add_stereo_artifacts(z, res, rng, noise_m)
    return Raster(
        z.astype(np.float32),
        x0,
        y_top,
        res,
        crs,
        {
            "layer": "base",
            "seed": seed,
            "synthetic": "regolab sim.lunar",
            "site_lat": lat,
            "site_lon": lon,
        },
    )


def base_dem(
    lat: float = SITE_LAT,
    lon: float = SITE_LON,
    crs: str = POLAR_CRS,
    size_m: float = 20480.0,
    res: float = 10.0,
    seed: int = 0,
) -> Raster:
    """The default base DEM of a run (``make_base_dem`` on its own coarse layer)."""
    return make_base_dem(lat, lon, size_m, res, seed, crs)


def add_stereo_artifacts(
    z: np.ndarray, res: float, rng: np.random.Generator, noise_m: float = 1.5
) -> np.ndarray:
    """The defects of a stereo DEM: correlated matching noise (about 2 cells), a small
    height offset between two image strips, isolated spikes and pits, and voids
    (shadowed or low-texture areas) filled with a smooth surface. Returns a new array."""
    z = z.astype(np.float32).copy()
    r, c = z.shape
    n = rng.standard_normal(z.shape).astype(np.float32)
    ndimage.gaussian_filter(n, 1.2, output=n)
    z += n / n.std() * noise_m
    # strip seam: the second strip sits a little higher, blended over a few cells
    seam = int(rng.uniform(0.3, 0.7) * c)
    z += (rng.uniform(0.5, 2.0) / (1 + np.exp(-(np.arange(c) - seam) / 3.0)))[None, :].astype(
        np.float32
    )
    # blunders
    k = max(1, r * c // 40000)
    ii, jj = rng.integers(0, r, k), rng.integers(0, c, k)
    z[ii, jj] += rng.choice([-1.0, 1.0], k) * rng.uniform(10, 40, k)
    # voids filled by interpolation
    void = np.zeros(z.shape, bool)
    for _ in range(max(1, r * c // 400000)):
        ci, cj, rad = rng.integers(0, r), rng.integers(0, c), rng.uniform(3, 15)
        yy, xx = np.ogrid[:r, :c]
        void |= (yy - ci) ** 2 + (xx - cj) ** 2 < rad**2
    if void.any():
        from scipy.interpolate import griddata

        edge = ndimage.binary_dilation(void, iterations=2) & ~void
        pts = np.argwhere(edge)
        tgt = np.argwhere(void)
        z[void] = griddata(
            pts, z[edge], tgt, method="linear", fill_value=float(np.median(z))
        ).astype(np.float32)
    return z


# ------------------------------------------------------------------------ real data


def read_base(path: str | Path = KEPLER, scale: float = 0.5, res: float | None = 10.0) -> Raster:
    """A real DEM as a base layer (default the LOLA Kepler file, heights x 0.5 m),
    resampled to ``res`` metres by cubic splines (None keeps the file's grid). The CRS is
    the file's own (the Kepler file: orthographic, as WKT)."""
    src = read_raster(path, scale=scale)
    if res is None or abs(res - src.res) < 1e-9 * src.res:
        return src
    a = src.data.astype(np.float64)
    hole = ~np.isfinite(a)
    if hole.any():
        a[hole] = np.nanmedian(a)
    rows, cols = src.shape
    n_r = int(rows * src.res / res)
    n_c = int(cols * src.res / res)
    fr = ((np.arange(n_r) + 0.5) * res / src.res - 0.5).clip(0, rows - 1)
    fc = ((np.arange(n_c) + 0.5) * res / src.res - 0.5).clip(0, cols - 1)
    out = np.empty((n_r, n_c), np.float32)
    coef = ndimage.spline_filter(a, 3)
    step = 256  # rows at a time keep the coordinate arrays small
    for i in range(0, n_r, step):
        R_, C_ = np.meshgrid(fr[i : i + step], fc, indexing="ij")
        out[i : i + step] = ndimage.map_coordinates(coef, [R_, C_], order=3, prefilter=False)
    if hole.any():
        hr = (
            ndimage.map_coordinates(
                hole.astype(np.float32), np.meshgrid(fr, fc, indexing="ij"), order=1
            )
            > 0.5
        )
        out[hr] = np.nan
    return Raster(out, src.x0, src.y_top, res, src.crs, {**src.tags, "resampled_from": str(path)})


def write_dem(raster: Raster, path: str | Path) -> Path:
    """Write a DEM layer as GeoTIFF (float32, nodata, CRS tag), atomically."""
    return write_raster(path, raster)


def main(argv=None) -> int:
    """``python -m sim.lunar OUT_DIR``: write base.tif, global.tif and their hillshades."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m sim.lunar")
    ap.add_argument("out_dir")
    ap.add_argument("--lat", type=float, default=SITE_LAT)
    ap.add_argument("--lon", type=float, default=SITE_LON)
    ap.add_argument("--size-km", type=float, default=20.48)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    import cv2

    from sim.preview import hillshade

    out = Path(a.out_dir)
    g = make_global_dem(a.lat, a.lon, seed=a.seed)
    b = make_base_dem(a.lat, a.lon, a.size_km * 1000, seed=a.seed, coarse=g)
    for name, r in (("global", g), ("base", b)):
        print(write_dem(r, out / f"{name}.tif"))
        cv2.imwrite(str(out / f"{name}.png"), hillshade(r.data[::-1], r.res)[::-1])
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
