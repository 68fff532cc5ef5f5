"""Small synthetic scenes for the fusion tests and benchmark (until ``sim.scenario`` lands).

An analytic terrain ``h(x, y)`` (tilted plane, raised-rim craters, bumps), nadir-looking
pinhole cameras on a beam, exact z-depth maps by ray casting the analytic surface, and a
synthetic base lunar DEM (slope + craters + white noise) in a polar IAU_2015 CRS.
Everything is deterministic from ``seed``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nodes.fusion.dem import DemGrid
from nodes.lib.geotiff import Raster


@dataclass
class Terrain:
    """h(x, y) metres: plane + craters (centre x, y, radius, depth) + bumps (x, y, sigma, amp)."""

    z0: float = 0.0
    slope: tuple[float, float] = (0.0, 0.0)
    craters: list[tuple[float, float, float, float]] = field(default_factory=list)
    bumps: list[tuple[float, float, float, float]] = field(default_factory=list)

    @classmethod
    def random(cls, bx: float, by: float, seed: int = 0, n_craters: int = 6, n_bumps: int = 12):
        rng = np.random.default_rng(seed)
        cr = [
            (
                rng.uniform(0, bx),
                rng.uniform(0, by),
                rng.uniform(0.03, 0.15) * min(bx, by),
                rng.uniform(0.005, 0.03),
            )
            for _ in range(n_craters)
        ]
        bu = [
            (
                rng.uniform(0, bx),
                rng.uniform(0, by),
                rng.uniform(0.01, 0.05),
                rng.uniform(-0.01, 0.02),
            )
            for _ in range(n_bumps)
        ]
        return cls(0.0, (0.01, -0.005), cr, bu)

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        h = self.z0 + self.slope[0] * x + self.slope[1] * y
        for cx, cy, r, d in self.craters:
            q = ((x - cx) ** 2 + (y - cy) ** 2) / (r * r)
            # smooth bowl with a raised rim: -d (1 - q) e^{-q}-like, continuous derivatives
            h = h + d * (np.exp(-q * 1.5) * (1.5 * q - 1.0))
        for bx_, by_, s, a in self.bumps:
            h = h + a * np.exp(-((x - bx_) ** 2 + (y - by_) ** 2) / (2 * s * s))
        return h


def nadir_rotation(roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    """R bin -> camera of a downward camera (x_cam = x_bin, y_cam = -y_bin), small angles rad."""
    import cv2

    R0 = np.diag([1.0, -1.0, -1.0])
    dR, _ = cv2.Rodrigues(np.array([roll, pitch, yaw], np.float64))
    return dR @ R0


@dataclass
class View:
    name: str
    K: np.ndarray
    R: np.ndarray
    C: np.ndarray
    width: int
    height: int


def beam_views(
    bin_x: float,
    bin_y: float,
    width: int,
    height: int,
    f: float,
    dist: float,
    overlap_along: float = 0.8,
    overlap_across: float = 0.5,
    n_cams: int | None = None,
    seed: int = 0,
    rot_sigma: float = 0.0,
) -> list[View]:
    """Downward views covering ``bin_x`` x ``bin_y`` m from ``dist`` m with focal ``f`` px.

    The footprint is ``width * dist / f`` along x; stations step by ``(1 - overlap_along)``
    footprints, cameras across by ``(1 - overlap_across)`` footprints. ``rot_sigma`` rad is
    the per-view random rotation error (a beam's small rotational perturbations).
    """
    rng = np.random.default_rng(seed)
    fx, fy = width * dist / f, height * dist / f
    sx, sy = fx * (1 - overlap_along), fy * (1 - overlap_across)
    nx = max(int(np.ceil((bin_x - fx) / sx)) + 1, 1)
    ny = n_cams or max(int(np.ceil((bin_y - fy) / sy)) + 1, 1)
    xs = np.linspace(fx / 2, bin_x - fx / 2, nx) if nx > 1 else np.array([bin_x / 2])
    ys = np.linspace(fy / 2, bin_y - fy / 2, ny) if ny > 1 else np.array([bin_y / 2])
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    out = []
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            R = nadir_rotation(*(rng.normal(0, rot_sigma, 3) if rot_sigma else (0, 0, 0)))
            out.append(View(f"{i}/cam{j}", K, R, np.array([x, y, dist]), width, height))
    return out


def true_depth(terrain: Terrain, view: View, iterations: int = 30) -> np.ndarray:
    """z-depth (h, w) float32 metres of ``terrain`` seen by ``view`` (ray casting)."""
    u, v = np.meshgrid(
        np.arange(view.width, dtype=np.float64), np.arange(view.height, dtype=np.float64)
    )
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(view.K).T
    d = rays @ view.R  # bin-frame direction per unit camera z
    C = view.C
    # fixed point on the camera z: C_z + t d_z = h(C_xy + t d_xy); converges for slopes < 1
    t = np.full(u.shape, C[2] - terrain.z0)
    for _ in range(iterations):
        x = C[0] + t * d[..., 0]
        y = C[1] + t * d[..., 1]
        t_new = (terrain(x, y) - C[2]) / d[..., 2]
        if np.max(np.abs(t_new - t)) < 1e-9:
            t = t_new
            break
        t = t_new
    return t.astype(np.float32)


def corrupt(
    depth: np.ndarray,
    sigma: float,
    outlier_fraction: float,
    seed: int,
    outlier_amp: float = 0.05,
    invalid_fraction: float = 0.0,
) -> np.ndarray:
    """Depth with Gaussian noise (``sigma`` m), uniform outliers (+-``outlier_amp`` m), holes."""
    rng = np.random.default_rng(seed)
    d = depth + rng.normal(0, sigma, depth.shape).astype(np.float32)
    out = rng.random(depth.shape) < outlier_fraction
    d[out] += rng.uniform(-outlier_amp, outlier_amp, int(out.sum())).astype(np.float32)
    if invalid_fraction:
        d[rng.random(depth.shape) < invalid_fraction] = np.nan
    return d


def truth_raster(terrain: Terrain, grid: DemGrid) -> np.ndarray:
    """Terrain heights (rows, cols) float32 at the cell centres of ``grid``."""
    xs, ys = grid.cell_centres()
    X, Y = np.meshgrid(xs, ys)
    return terrain(X, Y).astype(np.float32)


def synthetic_base(
    centre_xy: tuple[float, float],
    size_m: float = 8000.0,
    res: float = 10.0,
    slope_deg: tuple[float, float] = (2.0, 1.0),
    noise_m: float = 1.0,
    n_craters: int = 25,
    seed: int = 0,
    crs: str = "IAU_2015:30135",
) -> Raster:
    """A Kaguya-like base DEM: plane of ``slope_deg`` (x, y), craters, white noise ``noise_m``."""
    rng = np.random.default_rng(seed)
    n = int(round(size_m / res))
    x0 = centre_xy[0] - n * res / 2
    y_top = centre_xy[1] + n * res / 2
    xs = x0 + (np.arange(n) + 0.5) * res
    ys = y_top - (np.arange(n) + 0.5) * res
    X, Y = np.meshgrid(xs - centre_xy[0], ys - centre_xy[1])
    h = np.tan(np.radians(slope_deg[0])) * X + np.tan(np.radians(slope_deg[1])) * Y
    for _ in range(n_craters):
        cx, cy = rng.uniform(-size_m / 2, size_m / 2, 2)
        r = rng.uniform(50, 600)
        q = ((X - cx) ** 2 + (Y - cy) ** 2) / r**2
        h += 0.15 * r * np.exp(-1.5 * q) * (1.5 * q - 1.0)
    h += rng.normal(0, noise_m, h.shape)
    return Raster(h.astype(np.float32), float(x0), float(y_top), float(res), crs)
