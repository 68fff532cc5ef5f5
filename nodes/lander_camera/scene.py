"""The scene of the lander camera: the tile index as prioritised multi-resolution layers.

Frame (the lander's "lunar frame" here): x, y are the easting and northing of the tiles'
projected CRS in metres, z is up, in metres above the plane tangent to the reference sphere
(``radius_m`` of the index) under the landing site. A sample of height h at distance r from
the site gets z = h - r^2 / (2 R) (the sphere's drop). The approximation: distances in the
projected CRS are taken as distances on the sphere, and the horizontal displacement of
points by their height (h r / R) is ignored; at r = 20 km that is < 25 m for 2 km of
relief, and < 1 mm of height error from the drop formula itself (r^4 / 8R^3).

Tiles of equal priority are mosaicked into one layer (a grid at one resolution); nodata in
a layer is filled from the layers under it, so every layer is complete inside its sample
rectangle and the higher priority layer is all the camera sees there.

Per layer, in flat arrays for the numba kernel:
- heights, a vertex-centred pyramid: level L sample k sits on level 0 sample k 2^L and is
  the [1 2 1]/4 binomial of level L-1 (a band-limited surface for distant pixels);
- per level of detail L, a max pyramid over the bilinear patches of level L (cells of
  levels L..K): the exact upper bound of the surface a ray meets at that level of detail
  (empty-space skipping);
- the lit fraction of the sun (``horizon.lit_fraction``), pyramided like the heights.
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit, prange

from nodes.lib.geotiff import read_raster
from nodes.lib.jsondoc import read_document

from .horizon import lit_fraction


class SceneError(ValueError):
    """A tile index or tile is missing or malformed; the message names it."""


@dataclass
class Layer:
    name: str
    priority: int
    res: float  # metres per sample
    x0: float  # x of sample (0, 0), the centre of the first cell
    y0: float  # y of sample (0, 0)
    height: np.ndarray  # (rows, cols) float32, metres (z of the frame once curved)

    @property
    def box(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) of the sample centres: where the layer is defined."""
        r, c = self.height.shape
        return (self.x0, self.x0 + (c - 1) * self.res, self.y0 - (r - 1) * self.res, self.y0)


@njit(cache=True, parallel=True)
def _bilinear_many(h, x0, y0, res, x, y, out):
    rows, cols = h.shape
    inv = 1.0 / res
    for k in prange(x.shape[0]):
        u = (x[k] - x0) * inv
        v = (y0 - y[k]) * inv
        if not (u >= 0.0 and v >= 0.0 and u <= cols - 1 and v <= rows - 1):
            out[k] = np.nan
            continue
        j = min(int(u), cols - 2)
        i = min(int(v), rows - 2)
        a = u - j
        b = v - i
        out[k] = (h[i, j] * (1 - a) + h[i, j + 1] * a) * (1 - b) + (
            h[i + 1, j] * (1 - a) + h[i + 1, j + 1] * a
        ) * b


def sample_bilinear(
    height: np.ndarray, x0: float, y0: float, res: float, x: np.ndarray, y: np.ndarray
) -> np.ndarray:
    """Bilinear heights (float32) at world (x, y) (any shape), NaN outside the samples.

    height: (rows, cols) with sample (0, 0) at (x0, y0), north up, ``res`` metres apart.
    """
    x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
    shp = x.shape
    out = np.empty(x.size, np.float32)
    h = np.ascontiguousarray(height, dtype=np.float32)
    if min(h.shape) < 2:
        raise ValueError(f"a layer needs at least 2x2 samples, got {h.shape}")
    _bilinear_many(
        h,
        float(x0),
        float(y0),
        float(res),
        np.ascontiguousarray(x).ravel(),
        np.ascontiguousarray(y).ravel(),
        out,
    )
    return out.reshape(shp)


def composite_height(layers: list[Layer], x, y) -> np.ndarray:
    """Bilinear z at (x, y) of the first of ``layers`` (highest priority first) defined there."""
    x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
    out = np.full(x.shape, np.nan, np.float32)
    for L in layers:
        need = ~np.isfinite(out)
        if not need.any():
            break
        out[need] = sample_bilinear(L.height, L.x0, L.y0, L.res, x[need], y[need])
    return out


def load_index(path: str | os.PathLike) -> dict:
    """Read and check ``tiles/index.json`` (format in nodes/README.md)."""
    path = Path(path)
    doc = read_document(path, "tile index", SceneError)
    for key in ("tiles", "site"):
        if key not in doc:
            raise SceneError(f"{path}: missing key {key!r}")
    if not isinstance(doc["tiles"], list) or not doc["tiles"]:
        raise SceneError(f"{path}: 'tiles' must be a non-empty list")
    for i, t in enumerate(doc["tiles"]):
        for key in ("path", "priority"):
            if key not in t:
                raise SceneError(f"{path}: tiles[{i}] misses {key!r}")
    for key in ("x", "y"):
        if key not in doc["site"]:
            raise SceneError(f"{path}: site misses {key!r}")
    doc.setdefault("radius_m", 1737400.0)
    doc["_dir"] = str(path.parent)
    return doc


def _mosaic(name: str, priority: int, rasters: list) -> Layer:
    res = rasters[0].res
    for r in rasters:
        if abs(r.res - res) > 1e-6 * res:
            raise SceneError(
                f"tiles of priority {priority} have different resolutions "
                f"({res} and {r.res} m); give them different priorities"
            )
    xmin = min(r.x0 for r in rasters)
    ytop = max(r.y_top for r in rasters)
    xmax = max(r.bounds[2] for r in rasters)
    ymin = min(r.bounds[1] for r in rasters)
    if len(rasters) == 1:
        a = rasters[0].data
    else:
        cols = int(round((xmax - xmin) / res))
        rows = int(round((ytop - ymin) / res))
        a = np.full((rows, cols), np.nan, np.float32)
        for r in rasters:
            c0 = (r.x0 - xmin) / res
            r0 = (ytop - r.y_top) / res
            if abs(c0 - round(c0)) > 1e-3 or abs(r0 - round(r0)) > 1e-3:
                raise SceneError(
                    f"tiles of priority {priority} are not on one grid "
                    f"(offset {c0:.4f}, {r0:.4f} cells)"
                )
            c0, r0 = int(round(c0)), int(round(r0))
            blk = a[r0 : r0 + r.data.shape[0], c0 : c0 + r.data.shape[1]]
            np.copyto(blk, r.data, where=np.isfinite(r.data))
    return Layer(
        name,
        priority,
        float(res),
        xmin + 0.5 * res,
        ytop - 0.5 * res,
        np.ascontiguousarray(a, dtype=np.float32),
    )


def load_layers(index: dict) -> list[Layer]:
    """Read the tiles of ``index`` into layers, ascending priority, nodata filled."""
    groups: dict[int, list] = {}
    names: dict[int, list] = {}
    for t in index["tiles"]:
        p = Path(t["path"])
        if not p.is_absolute():
            p = Path(index["_dir"]) / p
        r = read_raster(p, scale=float(t.get("scale", 1.0)))
        groups.setdefault(int(t["priority"]), []).append(r)
        names.setdefault(int(t["priority"]), []).append(t.get("name", p.stem))
    layers: list[Layer] = []
    for prio in sorted(groups):
        layer = _mosaic("+".join(names[prio]), prio, groups.pop(prio))
        bad = ~np.isfinite(layer.height)
        if bad.any():
            rr, cc = np.nonzero(bad)
            x = layer.x0 + cc * layer.res
            y = layer.y0 - rr * layer.res
            layer.height[rr, cc] = composite_height(layers[::-1], x, y)
            bad = ~np.isfinite(layer.height)
            if bad.all():
                raise SceneError(f"layer {layer.name!r} (priority {prio}) has no valid height")
            if bad.any():  # nothing under it: nearest valid sample
                from scipy.ndimage import distance_transform_edt

                idx = distance_transform_edt(bad, return_distances=False, return_indices=True)
                layer.height[:] = layer.height[idx[0], idx[1]]
        layers.append(layer)
    return layers


def apply_curvature(layers: list[Layer], site_xy: tuple[float, float], radius_m: float) -> None:
    """z = h - r^2 / 2R in place, r the distance from the site (see the module docstring)."""
    for L in layers:
        rows, cols = L.height.shape
        dx2 = ((L.x0 + np.arange(cols) * L.res - site_xy[0]) ** 2).astype(np.float64)
        for r0 in range(0, rows, 1024):
            y = L.y0 - np.arange(r0, min(rows, r0 + 1024)) * L.res
            drop = (dx2[None, :] + ((y - site_xy[1]) ** 2)[:, None]) / (2.0 * radius_m)
            L.height[r0 : r0 + len(y)] -= drop.astype(np.float32)


# ---- pyramids ---------------------------------------------------------------------------


@njit(cache=True, parallel=True)
def _down_vertex(src, dst):
    n_r, n_c = src.shape
    m_r, m_c = dst.shape
    for i in prange(m_r):
        r0 = min(max(2 * i - 1, 0), n_r - 1)
        r1 = min(2 * i, n_r - 1)
        r2 = min(2 * i + 1, n_r - 1)
        for j in range(m_c):
            c0 = min(max(2 * j - 1, 0), n_c - 1)
            c1 = min(2 * j, n_c - 1)
            c2 = min(2 * j + 1, n_c - 1)
            a = src[r0, c0] + 2.0 * src[r0, c1] + src[r0, c2]
            b = src[r1, c0] + 2.0 * src[r1, c1] + src[r1, c2]
            c = src[r2, c0] + 2.0 * src[r2, c1] + src[r2, c2]
            dst[i, j] = (a + 2.0 * b + c) / 16.0


@njit(cache=True, parallel=True)
def _max_patches(h, dst):
    m_r, m_c = dst.shape
    for i in prange(m_r):
        for j in range(m_c):
            dst[i, j] = max(max(h[i, j], h[i, j + 1]), max(h[i + 1, j], h[i + 1, j + 1]))


@njit(cache=True, parallel=True)
def _max_down(src, dst):
    n_r, n_c = src.shape
    m_r, m_c = dst.shape
    for i in prange(m_r):
        r1 = min(2 * i + 1, n_r - 1)
        for j in range(m_c):
            c1 = min(2 * j + 1, n_c - 1)
            dst[i, j] = max(
                max(src[2 * i, 2 * j], src[2 * i, c1]), max(src[r1, 2 * j], src[r1, c1])
            )


@njit(cache=True, parallel=True)
def _vertex_gradients(h, out):
    """Central differences of the heights h (rows, cols) at every sample, one-sided at the
    border, in metres per sample spacing: out[i, j] = (dh/dcol, dh/drow), shape (rows, cols, 2)
    (what the shading interpolates between a patch's corners; 0 along an axis of one sample)."""
    n_r, n_c = h.shape
    for i in prange(n_r):
        im = max(i - 1, 0)
        ip = min(i + 1, n_r - 1)
        for j in range(n_c):
            jm = max(j - 1, 0)
            jp = min(j + 1, n_c - 1)
            out[i, j, 0] = (h[i, jp] - h[i, jm]) / (jp - jm) if jp > jm else 0.0
            out[i, j, 1] = (h[ip, j] - h[im, j]) / (ip - im) if ip > im else 0.0


def _level_shapes(rows: int, cols: int) -> list[tuple[int, int]]:
    """Sample shapes of the height levels; the patch (cell) shape of level L is shape - 1."""
    shapes = [(rows, cols)]
    while max(shapes[-1]) > 2:
        r, c = shapes[-1]
        shapes.append(((r - 1 + 1) // 2 + 1 if r > 2 else r, (c - 1 + 1) // 2 + 1 if c > 2 else c))
    return shapes


@dataclass
class Scene:
    """Prioritised layers packed for the ray caster (index 0 = highest priority)."""

    layers: list[Layer]
    site: dict
    radius_m: float
    crs: str
    sun_az_deg: float
    sun_el_deg: float
    hflat: np.ndarray = field(repr=False)  # height pyramids, float32
    lflat: np.ndarray = field(repr=False)  # lit-fraction pyramids, float32
    mflat: np.ndarray = field(repr=False)  # max pyramids per level of detail, float32
    gflat: np.ndarray = field(repr=False)  # (dh/dcol, dh/drow) per sample of hflat, float32
    hoff: np.ndarray = field(repr=False)  # (n_layers, n_levels) int64 offsets into hflat/lflat
    hshape: np.ndarray = field(repr=False)  # (n_layers, n_levels, 2) rows, cols of samples
    moff: np.ndarray = field(repr=False)  # (n_layers, lod, level) offsets into mflat
    nlev: np.ndarray = field(repr=False)  # (n_layers,) levels per layer
    lp: np.ndarray = field(repr=False)  # (n_layers, 9) x0 y0 res xmin xmax ymin ymax zmin zmax
    curvature: bool = True

    @property
    def sun_vector(self) -> np.ndarray:
        """Unit vector toward the sun in the scene frame (x east, y north, z up)."""
        az, el = math.radians(self.sun_az_deg), math.radians(self.sun_el_deg)
        return np.array([math.cos(el) * math.sin(az), math.cos(el) * math.cos(az), math.sin(el)])

    def level_view(self, flat: np.ndarray, layer: int, level: int) -> np.ndarray:
        r, c = self.hshape[layer, level]
        o = self.hoff[layer, level]
        return flat[o : o + r * c].reshape(r, c)

    def height(self, x, y) -> np.ndarray:
        """Composite z of the finest surface (level 0 of the highest-priority layer) at (x, y)."""
        return composite_height(self.layers, x, y)

    def layer_at(self, x: float, y: float) -> int:
        """Index (into ``layers``) of the layer the camera sees at (x, y), -1 outside all."""
        for i, L in enumerate(self.layers):
            xmin, xmax, ymin, ymax = L.box
            if xmin <= x <= xmax and ymin <= y <= ymax:
                return i
        return -1

    @functools.cached_property
    def site_frame(self):
        """The ``frames.SiteFrame`` between this scene (site_enu) and the Moon's body-fixed
        frame (raises ``frames.FrameError`` if the tile set cannot place it)."""
        from .frames import site_frame

        return site_frame(self.site, self.crs, self.radius_m)

    @property
    def nbytes(self) -> int:
        return self.hflat.nbytes + self.lflat.nbytes + self.mflat.nbytes + self.gflat.nbytes


def build_scene(
    layers: list[Layer],
    site: dict,
    radius_m: float,
    sun_az_deg: float,
    sun_el_deg: float,
    curvature: bool = True,
    crs: str = "",
) -> Scene:
    """Pack ``layers`` (any order; consumed) into a ``Scene`` with pyramids and shadows.

    site: {"x", "y", ...} in the layers' CRS, the tangent point of the frame.
    sun_az_deg clockwise from north, sun_el_deg above the horizon at the site.
    """
    if not layers:
        raise SceneError("no layers")
    if not (0.0 < sun_el_deg < 90.0):
        raise SceneError(f"sun elevation must be in (0, 90) deg, got {sun_el_deg}")
    layers = sorted(layers, key=lambda L: L.priority)  # ascending for the shadows
    if curvature:
        apply_curvature(layers, (float(site["x"]), float(site["y"])), float(radius_m))
    n = len(layers)
    shapes = [_level_shapes(*L.height.shape) for L in layers]
    nmax = max(len(s) for s in shapes)
    hoff = np.zeros((n, nmax), np.int64)
    moff = np.zeros((n, nmax, nmax), np.int64)
    hshape = np.ones((n, nmax, 2), np.int64)
    hs = ms = 0
    for i, s in enumerate(shapes):
        for k, (r, c) in enumerate(s):
            hoff[i, k] = hs
            hshape[i, k] = (r, c)
            hs += r * c
        for lod in range(len(s)):
            for k in range(lod, len(s)):
                r, c = s[k]
                moff[i, lod, k] = ms
                ms += max(r - 1, 1) * max(c - 1, 1)
    hflat = np.empty(hs, np.float32)
    lflat = np.empty(hs, np.float32)
    mflat = np.empty(ms, np.float32)
    gflat = np.empty(2 * hs, np.float32)

    def view(flat, off, i, k, shape):
        r, c = shape
        return flat[off[i, k] : off[i, k] + r * c].reshape(r, c)

    lp = np.zeros((n, 9))
    for i, L in enumerate(layers):
        h0 = view(hflat, hoff, i, 0, shapes[i][0])
        h0[:] = L.height
        L.height = h0  # the layer now looks into the flat array
        for k in range(1, len(shapes[i])):
            _down_vertex(
                view(hflat, hoff, i, k - 1, shapes[i][k - 1]), view(hflat, hoff, i, k, shapes[i][k])
            )
        for k, (r, c) in enumerate(shapes[i]):
            _vertex_gradients(
                view(hflat, hoff, i, k, (r, c)),
                gflat[2 * hoff[i, k] : 2 * (hoff[i, k] + r * c)].reshape(r, c, 2),
            )
        # per level of detail L, the max pyramid of its bilinear patches (levels L..K)
        for lod, (r, c) in enumerate(shapes[i]):
            hL = view(hflat, hoff, i, lod, (r, c))
            prev = view(mflat, moff[:, lod], i, lod, (max(r - 1, 1), max(c - 1, 1)))
            if r > 1 and c > 1:
                _max_patches(hL, prev)
            else:
                prev[:] = hL.max()
            for k in range(lod + 1, len(shapes[i])):
                rk, ck = shapes[i][k]
                cur = view(mflat, moff[:, lod], i, k, (max(rk - 1, 1), max(ck - 1, 1)))
                _max_down(prev, cur)
                prev = cur
        xmin, xmax, ymin, ymax = L.box
        lp[i] = (L.x0, L.y0, L.res, xmin, xmax, ymin, ymax, float(h0.min()), float(h0.max()))
    # highest priority first for the ray caster
    order = list(range(n))[::-1]
    layers = [layers[i] for i in order]
    scene = Scene(
        layers,
        dict(site),
        float(radius_m),
        crs,
        float(sun_az_deg),
        float(sun_el_deg),
        hflat,
        lflat,
        mflat,
        gflat,
        hoff[order].copy(),
        hshape[order].copy(),
        moff[order].copy(),
        np.array([len(shapes[i]) for i in order], np.int64),
        lp[order].copy(),
        curvature,
    )
    _light(scene)
    return scene


def _light(scene: Scene) -> None:
    """Fill ``scene.lflat``, the lit-fraction pyramids of every layer for the scene's sun;
    the terrain of the lower layers beyond a layer enters its shadows as far field."""
    layers = scene.layers  # highest priority first
    el = scene.sun_el_deg
    for i in range(len(layers) - 1, -1, -1):  # the lower layers lit first
        L = layers[i]
        lower = layers[i + 1 :]
        h0 = L.height
        far_step = lower[0].res if lower else None
        zmax_all = max(float(M.height.max()) for M in layers[i:])
        el_lo = max(math.radians(el) - math.radians(0.267), math.radians(0.05))
        far_max = (zmax_all - float(h0.min())) / math.tan(el_lo) if lower else 0.0
        detail = L.name.endswith("+detail") and lower
        if detail:
            # procedural detail (detail.py): its own relief casts shadows over a few tens of
            # source cells; what lies farther is in the source layer's shadows already
            far_max = min(far_max, 64 * lower[0].res)

        def far_sampler(x, y, lower=lower):
            return composite_height(lower, x, y)

        lit = lit_fraction(
            h0,
            L.res,
            scene.sun_az_deg,
            el,
            far_sampler if lower else None,
            far_step,
            far_max,
            origin=(L.x0, L.y0),
        )
        if detail:
            src = lower[0]
            xs = L.x0 + np.arange(h0.shape[1]) * L.res
            ys = L.y0 - np.arange(h0.shape[0]) * L.res
            X, Y = np.meshgrid(xs, ys)
            np.minimum(
                lit,
                sample_bilinear(
                    scene.level_view(scene.lflat, i + 1, 0), src.x0, src.y0, src.res, X, Y
                ),
                out=lit,
            )
        scene.level_view(scene.lflat, i, 0)[:] = lit
        del lit
        for k in range(1, int(scene.nlev[i])):
            _down_vertex(
                scene.level_view(scene.lflat, i, k - 1), scene.level_view(scene.lflat, i, k)
            )


def relight(scene: Scene, sun_az_deg: float, sun_el_deg: float) -> Scene:
    """The scene under another sun: the same layers and pyramids (shared, not copied), new
    shadow maps (sun_az_deg clockwise from grid north, sun_el_deg above the tangent plane)."""
    import dataclasses

    if not (0.0 < sun_el_deg < 90.0):
        raise SceneError(f"sun elevation must be in (0, 90) deg, got {sun_el_deg}")
    new = dataclasses.replace(
        scene,
        sun_az_deg=float(sun_az_deg) % 360.0,
        sun_el_deg=float(sun_el_deg),
        lflat=np.empty_like(scene.lflat),
    )
    _light(new)
    return new


def site_facing_azimuth(index_path: str | os.PathLike) -> float:
    """Sun azimuth (degrees from +y, clockwise towards +x) that faces the landing site's slope.

    At the pole the sun stands 1-2 degrees high, less than a typical regional slope: a site
    sloping away from the sun lies in its own shadow. Real polar sites are chosen on
    sun-facing slopes, so a descent can ask for the azimuth the site's best-fit plane faces
    (its downhill direction). The plane is fitted to the highest-priority tile.
    """
    index = load_index(index_path)
    top = max(index["tiles"], key=lambda t: int(t["priority"]))
    p = Path(top["path"])
    if not p.is_absolute():
        p = Path(index["_dir"]) / p
    r = read_raster(p, scale=float(top.get("scale", 1.0)))
    step = max(1, max(r.data.shape) // 400)
    z = r.data[::step, ::step]
    xs, ys = r.cell_centres()
    X, Y = np.meshgrid(xs[::step], ys[::step])
    ok = np.isfinite(z)
    if ok.sum() < 3:
        raise SceneError(f"{p}: too few heights to fit the site's plane")
    A = np.column_stack([X[ok], Y[ok], np.ones(ok.sum())])
    (gx, gy, _), *_ = np.linalg.lstsq(A, z[ok].astype(np.float64), rcond=None)
    if math.hypot(gx, gy) < 1e-9:
        return 0.0
    return math.degrees(math.atan2(-gx, -gy)) % 360.0


def load_scene(
    index_path: str | os.PathLike,
    sun_az_deg: float,
    sun_el_deg: float,
    curvature: bool = True,
    max_priority: int | None = None,
    dequantise: bool = False,
    detail: dict | None = None,
    log=None,
) -> Scene:
    """Tile index -> ``Scene`` (layers, pyramids, shadow maps for this sun).

    max_priority: leave out the tiles above it (e.g. 1: the scene without the landing site).
    dequantise: layers whose heights are whole steps (``detail.quantisation_step``) are
    smoothed below their step. detail: ``{"centre": (x, y) | None (the site), "size_m",
    "factor", "seed"}``, a finer layer of procedural detail there (``detail.detail_layer``).
    """
    from . import detail as dt

    index = load_index(index_path)
    if max_priority is not None:
        index["tiles"] = [t for t in index["tiles"] if int(t["priority"]) <= max_priority]
        if not index["tiles"]:
            raise SceneError(f"{index_path}: no tiles of priority <= {max_priority}")
    layers = load_layers(index)
    if dequantise:
        for L in layers:
            q = dt.quantisation_step(L.height)
            if q > 0:
                L.height = dt.dequantise(L.height, q)
                if log is not None:
                    log.info(
                        "layer %s: heights in steps of %g m, smoothed below the step", L.name, q
                    )
    if detail:
        c = detail.get("centre") or (float(index["site"]["x"]), float(index["site"]["y"]))
        src = next(
            (
                L
                for L in layers[::-1]
                if L.box[0] <= c[0] <= L.box[1] and L.box[2] <= c[1] <= L.box[3]
            ),
            None,
        )
        if src is None:
            raise SceneError(f"detail centre {c} is outside the tiles")
        try:
            layers.append(
                dt.detail_layer(
                    src,
                    c,
                    float(detail["size_m"]),
                    int(detail.get("factor", 4)),
                    int(detail.get("seed", 0)),
                    priority=layers[-1].priority + 1,
                )
            )
        except ValueError as e:
            raise SceneError(f"detail: {e}") from None
    return build_scene(
        layers,
        index["site"],
        index["radius_m"],
        sun_az_deg,
        sun_el_deg,
        curvature,
        index.get("crs", ""),
    )
