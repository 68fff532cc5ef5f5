"""Terrain models of the soil bin (the paper's five), seeded, with albedo and lamp shading.

A ``Terrain`` is a regular grid in the bin frame: ``height[i, j]`` (float32, metres, z up)
is the surface at (x0 + j res, y0 + i res), row index growing with y; the surface between
samples is bilinear (exactly what the renderer casts against). ``albedo`` is the
gravel-sand reflectance on the same grid, ``radiance`` the baked Lambertian shading of the
testbed's lamps with cast shadows (view-independent, so the renderer only looks it up).

Models (``make_terrain(model, ...)``), all on a ``section`` (x in [0, L], y in [0, W]) with
flat access stripes at both ends, stones of 2-5 cm, crater diameters from a power law
(cumulative N(>D) ~ D^-2), fresh crater depth 0.2 D with a raised rim (0.04 D), landing sites
as flat, obstacle-free ellipses:
1. a smooth plane with a few stones;
2. many small (2-5 cm) and midsize (5-50 cm) craters, two small landing sites close together;
3. four large bowl craters (0.5-1.5 m) with small craters on their walls, one ~2 m site;
4. a high plateau behind a steep ridge of sharp-edged stones, a large crater on top, one
   site on the plateau and one on the lower plane next to the ridge;
5. a shape following a low-resolution DEM (any GeoTIFF, default the LOLA Kepler file),
   with the fine craters and stones added on top.
Feature counts scale with the section's area and sizes are capped by it, so the "small"
patch has the same kinds of features as the full bin.

Band limits: the albedo is white noise blurred to a 0.9 mm grain (at least 0.6 cells) plus
coarser layers, so it has contrast at every 3 mm DEM cell yet little energy beyond the
1.5 mm full-resolution pixel; the renderer's 2 x 2 sub-pixel rays integrate it over each
pixel and the 2 x 2 binning to half resolution removes the rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba as nb
import numpy as np
from scipy import ndimage

from nodes.lib import datasets

KEPLER = str(datasets.KEPLER)


@dataclass
class LandingSite:
    cx: float
    cy: float
    a: float  # semi-major axis, metres
    b: float  # semi-minor axis
    angle_deg: float  # major axis from bin +x, counter-clockwise
    height: float = 0.0

    def outline(self, n: int = 64) -> np.ndarray:
        """(n, 2) x, y points of the ellipse, metres."""
        t = np.linspace(0, 2 * np.pi, n, endpoint=False)
        c, s = math.cos(math.radians(self.angle_deg)), math.sin(math.radians(self.angle_deg))
        u, v = self.a * np.cos(t), self.b * np.sin(t)
        return np.column_stack([self.cx + c * u - s * v, self.cy + s * u + c * v])

    def rho(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Normalised elliptical radius (1 on the outline)."""
        c, s = math.cos(math.radians(self.angle_deg)), math.sin(math.radians(self.angle_deg))
        dx, dy = x - self.cx, y - self.cy
        return np.hypot((c * dx + s * dy) / self.a, (-s * dx + c * dy) / self.b)

    def to_json(self) -> dict:
        return {
            "centre": [self.cx, self.cy],
            "semi_axes": [self.a, self.b],
            "angle_deg": self.angle_deg,
            "height": self.height,
            "outline": self.outline().round(5).tolist(),
        }


@dataclass
class Lamp:
    azimuth: str  # direction the light travels: "+x" | "-x" | "+y" | "-y"
    elevation_deg: float
    irradiance: float


DEFAULT_LAMPS = (Lamp("+x", 35.0, 0.8), Lamp("-y", 60.0, 0.35))
AMBIENT = 0.2


@dataclass
class Terrain:
    height: np.ndarray  # (rows, cols) float32 metres
    albedo: np.ndarray  # (rows, cols) float32
    x0: float
    y0: float
    res: float
    model: int = 0
    section: tuple = (0.0, 0.0, 6.0, 5.0)
    landing_sites: list = field(default_factory=list)
    radiance: np.ndarray | None = None
    features: list = field(default_factory=list)  # what add_crater / add_stone placed

    @property
    def shape(self):
        return self.height.shape

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the sample points."""
        r, c = self.height.shape
        return (self.x0, self.y0, self.x0 + (c - 1) * self.res, self.y0 + (r - 1) * self.res)

    def height_at(self, x, y) -> np.ndarray:
        """Bilinear height (metres) at bin-frame x, y (arrays broadcast); NaN outside."""
        x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
        fx = (x - self.x0) / self.res
        fy = (y - self.y0) / self.res
        out = ndimage.map_coordinates(
            self.height,
            [fy.ravel(), fx.ravel()],
            order=1,
            mode="constant",
            cval=np.nan,
            prefilter=False,
        )
        r, c = self.height.shape
        bad = (fx < 0) | (fy < 0) | (fx > c - 1) | (fy > r - 1)
        out = out.reshape(x.shape)
        out[bad] = np.nan
        return out

    def coords(self) -> tuple[np.ndarray, np.ndarray]:
        r, c = self.height.shape
        return self.x0 + np.arange(c) * self.res, self.y0 + np.arange(r) * self.res


# ---------------------------------------------------------------------------- features


def power_law_diameters(
    rng: np.random.Generator, n: int, d_min: float, d_max: float, slope: float = 2.0
) -> np.ndarray:
    """``n`` diameters in [d_min, d_max] with cumulative N(>D) ~ D^-slope (inverse CDF)."""
    u = rng.random(n)
    q = (d_min / d_max) ** slope
    return d_min * (1.0 - u * (1.0 - q)) ** (-1.0 / slope)


def crater_profile(r: np.ndarray, depth: float, rim: float) -> np.ndarray:
    """Height change of a fresh crater at normalised radius r (1 = rim crest), metres:
    a parabolic bowl from -depth at the centre to +rim at the crest, then an ejecta
    blanket falling as r^-3 to zero at r = 3."""
    r = np.asarray(r)
    inside = -depth + (depth + rim) * r * r
    k = 3.0**-3
    outside = rim * np.clip((np.maximum(r, 1.0) ** -3 - k) / (1.0 - k), 0.0, None)
    return np.where(r < 1.0, inside, outside)


def _window(t: Terrain, cx: float, cy: float, radius: float):
    """Index slices and coordinate grids of the cells within ``radius`` of (cx, cy)."""
    r, c = t.height.shape
    j0 = max(0, int((cx - radius - t.x0) / t.res))
    j1 = min(c, int((cx + radius - t.x0) / t.res) + 2)
    i0 = max(0, int((cy - radius - t.y0) / t.res))
    i1 = min(r, int((cy + radius - t.y0) / t.res) + 2)
    if j0 >= j1 or i0 >= i1:
        return None
    xs = t.x0 + np.arange(j0, j1) * t.res
    ys = t.y0 + np.arange(i0, i1) * t.res
    return (slice(i0, i1), slice(j0, j1)), xs[None, :], ys[:, None]


def add_crater(
    t: Terrain,
    cx: float,
    cy: float,
    d: float,
    depth_ratio: float = 0.2,
    rim_ratio: float = 0.04,
    group: str = "scattered",
) -> None:
    """Add a fresh crater of diameter ``d`` metres at (cx, cy), in place (additive, so it
    sits on slopes and on the walls of larger craters), and list it in ``t.features``:
    ``depth`` is the floor below the surface it was dug into, ``rim`` the crest above it."""
    R = d / 2.0
    w = _window(t, cx, cy, 3.0 * R)
    if w is None:
        return
    t.features.append(
        {
            "kind": "crater",
            "group": group,
            "centre": [float(cx), float(cy)],
            "diameter": float(d),
            "depth": float(depth_ratio * d),
            "rim": float(rim_ratio * d),
        }
    )
    sl, xs, ys = w
    rr = np.hypot(xs - cx, ys - cy) / R
    t.height[sl] += crater_profile(rr, depth_ratio * d, rim_ratio * d).astype(np.float32)
    # fresh ejecta is slightly brighter near the rim
    t.albedo[sl] *= (1.0 + 0.06 * np.exp(-(((rr - 1.1) / 0.4) ** 2))).astype(np.float32)


def add_stone(
    t: Terrain,
    rng: np.random.Generator,
    cx: float,
    cy: float,
    d: float,
    sharp: bool = False,
    group: str = "scattered",
) -> None:
    """Place a stone of size ``d`` metres (partly embedded), in place: rounded ellipsoid, or
    a sharp-edged block (truncated pyramid) for ridges; list it in ``t.features`` with its
    footprint (semi-axes, angle), ``base`` (the ground level it sits on) and ``height`` (its
    top above that base)."""
    a = d / 2.0
    b = a * rng.uniform(0.6, 1.0)
    hs = d * rng.uniform(0.3, 0.55)
    ang = rng.uniform(0, np.pi)
    w = _window(t, cx, cy, a * 1.05)
    if w is None:
        return
    sl, xs, ys = w
    c, s = math.cos(ang), math.sin(ang)
    u = ((xs - cx) * c + (ys - cy) * s) / a
    v = (-(xs - cx) * s + (ys - cy) * c) / b
    if sharp:
        m = np.maximum(np.abs(u), np.abs(v))
        prof = hs * np.clip((1.0 - m) * rng.uniform(2.0, 4.0), 0.0, 1.0)
        tilt = rng.normal(0, 0.25, 2)
        prof = np.where(prof > 0, prof * (1 + tilt[0] * u + tilt[1] * v), 0.0)
    else:
        prof = hs * np.sqrt(np.clip(1.0 - u * u - v * v, 0.0, None))
    base = float(np.median(t.height[sl]))
    new = (base + prof).astype(np.float32)
    on = prof > 0
    hsl = t.height[sl]
    top = on & (new > hsl)
    hsl[top] = new[top]
    tone = np.float32(rng.uniform(0.55, 1.5))
    t.albedo[sl][on] *= tone
    if top.any():
        t.features.append(
            {
                "kind": "stone",
                "group": group,
                "sharp": bool(sharp),
                "centre": [float(cx), float(cy)],
                "size": float(d),
                "semi_axes": [float(a), float(b)],
                "angle_deg": math.degrees(ang),
                "base": base,
                "height": float(new[top].max()) - base,
            }
        )


def flatten_site(t: Terrain, site: LandingSite, band: float = 0.15) -> None:
    """Make ``site`` a horizontal plane (its mean height), blended over ``band`` metres."""
    # the blend weight uses (rho - 1) min(a, b), which reaches ``band`` only this far out
    pad = max(site.a, site.b) * (1.0 + band / min(site.a, site.b)) + 2 * t.res
    w = _window(t, site.cx, site.cy, pad)
    if w is None:
        return
    sl, xs, ys = w
    rho = site.rho(xs, ys)
    inside = rho <= 1.0
    h = t.height[sl]
    level = float(h[inside].mean()) if inside.any() else float(h.mean())
    # distance outside the outline, approximately, in metres
    dist = (rho - 1.0) * min(site.a, site.b)
    s = np.clip(1.0 - dist / band, 0.0, 1.0)
    wgt = np.where(inside, 1.0, s * s * (3 - 2 * s))
    t.height[sl] = (wgt * level + (1 - wgt) * h).astype(np.float32)
    site.height = level


# ---------------------------------------------------------------------------- textures


def _noise(rng, shape, sigma_cells, dtype=np.float32):
    """Gaussian-filtered white noise of unit standard deviation; wide filters are done on a
    coarser grid and interpolated up (the field is smooth at that scale anyway)."""
    import cv2

    f = max(1, int(sigma_cells / 3))
    cshape = (shape[0] // f + 3, shape[1] // f + 3)
    n = rng.standard_normal(cshape, dtype=dtype)
    ndimage.gaussian_filter(n, sigma_cells / f, output=n, mode="wrap", truncate=3.0)
    if f > 1:
        n = cv2.resize(n, (cshape[1] * f, cshape[0] * f), interpolation=cv2.INTER_CUBIC)
    n = np.ascontiguousarray(n[: shape[0], : shape[1]])
    sd = n.std()
    return n / (sd if sd > 0 else 1.0)


def gravel_albedo(rng: np.random.Generator, shape, res: float) -> np.ndarray:
    """Gravel-sand reflectance (float32, mean ~0.45): grains at the cell scale, gravel of a
    few millimetres and patchy tones over decimetres."""
    # grain scale fixed in metres (0.9 mm), so every grid spacing gives the same texture
    a = 0.45 + 0.075 * _noise(rng, shape, max(0.6, 0.0009 / res))
    a += 0.045 * _noise(rng, shape, 0.0015 / res + 0.5)
    a += 0.03 * _noise(rng, shape, 0.1 / res)
    return np.clip(a, 0.05, 0.95).astype(np.float32)


# ---------------------------------------------------------------------------- shading


@nb.njit(cache=True)
def _sweep_shadow(h, step_drop, soft):
    """Lit fraction for light travelling along +columns; step_drop = res * tan(elevation)."""
    r, c = h.shape
    out = np.empty((r, c), np.float32)
    for i in range(r):
        s = -1e30
        for j in range(c):
            s -= step_drop
            if h[i, j] > s:
                s = h[i, j]
            d = s - h[i, j]
            out[i, j] = 1.0 - d / soft if d < soft else 0.0
    return out


def lamp_shadow(height: np.ndarray, res: float, lamp: Lamp, soft: float = 3e-4) -> np.ndarray:
    """Lit fraction (0..1) of each cell for ``lamp`` (cast shadows of the heightfield)."""
    drop = res * math.tan(math.radians(lamp.elevation_deg))
    view = {
        "+x": lambda a: a,
        "-x": lambda a: a[:, ::-1],
        "+y": lambda a: a.T,
        "-y": lambda a: a[::-1, :].T,
    }[lamp.azimuth]
    inv = {
        "+x": lambda a: a,
        "-x": lambda a: a[:, ::-1],
        "+y": lambda a: a.T,
        "-y": lambda a: a.T[::-1, :],
    }[lamp.azimuth]
    lit = _sweep_shadow(np.ascontiguousarray(view(height)), drop, soft)
    return np.ascontiguousarray(inv(lit))


def lamp_direction(lamp: Lamp) -> np.ndarray:
    """Unit vector from the surface towards the lamp."""
    e = math.radians(lamp.elevation_deg)
    d = {"+x": (-1, 0), "-x": (1, 0), "+y": (0, -1), "-y": (0, 1)}[lamp.azimuth]
    return np.array([d[0] * math.cos(e), d[1] * math.cos(e), math.sin(e)])


def bake_radiance(t: Terrain, lamps=DEFAULT_LAMPS, ambient: float = AMBIENT) -> np.ndarray:
    """Radiance grid: albedo x (ambient + sum of lamp irradiance x cos(incidence) x lit)."""
    h = t.height
    gy, gx = np.gradient(h, t.res)
    inv_n = 1.0 / np.sqrt(1.0 + gx * gx + gy * gy)
    xs, ys = t.coords()
    (sx0, sy0, sx1, sy1) = t.section
    # the lamps are not at infinity: a gentle fall-off away from the middle of the bin
    fall = (
        1.0
        - 0.12 * ((xs[None, :] - (sx0 + sx1) / 2) / max(sx1 - sx0, 1e-6)) ** 2
        - 0.08 * ((ys[:, None] - (sy0 + sy1) / 2) / max(sy1 - sy0, 1e-6)) ** 2
    )
    e = np.full(h.shape, ambient, np.float32)
    for lamp in lamps:
        L = lamp_direction(lamp)
        cosi = np.clip((-gx * L[0] - gy * L[1] + L[2]) * inv_n, 0.0, None)
        e += (lamp.irradiance * cosi * lamp_shadow(h, t.res, lamp) * fall).astype(np.float32)
    return (t.albedo * e).astype(np.float32)


# ---------------------------------------------------------------------------- models


def _smoothstep(s):
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _place(rng, n, box, avoid, min_sep_fn=None, tries=50):
    """Up to ``n`` random points in box (xmin, ymin, xmax, ymax), rejecting those for which
    ``avoid(x, y)`` is true."""
    out = []
    for _ in range(n):
        for _ in range(tries):
            x, y = rng.uniform(box[0], box[2]), rng.uniform(box[1], box[3])
            if not avoid(x, y):
                out.append((x, y))
                break
    return out


def _site_avoider(sites, margin_fn):
    def avoid(x, y, r=0.0):
        return any(
            s.rho(np.array(x), np.array(y)) * min(s.a, s.b) < min(s.a, s.b) + margin_fn(r)
            for s in sites
        )

    return avoid


def _scatter_craters(t, rng, box, density, d_min, d_max, sites, area_box=None):
    area = (box[2] - box[0]) * (box[3] - box[1])
    n = rng.poisson(density * area)
    ds = power_law_diameters(rng, n, d_min, d_max)
    for d in ds:
        # the rim stays inside the shaped area (its edges are the bin's walls)
        m = min(d / 2, 0.25 * (box[2] - box[0]), 0.25 * (box[3] - box[1]))
        for _ in range(20):
            x, y = rng.uniform(box[0] + m, box[2] - m), rng.uniform(box[1] + m, box[3] - m)
            if not any(
                s.rho(np.array(x), np.array(y)) < 1.0 + 1.6 * d / min(s.a, s.b) + 0.1 for s in sites
            ):
                add_crater(t, x, y, d)
                break


def _scatter_stones(t, rng, box, density, sites, d_min=0.02, d_max=0.05):
    area = (box[2] - box[0]) * (box[3] - box[1])
    n = rng.poisson(density * area)
    for d in power_law_diameters(rng, n, d_min, d_max):
        for _ in range(20):
            x, y = rng.uniform(box[0], box[2]), rng.uniform(box[1], box[3])
            if not any(
                s.rho(np.array(x), np.array(y)) < 1.0 + d / min(s.a, s.b) + 0.1 for s in sites
            ):
                add_stone(t, rng, x, y, d)
                break


def _site_fits(site, box, others, gap=0.05):
    o = site.outline(32)
    if (
        o[:, 0].min() < box[0]
        or o[:, 0].max() > box[2]
        or o[:, 1].min() < box[1]
        or o[:, 1].max() > box[3]
    ):
        return False
    return all(np.all(s.rho(o[:, 0], o[:, 1]) > 1.0 + gap / min(s.a, s.b)) for s in others)


def _random_site(rng, box, major, others, tries=200, near=None, prefer=None):
    """A landing site ellipse with major axis ``major`` inside ``box``, clear of ``others``
    (next to ``near`` if given); inside ``prefer`` (a box) when one fits there."""
    if prefer is not None:
        pb = (
            max(box[0], prefer[0]),
            max(box[1], prefer[1]),
            min(box[2], prefer[2]),
            min(box[3], prefer[3]),
        )
        if pb[2] - pb[0] > major and pb[3] - pb[1] > major:
            s = _random_site(rng, pb, major, others, tries, near)
            if s is not None:
                return s
    for _ in range(tries):
        a = major / 2.0
        b = a * rng.uniform(0.6, 0.8)
        if near is not None:
            ang = rng.uniform(0, 2 * np.pi)
            dd = near.a + a + rng.uniform(0.1, 0.3)
            cx, cy = near.cx + dd * math.cos(ang), near.cy + dd * math.sin(ang)
        else:
            cx, cy = rng.uniform(box[0], box[2]), rng.uniform(box[1], box[3])
        s = LandingSite(float(cx), float(cy), float(a), float(b), float(rng.uniform(0, 180)))
        if _site_fits(s, box, others):
            return s
    return None


def make_terrain(
    model: int,
    seed: int,
    extent: tuple[float, float, float, float],
    section: tuple[float, float, float, float],
    res: float = 0.0015,
    sand_level: float = 0.0,
    stripe: float | None = None,
    dem_path: str | None = None,
    dem_scale: float = 0.5,
    relief: float | None = None,
    lamps=DEFAULT_LAMPS,
    site_box: tuple | None = None,
) -> Terrain:
    """Build terrain model ``model`` (1-5) over ``extent`` (xmin, ymin, xmax, ymax) metres.

    section: the shaped area (x in [sx0, sx1], y in [sy0, sy1]); ``stripe`` metres at both
    x ends of it stay flat (default 0.5 m, or a tenth of the length if less than 5 m).
    Outside the section the bin is flat sand. res: grid spacing, metres. Model 5 follows the
    GeoTIFF ``dem_path`` (heights x ``dem_scale``), scaled to ``relief`` metres (0.3).
    site_box: (xmin, ymin, xmax, ymax) where landing sites go when they fit (the plan's
    usable area, so that the DEM covers them).
    Returns a Terrain with height, albedo, baked radiance and landing sites.
    """
    if model not in (1, 2, 3, 4, 5):
        raise ValueError(f"terrain model must be 1..5, got {model!r}")
    if not (extent[2] > extent[0] and extent[3] > extent[1]) or res <= 0:
        raise ValueError(f"bad extent {extent} or res {res}")
    rng = np.random.default_rng([seed, model, 2718])
    cols = int(round((extent[2] - extent[0]) / res)) + 1
    rows = int(round((extent[3] - extent[1]) / res)) + 1
    x0 = math.floor(extent[0] / res) * res
    y0 = math.floor(extent[1] / res) * res
    shape = (rows, cols)
    sx0, sy0, sx1, sy1 = section
    L, W = sx1 - sx0, sy1 - sy0
    if stripe is None:
        stripe = 0.5 if L >= 5.0 else 0.1 * L
    box = (sx0 + stripe, sy0 + 0.02 * W, sx1 - stripe, sy1 - 0.02 * W)  # shaped area
    bw, bh = box[2] - box[0], box[3] - box[1]
    size = min(bw, bh)
    area_scale = bw * bh / 25.0
    h = np.full(shape, sand_level, np.float32)
    # hand-raked sand is never quite flat: a few millimetres of long undulation
    h += (0.002 * _noise(rng, shape, 0.25 / res)).astype(np.float32)
    t = Terrain(h, gravel_albedo(rng, shape, res), x0, y0, res, model, tuple(section), [])
    xs, ys = t.coords()
    sites: list[LandingSite] = []
    if model == 1:
        _scatter_stones(t, rng, box, 1.0, sites)
    elif model == 2:
        s1 = _random_site(rng, box, min(1.0, 0.35 * size), sites, prefer=site_box)
        sites.append(s1)
        s2 = _random_site(rng, box, min(1.0, 0.35 * size), sites, near=s1, prefer=site_box)
        if s2 is not None:
            sites.append(s2)
        _scatter_craters(t, rng, box, 30.0, 0.02, min(0.5, 0.3 * size), sites)
        _scatter_stones(t, rng, box, 6.0, sites)
    elif model == 3:
        small_patch = size < 2.0
        site = _random_site(
            rng, box, min(2.0, (0.35 if small_patch else 0.45) * size), sites, prefer=site_box
        )
        sites.append(site)
        # four bowls on the full bin; a patch keeps two smaller ones so it still shows the kind
        n_big = 4 if area_scale >= 1 else max(2, int(round(4 * area_scale)))
        d_max = min(1.5, (0.45 if small_patch else 0.6) * size)
        d_min = min(0.5, (0.3 if small_patch else 0.4) * size)
        big: list[tuple[float, float, float]] = []
        for d in np.sort(power_law_diameters(rng, n_big * 3, d_min, d_max))[::-1]:
            for _ in range(200):
                x = rng.uniform(box[0] + 0.5 * d, box[2] - 0.5 * d)
                y = rng.uniform(box[1] + 0.5 * d, box[3] - 0.5 * d)
                clear_site = site.rho(np.array(x), np.array(y)) > 1.0 + 0.6 * d / min(
                    site.a, site.b
                )
                clear_big = all(math.hypot(x - bx, y - by) > 0.55 * (d + bd) for bx, by, bd in big)
                if clear_site and clear_big:
                    big.append((x, y, d))
                    break
            if len(big) == n_big:
                break
        for x, y, d in big:
            add_crater(t, x, y, d, depth_ratio=0.2, rim_ratio=0.05, group="bowl")
        # smaller craters on the walls and rims of the large ones
        for x, y, d in big:
            n = rng.poisson(25 * d * d)
            for dd in power_law_diameters(rng, n, 0.02, 0.15 * d):
                rr, aa = d / 2 * math.sqrt(rng.uniform(0.1, 1.6)), rng.uniform(0, 2 * np.pi)
                add_crater(t, x + rr * math.cos(aa), y + rr * math.sin(aa), dd, group="wall")
        _scatter_craters(t, rng, box, 8.0, 0.02, min(0.3, 0.25 * size), sites)
        _scatter_stones(t, rng, box, 5.0, sites)
    elif model == 4:
        # the ridge runs across the bin at about 55 % of the shaped length, wavy
        plateau_h = 0.25 * min(1.0, size / 4.0) + 0.05
        xr0 = box[0] + 0.5 * bw
        ridge_x = xr0 + 0.04 * bw * np.sin(
            2 * np.pi * (ys - sy0) / max(W, 1e-6) * 1.5 + rng.uniform(0, 6.28)
        )
        width = 0.04
        s = np.clip((xs[None, :] - ridge_x[:, None]) / width + 0.5, 0.0, 1.0)
        # the plateau slopes down to the far access stripe and to the bin's side walls
        ramp = max(0.6 * stripe, 0.1 * size)
        far = _smoothstep((box[2] - xs[None, :]) / ramp)
        side = _smoothstep(np.minimum(ys - box[1], box[3] - ys) / ramp)[:, None]
        t.height += (plateau_h * _smoothstep(s) * far * side).astype(np.float32)
        up_box = (xr0 + 0.1, box[1], box[2], box[3])
        s1 = _random_site(rng, up_box, min(1.5, 0.35 * size), sites, prefer=site_box)
        if s1 is not None:
            sites.append(s1)
        s2 = _random_site(
            rng,
            (xr0 - 0.1 - min(1.5, 0.35 * size) - 0.2, box[1], xr0 - 0.1, box[3]),
            min(1.5, 0.35 * size),
            sites,
            prefer=site_box,
        )
        if s2 is not None:
            sites.append(s2)
        # a large crater on top of the plateau
        d = min(1.2, 0.3 * size)
        for _ in range(200):
            x = rng.uniform(up_box[0] + 0.6 * d, up_box[2] - 0.6 * d)
            y = rng.uniform(up_box[1] + 0.6 * d, up_box[3] - 0.6 * d)
            if all(s.rho(np.array(x), np.array(y)) > 1.0 + 0.8 * d / min(s.a, s.b) for s in sites):
                add_crater(t, x, y, d, rim_ratio=0.05, group="plateau")
                break
        # the ridge face: sharp-edged stones next to each other
        for y in np.arange(box[1] + 0.05, box[3] - 0.05, 0.035):
            i = min(len(ys) - 1, max(0, int((y - y0) / res)))
            for k in range(2):
                ds = rng.uniform(0.04, 0.09)
                add_stone(
                    t,
                    rng,
                    ridge_x[i] + rng.normal(0, 0.015) - 0.01 * k,
                    y + rng.normal(0, 0.008),
                    ds,
                    sharp=True,
                    group="ridge",
                )
        _scatter_craters(t, rng, box, 15.0, 0.02, min(0.3, 0.2 * size), sites)
        _scatter_stones(t, rng, box, 5.0, sites)
    elif model == 5:
        from nodes.lib.geotiff import read_raster

        dem = read_raster(dem_path or KEPLER, scale=dem_scale)
        relief = 0.3 * min(1.0, size / 4.0) + 0.05 if relief is None else relief
        a = dem.data.astype(np.float64)
        a = np.where(np.isfinite(a), a, np.nanmedian(a))
        # the central square-ish window with the section's aspect
        rr, cc = a.shape
        aspect = bw / bh
        wc = min(cc, int(rr * aspect))
        wr = min(rr, int(wc / aspect))
        r0, c0 = (rr - wr) // 2, (cc - wc) // 2
        win = a[r0 : r0 + wr, c0 : c0 + wc]
        win = (win - np.median(win)) / max(np.ptp(win), 1e-9) * relief
        # raster rows run north to south: row 0 is the far-y edge of the box
        fx = (xs - box[0]) / bw * (wc - 1)
        fy = (box[3] - ys) / bh * (wr - 1)
        inside = ((xs >= box[0]) & (xs <= box[2]))[None, :] & ((ys >= box[1]) & (ys <= box[3]))[
            :, None
        ]
        coarse = ndimage.map_coordinates(
            ndimage.spline_filter(win, 3),
            np.meshgrid(np.clip(fy, 0, wr - 1), np.clip(fx, 0, wc - 1), indexing="ij"),
            order=3,
            prefilter=False,
        )
        # taper to the flat stripes over 0.1 of the shaped size
        tx = np.clip(np.minimum(xs - box[0], box[2] - xs) / (0.1 * size), 0, 1)
        ty = np.clip(np.minimum(ys - box[1], box[3] - ys) / (0.1 * size), 0, 1)
        taper = (tx[None, :] * ty[:, None]) * inside
        t.height += (coarse * taper).astype(np.float32)
        # the operator puts the site where the shape is flattest
        best, best_r = None, np.inf
        for _ in range(40):
            s1 = _random_site(rng, box, min(1.5, 0.35 * size), sites, prefer=site_box)
            if s1 is None:
                continue
            w = _window(t, s1.cx, s1.cy, max(s1.a, s1.b) + 0.15)
            sl, wx, wy = w
            hh = t.height[sl][::4, ::4][s1.rho(wx[:, ::4], wy[::4, :]) < 1.3]
            if hh.size and np.ptp(hh) < best_r:
                best, best_r = s1, float(np.ptp(hh))
        if best is not None:
            sites.append(best)
        _scatter_craters(t, rng, box, 15.0, 0.02, min(0.4, 0.25 * size), sites)
        _scatter_stones(t, rng, box, 4.0, sites)
    for placed in sites:
        flatten_site(t, placed)
    # sand grains: a fraction of a millimetre of roughness everywhere
    t.height += (0.0002 * _noise(rng, shape, 0.8)).astype(np.float32)
    t.landing_sites = sites
    t.radiance = bake_radiance(t, lamps)
    return t
