"""Heightfield ray caster (numba) and the Bayer sensor model of the simulated cameras.

The terrain is a bilinear heightfield: ``height[i, j]`` is the surface height at
(x0 + j res, y0 + i res) and the surface between samples is the bilinear patch. A ray is
marched through a grid of per-block maxima (blocks of ``BLOCK`` cells), skipping blocks it
passes above, stepping half a cell inside the others and bisecting the first sign change of
ray height minus surface height to 1e-6 of a cell, so hits are exact to far below a pixel.

Pixels follow OpenCV: pixel centres at integer coordinates, ``K`` and ``dist`` (k1 k2 p1 p2
k3) as ``cv2.projectPoints``; a pixel's ray is found by inverting the distortion with
fixed-point iterations (OpenCV's scheme, run to convergence), so a rendered point appears
exactly where ``nodes.lib.calibration.project`` puts it. Each pixel averages ``ss x ss``
sub-pixel rays (box filter of the pixel area), which with the band-limited radiance of the
terrain keeps the images free of aliasing.

Shading is view-independent (Lambertian lamps with cast shadows, see ``sim.terrain``), so it
is baked into a radiance grid once and each ray only looks it up.
"""

from __future__ import annotations

import functools
import math

import numba as nb
import numpy as np

from nodes.lib.rays import slab

BLOCK = 16


def block_max(height: np.ndarray, block: int = BLOCK) -> np.ndarray:
    """Max of each block's bilinear patches: (ceil((rows-1)/b), ceil((cols-1)/b)) float32."""
    r, c = height.shape
    nr, nc = -(-(r - 1) // block), -(-(c - 1) // block)
    pad = np.full((nr * block + 1, nc * block + 1), -np.inf, np.float32)
    pad[:r, :c] = height
    out = np.empty((nr, nc), np.float32)
    core = pad[:-1, :-1].reshape(nr, block, nc, block).max(axis=(1, 3))
    # a block's patches also touch the first sample row/column of the next block
    edge_r = pad[block::block, :-1].reshape(nr, nc, block).max(axis=2)
    edge_c = pad[:-1, block::block].reshape(nr, block, nc).max(axis=1)
    corner = pad[block::block, block::block]
    out[:] = np.maximum(np.maximum(core, edge_r), np.maximum(edge_c, corner))
    return out


@nb.njit(cache=True, inline="always")
def _bilinear(a, x0, y0, inv_res, x, y):
    fx = (x - x0) * inv_res
    fy = (y - y0) * inv_res
    j = int(math.floor(fx))
    i = int(math.floor(fy))
    if i < 0 or j < 0 or i >= a.shape[0] - 1 or j >= a.shape[1] - 1:
        return np.nan
    tx = fx - j
    ty = fy - i
    return (a[i, j] * (1.0 - tx) + a[i, j + 1] * tx) * (1.0 - ty) + (
        a[i + 1, j] * (1.0 - tx) + a[i + 1, j + 1] * tx
    ) * ty


@nb.njit(cache=True)
def _cast(h, bm, x0, y0, res, block, zmax, zmin, ox, oy, oz, dx, dy, dz):
    """Ray parameter t of the first hit of o + t d (d unit, dz < 0) or NaN."""
    if dz >= 0.0:
        return np.nan
    inv = 1.0 / res
    bsize = block * res
    t = (zmax - oz) / dz
    if t < 0.0:
        t = 0.0
    t_end = (zmin - oz) / dz
    # clip the ray to the grid's footprint so rays entering from outside are not lost
    # (the lander camera's slab test: a ray parallel to an axis and outside the grid
    # gets an empty interval)
    ax, bx = slab(ox, dx, x0, x0 + (h.shape[1] - 1) * res)
    ay, by = slab(oy, dy, y0, y0 + (h.shape[0] - 1) * res)
    t = max(t, ax, ay)
    t_end = min(t_end, bx, by)
    if t > t_end:
        return np.nan
    t += 1e-9
    t_end -= 1e-9
    hxy = math.sqrt(dx * dx + dy * dy)
    dt = 0.5 * res / hxy if hxy > 1e-12 else 1e30
    dtz = -2.0 * res / dz
    if dtz < dt:
        dt = dtz
    nbr, nbc = bm.shape
    eps = 1e-9
    while t < t_end:
        px = ox + t * dx
        py = oy + t * dy
        J = int(math.floor((px - x0) / bsize))
        I = int(math.floor((py - y0) / bsize))
        if I < 0 or J < 0 or I >= nbr or J >= nbc:
            return np.nan
        bx = x0 + (J + (1 if dx > 0 else 0)) * bsize
        by = y0 + (I + (1 if dy > 0 else 0)) * bsize
        t_exit = t_end
        if dx != 0.0:
            tx = (bx - ox) / dx
            if tx < t_exit:
                t_exit = tx
        if dy != 0.0:
            ty = (by - oy) / dy
            if ty < t_exit:
                t_exit = ty
        if t_exit <= t:
            t_exit = t + eps
        tz = (bm[I, J] - oz) / dz
        if tz < t_exit:
            ta = t if t > tz else tz
            fa = oz + ta * dz - _bilinear(h, x0, y0, inv, ox + ta * dx, oy + ta * dy)
            if fa <= 0.0:
                return ta
            while ta < t_exit:
                tb = ta + dt
                if tb > t_exit:
                    tb = t_exit
                fb = oz + tb * dz - _bilinear(h, x0, y0, inv, ox + tb * dx, oy + tb * dy)
                if fb <= 0.0:
                    # Illinois regula falsi: f is piecewise quadratic along the ray and the
                    # bracket is under half a cell, so a few steps reach 1e-9 m
                    lo, hi, flo, fhi = ta, tb, fa, fb
                    side = 0
                    for _ in range(30):
                        m = (lo * fhi - hi * flo) / (fhi - flo) if fhi != flo else 0.5 * (lo + hi)
                        fm = oz + m * dz - _bilinear(h, x0, y0, inv, ox + m * dx, oy + m * dy)
                        if fm <= 0.0:
                            hi, fhi = m, fm
                            if side == -1:
                                flo *= 0.5
                            side = -1
                        else:
                            lo, flo = m, fm
                            if side == 1:
                                fhi *= 0.5
                            side = 1
                        if hi - lo < 1e-9 or abs(fm) < 1e-10:
                            break
                    return m
                fa = fb
                if fb != fb:  # left the grid
                    return np.nan
                ta = tb
        t = t_exit + eps
    return np.nan


@nb.njit(cache=True, inline="always")
def _undistort(xd, yd, k1, k2, p1, p2, k3):
    """Normalised undistorted (x, y) whose distortion is (xd, yd), by Newton's method on
    OpenCV's model, and the inverse Jacobian (a, b, d) of the distortion there (symmetric:
    [[a, b], [b, d]]), so nearby points follow to first order."""
    x = xd
    y = yd
    a = 1.0
    b = 0.0
    d = 1.0
    for _ in range(30):
        r2 = x * x + y * y
        rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        D = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
        ex = x * rad + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd
        ey = y * rad + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd
        ja = rad + 2.0 * D * x * x + 2.0 * p1 * y + 6.0 * p2 * x
        jb = 2.0 * D * x * y + 2.0 * p1 * x + 2.0 * p2 * y
        jd = rad + 2.0 * D * y * y + 6.0 * p1 * y + 2.0 * p2 * x
        det = ja * jd - jb * jb
        a = jd / det
        b = -jb / det
        d = ja / det
        sx = a * ex + b * ey
        sy = b * ex + d * ey
        x -= sx
        y -= sy
        if abs(sx) < 1e-15 and abs(sy) < 1e-15:
            break
    return x, y, a, b, d


@nb.njit(cache=True, inline="always")
def _ray(xn, yn, R):
    rx = R[0, 0] * xn + R[1, 0] * yn + R[2, 0]
    ry = R[0, 1] * xn + R[1, 1] * yn + R[2, 1]
    rz = R[0, 2] * xn + R[1, 2] * yn + R[2, 2]
    norm = math.sqrt(rx * rx + ry * ry + rz * rz)
    return rx / norm, ry / norm, rz / norm, norm


@nb.njit(cache=True, inline="always")
def _pixel_ray(pu, pv, fx, fy, cx, cy, skew, k1, k2, p1, p2, k3, R):
    """Unit bin-frame ray (rx, ry, rz) through pixel (pu, pv), and the norm of the
    camera-frame ray (xn, yn, 1) it came from (z-depth = t / norm)."""
    yd = (pv - cy) / fy
    xd = (pu - cx - skew * yd) / fx
    xn, yn, _, _, _ = _undistort(xd, yd, k1, k2, p1, p2, k3)
    # bin-frame ray: R^T (xn, yn, 1)
    return _ray(xn, yn, R)


@nb.njit(cache=True)
def _cast_pixels(h, bm, x0, y0, res, block, zmax, zmin, K, dist, R, C, uv):
    out = np.full((uv.shape[0], 3), np.nan)
    for k in range(uv.shape[0]):
        rx, ry, rz, norm = _pixel_ray(
            uv[k, 0],
            uv[k, 1],
            K[0, 0],
            K[1, 1],
            K[0, 2],
            K[1, 2],
            K[0, 1],
            dist[0],
            dist[1],
            dist[2],
            dist[3],
            dist[4],
            R,
        )
        t = _cast(h, bm, x0, y0, res, block, zmax, zmin, C[0], C[1], C[2], rx, ry, rz)
        out[k, 0] = C[0] + t * rx
        out[k, 1] = C[1] + t * ry
        out[k, 2] = C[2] + t * rz
    return out


@nb.njit(cache=True, parallel=True)
def _render(
    h, bm, rad, x0, y0, res, block, zmax, zmin, K, dist, R, C, width, height, ss, want_depth
):
    """(height, width) mean radiance over ss x ss sub-pixel rays, or z-depth if want_depth."""
    out = np.full((height, width), np.nan, np.float32)
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    inv = 1.0 / res
    for v in nb.prange(height):
        for u in range(width):
            acc = 0.0
            n = 0
            # undistort the pixel centre exactly; its sub-pixel rays follow by the inverse
            # Jacobian (second-order error ~1e-9 of the normalised plane, 1e-6 px)
            ydc = (v - cy) / fy
            xdc = (u - cx - skew * ydc) / fx
            xc, yc, ja, jb, jd = _undistort(xdc, ydc, k1, k2, p1, p2, k3)
            for sv in range(ss):
                for su in range(ss):
                    ddy = ((sv + 0.5) / ss - 0.5) / fy
                    ddx = ((su + 0.5) / ss - 0.5 - skew * ddy) / fx
                    rx, ry, rz, norm = _ray(xc + ja * ddx + jb * ddy, yc + jb * ddx + jd * ddy, R)
                    t = _cast(h, bm, x0, y0, res, block, zmax, zmin, C[0], C[1], C[2], rx, ry, rz)
                    if t == t:
                        if want_depth:
                            acc += t / norm  # z-depth: the camera-frame z of the point
                        else:
                            acc += _bilinear(rad, x0, y0, inv, C[0] + t * rx, C[1] + t * ry)
                        n += 1
            if n == ss * ss:
                out[v, u] = acc / n
            elif n > 0 and not want_depth:
                out[v, u] = acc / n
    return out


class HeightfieldCaster:
    """Ray caster over a bilinear heightfield grid (see the module docstring).

    height: (rows, cols) float32 metres, sample (i, j) at (x0 + j res, y0 + i res);
    radiance: same shape, the baked view-independent radiance (or None for depth only).
    """

    def __init__(
        self,
        height: np.ndarray,
        x0: float,
        y0: float,
        res: float,
        radiance: np.ndarray | None = None,
        block: int = BLOCK,
    ):
        h = np.ascontiguousarray(height, dtype=np.float32)
        if h.ndim != 2 or min(h.shape) < 2 or not np.all(np.isfinite(h)):
            raise ValueError(f"height must be a finite 2-D grid, got shape {h.shape}")
        if res <= 0:
            raise ValueError(f"res must be positive, got {res}")
        if radiance is not None and radiance.shape != h.shape:
            raise ValueError(f"radiance shape {radiance.shape} != height shape {h.shape}")
        self.h, self.x0, self.y0, self.res, self.block = h, float(x0), float(y0), float(res), block
        self.bm = block_max(h, block)
        self.zmax = float(h.max()) + 1e-6
        self.zmin = float(h.min()) - 1e-6
        self.rad = (
            np.ascontiguousarray(radiance, dtype=np.float32)
            if radiance is not None
            else np.zeros((2, 2), np.float32)
        )

    def _run(self, K, dist, R, C, width, height, ss, depth):
        K = np.asarray(K, np.float64)
        dist = np.zeros(5) if dist is None else np.asarray(dist, np.float64).ravel()
        if K.shape != (3, 3) or dist.shape[0] < 5 or width <= 0 or height <= 0:
            raise ValueError("K must be 3x3, dist 5 coefficients, width and height positive")
        return _render(
            self.h,
            self.bm,
            self.rad,
            self.x0,
            self.y0,
            self.res,
            self.block,
            self.zmax,
            self.zmin,
            K,
            dist[:5].copy(),
            np.asarray(R, np.float64),
            np.asarray(C, np.float64).ravel(),
            int(width),
            int(height),
            int(ss),
            depth,
        )

    def radiance_image(self, K, dist, R, C, width, height, ss: int = 2) -> np.ndarray:
        """(height, width) float32 radiance, each pixel the mean of ss x ss sub-rays."""
        return self._run(K, dist, R, C, width, height, ss, False)

    def depth_image(self, K, dist, R, C, width, height) -> np.ndarray:
        """(height, width) float32 z-depth in metres at pixel centres, NaN on a miss."""
        return self._run(K, dist, R, C, width, height, 1, True)

    def cast_pixels(self, K, dist, R, C, uv) -> np.ndarray:
        """Bin-frame surface points (N, 3) seen at pixels ``uv`` (N, 2), by the renderer's
        own pixel-to-ray code (NaN rows on a miss)."""
        return _cast_pixels(
            self.h,
            self.bm,
            self.x0,
            self.y0,
            self.res,
            self.block,
            self.zmax,
            self.zmin,
            np.asarray(K, np.float64),
            np.asarray(dist, np.float64).ravel()[:5].copy(),
            np.asarray(R, np.float64),
            np.asarray(C, np.float64).ravel(),
            np.asarray(uv, np.float64).reshape(-1, 2),
        )

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Ray parameters (N,) of the first hits of origins + t dirs (dirs normalised here)."""
        o = np.asarray(origins, np.float64).reshape(-1, 3)
        d = np.asarray(dirs, np.float64).reshape(-1, 3)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        return _cast_many(
            self.h, self.bm, self.x0, self.y0, self.res, self.block, self.zmax, self.zmin, o, d
        )


@nb.njit(cache=True, parallel=True)
def _cast_many(h, bm, x0, y0, res, block, zmax, zmin, o, d):
    out = np.empty(o.shape[0])
    for k in nb.prange(o.shape[0]):
        out[k] = _cast(
            h,
            bm,
            x0,
            y0,
            res,
            block,
            zmax,
            zmin,
            o[k, 0],
            o[k, 1],
            o[k, 2],
            d[k, 0],
            d[k, 1],
            d[k, 2],
        )
    return out


@functools.lru_cache(maxsize=16)
def _response_map(H, W, K, vignetting, rggb):
    """Vignetting (cos^4 and a radial lens fall-off) times the Bayer channel responses."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    x = (u - K[2]) / K[0]
    y = (v - K[5]) / K[4]
    r2 = x * x + y * y
    rmax2 = ((W / 2) / K[0]) ** 2 + ((H / 2) / K[4]) ** 2
    m = (1.0 / (1.0 + r2) ** 2) * (1.0 - vignetting * r2 / rmax2)
    r, g1, g2, b = rggb
    m[0::2, 0::2] *= r
    m[0::2, 1::2] *= g1
    m[1::2, 0::2] *= g2
    m[1::2, 1::2] *= b
    m = m.astype(np.float32)
    m.setflags(write=False)  # shared between frames through the cache
    return m


def sensor_image(
    radiance: np.ndarray,
    K: np.ndarray,
    sensor,
    rng: np.random.Generator,
    exposure_us: float | None = None,
    gain: float | None = None,
) -> np.ndarray:
    """Bayer RGGB uint8 mosaic from a radiance image (H, W) float32 (NaN = black).

    Electrons = radiance x exposure x vignetting x channel response; shot noise (Poisson,
    normal approximation), read noise, gain, black level, 8-bit quantisation. Radiance 1.0
    fills the well at 8000 us and gain 1 on the optical axis.
    """
    H, W = radiance.shape
    if H % 2 or W % 2:
        raise ValueError(f"a Bayer sensor needs even sides, got {radiance.shape}")
    exp = sensor.exposure_us if exposure_us is None else exposure_us
    g = sensor.gain if gain is None else gain
    e = np.nan_to_num(radiance, nan=0.0)
    e *= _response_map(
        H, W, tuple(np.asarray(K, float).ravel()), sensor.vignetting, tuple(sensor.rggb)
    ) * np.float32(exp / 8000.0 * sensor.full_well_e)
    e = np.minimum(e, sensor.full_well_e)
    e = e + rng.standard_normal(e.shape, np.float32) * np.sqrt(e + sensor.read_noise_e**2)
    dn = e * g * (255.0 / sensor.full_well_e) + sensor.black_level_dn
    return np.clip(np.rint(dn), 0, 255).astype(np.uint8)
