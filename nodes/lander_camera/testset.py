"""A tile set for the lander camera without the rest of the chain (tests, benches, demos).

Written in the format of ``tiles/index.json`` (nodes/README.md): a coarse base (the real
LOLA Kepler DEM at 48 m, its half-metre steps smoothed (``detail.dequantise``), priority
0, or a synthetic crater field), a 10 m base around the
site (the Kepler DEM resampled plus small craters, priority 1) and a 0.3 m site tile
(the 10 m base plus metre-scale craters and boulders, tapered to zero at its border the way
the fusion blending leaves it, priority 2).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import cv2
import numpy as np

from nodes.lib.datasets import KEPLER  # noqa: E402
from nodes.lib.geotiff import Raster, read_raster, write_raster
from nodes.runtime.atomic import write_text

KEPLER_SITE = (2000.0, -2000.0)  # on Kepler's floor, metres in the file's CRS


def add_craters(
    h: np.ndarray,
    res: float,
    rng: np.random.Generator,
    n: int,
    d_min: float,
    d_max: float,
    weight: np.ndarray | None = None,
) -> None:
    """Add ``n`` bowl craters with raised rims (diameters in metres, power law D^-2) in place.

    Profile for radius R = D/2, depth 0.2 D, rim 0.04 D: rim - depth (1 - (r/R)^2) inside,
    rim (R/r)^3 outside (shifted to reach 0 at 3 R); ``weight`` (same shape, 0..1) scales
    them (tapering).
    """
    rows, cols = h.shape
    u = rng.random(n)
    # inverse CDF of p(D) ~ D^-3 (cumulative ~ D^-2) between d_min and d_max
    a, b = d_min**-2, d_max**-2
    D = (a - u * (a - b)) ** -0.5
    cr = rng.random(n) * rows
    cc = rng.random(n) * cols
    for d, r0, c0 in zip(D, cr, cc, strict=True):
        R = d / 2 / res
        w = int(math.ceil(3 * R)) + 1
        i0, i1 = max(0, int(r0) - w), min(rows, int(r0) + w + 1)
        j0, j1 = max(0, int(c0) - w), min(cols, int(c0) + w + 1)
        if i1 <= i0 or j1 <= j0:
            continue
        yy, xx = np.mgrid[i0:i1, j0:j1]
        rr = np.hypot(yy + 0.5 - r0, xx + 0.5 - c0) / max(R, 1e-6)
        depth, rim = 0.2 * d, 0.04 * d
        # the ejecta term falls to exactly 0 at 3 R (no step, no ring in the shading)
        out = rim * (np.maximum(rr, 1) ** -3 - 1 / 27) / (1 - 1 / 27)
        prof = np.where(rr < 1, rim - depth * (1 - rr**2), np.maximum(out, 0.0))
        if weight is not None:
            prof *= weight[i0:i1, j0:j1]
        h[i0:i1, j0:j1] += prof.astype(np.float32)


def add_boulders(
    h: np.ndarray,
    res: float,
    rng: np.random.Generator,
    n: int,
    d_min: float = 0.6,
    d_max: float = 3.0,
    weight: np.ndarray | None = None,
) -> None:
    """Half-ellipsoid boulders, diameters uniform in [d_min, d_max] metres, in place."""
    rows, cols = h.shape
    for _ in range(n):
        d = rng.uniform(d_min, d_max)
        R = d / 2 / res
        r0, c0 = rng.random() * rows, rng.random() * cols
        w = int(math.ceil(R)) + 1
        i0, i1 = max(0, int(r0) - w), min(rows, int(r0) + w + 1)
        j0, j1 = max(0, int(c0) - w), min(cols, int(c0) + w + 1)
        yy, xx = np.mgrid[i0:i1, j0:j1]
        q = 1 - (np.hypot(yy + 0.5 - r0, xx + 0.5 - c0) / max(R, 1e-6)) ** 2
        bump = 0.6 * d * np.sqrt(np.clip(q, 0, None))
        if weight is not None:
            bump *= weight[i0:i1, j0:j1]
        h[i0:i1, j0:j1] += bump.astype(np.float32)


def taper(shape: tuple[int, int], frac: float = 0.15) -> np.ndarray:
    """(rows, cols) float32 weight: 1 inside, smoothstep to 0 over ``frac`` of each side."""

    def ramp(n):
        x = (np.arange(n) + 0.5) / n
        e = np.clip(np.minimum(x, 1 - x) / frac, 0, 1)
        return e * e * (3 - 2 * e)

    return np.outer(ramp(shape[0]), ramp(shape[1])).astype(np.float32)


def resample(
    src: Raster, x0: float, y_top: float, res: float, shape: tuple[int, int]
) -> np.ndarray:
    """Bicubic resampling of ``src`` onto the grid with left/top edges x0, y_top (C1: no facets)."""
    # site (col, row) -> source (col, row), both at cell centres
    a = res / src.res
    M = np.array(
        [
            [a, 0.0, (x0 + 0.5 * res - src.x0) / src.res - 0.5],
            [0.0, a, (src.y_top - (y_top - 0.5 * res)) / src.res - 0.5],
        ]
    )
    return cv2.warpAffine(
        src.data,
        M,
        (shape[1], shape[0]),
        flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )


def make_tileset(
    out_dir: str | os.PathLike,
    base: str = "kepler",
    site_size_m: float = 500.0,
    site_res: float = 0.3,
    base10_size_m: float = 4000.0,
    base10_res: float = 10.0,
    site_xy: tuple[float, float] | None = None,
    seed: int = 0,
    synthetic_size_m: float = 20000.0,
    dequantise: bool = True,
) -> Path:
    """Write base, 10 m base and site tiles plus ``index.json`` into ``out_dir``; returns the index.

    base: "kepler" (the LOLA file, 48 m) or "synthetic" (a 100 m crater field of
    ``synthetic_size_m``). Site and 10 m base are centred on ``site_xy`` (default: Kepler's
    floor, or the middle of the synthetic field). dequantise: false keeps Kepler's half-metre
    steps (the terraces, for comparison).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    if base == "kepler":
        coarse = read_raster(KEPLER, scale=0.5)
        # whole half metres: smoothed below the step before anything is resampled from it,
        # or the 10 m base and the site inherit its terraces
        from . import detail as dt

        # (the parameter dequantise, not the function: false keeps the steps)
        q = dt.quantisation_step(coarse.data) if dequantise else 0.0
        if q > 0:
            coarse.data = dt.dequantise(coarse.data, q)
        sx, sy = site_xy or KEPLER_SITE
    elif base == "synthetic":
        n = int(synthetic_size_m / 100.0)
        h = np.zeros((n, n), np.float32)
        add_craters(h, 100.0, rng, 60, 400.0, 6000.0)
        coarse = Raster(h, -synthetic_size_m / 2, synthetic_size_m / 2, 100.0, "bin")
        sx, sy = site_xy or (0.0, 0.0)
    else:
        raise ValueError(f"base must be 'kepler' or 'synthetic', got {base!r}")
    crs = coarse.crs
    tiles = []
    write_raster(out / "base.tif", Raster(coarse.data, coarse.x0, coarse.y_top, coarse.res, crs))
    tiles.append(
        {
            "name": "base",
            "path": "base.tif",
            "bounds": list(coarse.bounds),
            "resolution": coarse.res,
            "priority": 0,
            "shape": list(coarse.shape),
        }
    )
    # 10 m base: resampled and enriched with craters below the coarse resolution
    n10 = int(round(base10_size_m / base10_res))
    x0 = sx - n10 * base10_res / 2
    yt = sy + n10 * base10_res / 2
    h10 = resample(coarse, x0, yt, base10_res, (n10, n10))
    add_craters(h10, base10_res, rng, int(base10_size_m**2 / 4e4), 30.0, 300.0, taper(h10.shape))
    r10 = Raster(h10, x0, yt, base10_res, crs)
    write_raster(out / "base10.tif", r10)
    tiles.append(
        {
            "name": "base10",
            "path": "base10.tif",
            "bounds": list(r10.bounds),
            "resolution": base10_res,
            "priority": 1,
            "shape": [n10, n10],
        }
    )
    # 0.3 m site
    ns = int(round(site_size_m / site_res))
    x0 = sx - ns * site_res / 2
    yt = sy + ns * site_res / 2
    hs = resample(r10, x0, yt, site_res, (ns, ns))
    w = taper(hs.shape)
    add_craters(hs, site_res, rng, int(site_size_m**2 / 100.0), 1.0, 40.0, w)
    add_boulders(hs, site_res, rng, int(site_size_m**2 / 500.0), weight=w)
    del w
    site_tile = Raster(hs, x0, yt, site_res, crs)
    write_raster(out / "site.tif", site_tile)
    z = float(hs[ns // 2, ns // 2])
    tiles.append(
        {
            "name": "site",
            "path": "site.tif",
            "bounds": list(site_tile.bounds),
            "resolution": site_res,
            "priority": 2,
            "shape": [ns, ns],
        }
    )
    index = {
        "crs": crs,
        "radius_m": 1737400.0,
        "site": {"lat": 8.12, "lon": -38.01, "heading_deg": 0.0, "x": sx, "y": sy, "z": z},
        "tiles": tiles,
    }
    return write_text(out / "index.json", json.dumps(index, indent=1))


def main(argv=None) -> int:
    """``python -m nodes.lander_camera.testset OUT_DIR [--base kepler|synthetic] [--site-m 500]``"""
    import argparse

    ap = argparse.ArgumentParser(
        prog="python -m nodes.lander_camera.testset",
        description="write a lander-camera tile set and its index.json",
    )
    ap.add_argument("out_dir")
    ap.add_argument("--base", default="kepler", choices=["kepler", "synthetic"])
    ap.add_argument("--site-m", type=float, default=500.0, help="site tile size, m (0.3 m cells)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    print(make_tileset(a.out_dir, a.base, a.site_m, seed=a.seed))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
