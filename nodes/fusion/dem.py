"""The 3 mm DEM of the soil bin: depth maps -> ortho grid -> exact median -> smooth hole fill.

Every depth map (contract in ``nodes/README.md``: pinhole ``K`` with zero distortion, pose
``R`` bin -> camera and centre ``C``, z-depth in metres, NaN invalid) is back-projected to
bin-frame points; the pixel grid is triangulated (two triangles per 2x2 pixel quad) and each
triangle is rasterized into the DEM grid by linear interpolation at the cell *centres*, so one
depth map gives at most one height per cell, taken at the right place (a point splat would
carry the in-cell offset as error on slopes). Triangles that bridge a depth discontinuity
(a 3-D edge longer than ``max_edge_cells`` cells) are skipped: they are occlusions, not
surface. The redundant heights of a cell over all depth maps are fused by their exact median
(even counts: the mean of the two middle values); the spread is the median absolute
deviation (MAD) about that median. Cells that no depth map covers are filled by a membrane
(Laplace) interpolation solved with ``scipy.sparse`` and marked in the ``filled`` layer.

Grid convention (``nodes/geotiff``): north-up raster in the bin frame, cell (row, col) centred
at ``x = x0 + (col + 0.5) res``, ``y = y_top - (row + 0.5) res``; shape ``(rows, cols)`` =
(across track, along track).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from nodes.lib.geotiff import Raster
from nodes.runtime.atomic import replaced_when_complete

# a normal distribution's standard deviation per unit of its median absolute deviation
MAD_TO_SIGMA = 1.4826


class FusionError(ValueError):
    """Bad input to the DEM fusion; the message names what is wrong."""


@dataclass(frozen=True)
class DemGrid:
    """An ortho grid of the bin frame: left edge ``x0``, top edge ``y_top``, cell ``res`` (m)."""

    x0: float
    y_top: float
    res: float
    rows: int
    cols: int

    def __post_init__(self):
        if not (self.res > 0 and self.rows > 0 and self.cols > 0):
            raise FusionError(f"DEM grid needs res > 0 and a positive shape, got {self}")

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    @property
    def size(self) -> int:
        return self.rows * self.cols

    @classmethod
    def from_dict(cls, d: Any) -> DemGrid:
        """From a ``plan.json`` ``dem_grid`` entry.

        Accepts ``{x0, y_top, res, rows, cols}``, or bounds ``{xmin, ymin, xmax, ymax, res}``
        (``resolution`` for ``res``, ``y0`` for the bottom edge ``ymin``).
        """
        if hasattr(d, "_asdict"):  # nodes.lib.scan_plan.DemGrid
            d = d._asdict()
        if not isinstance(d, dict):
            raise FusionError(f"dem_grid must be a mapping, got {type(d).__name__}")
        d = dict[str, Any](d)
        res = d.get("res", d.get("resolution"))
        if res is None:
            raise FusionError(f"dem_grid has no 'res' (or 'resolution'): keys {sorted(d)}")
        res = float(res)
        if "rows" in d and "cols" in d:
            x0 = float(d.get("x0", d.get("xmin", 0.0)))
            if "y_top" in d:
                y_top = float(d["y_top"])
            else:
                y_top = float(d.get("y0", d.get("ymin", 0.0))) + int(d["rows"]) * res
            return cls(x0, y_top, res, int(d["rows"]), int(d["cols"]))
        try:
            xmin, xmax = float(d.get("xmin", d.get("x0"))), float(d["xmax"])
            ymin, ymax = float(d.get("ymin", d.get("y0"))), float(d["ymax"])
        except (KeyError, TypeError) as e:
            raise FusionError(f"dem_grid needs rows/cols or xmin/ymin/xmax/ymax: {e}") from None
        return cls(
            xmin, ymax, res, int(round((ymax - ymin) / res)), int(round((xmax - xmin) / res))
        )

    def raster(self, data: np.ndarray, tags: dict | None = None) -> Raster:
        return Raster(
            np.asarray(data, np.float32), self.x0, self.y_top, self.res, "bin", dict(tags or {})
        )

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """1-D cell-centre x (cols,) and y (rows,) in metres."""
        return (
            self.x0 + (np.arange(self.cols) + 0.5) * self.res,
            self.y_top - (np.arange(self.rows) + 0.5) * self.res,
        )


def backproject(depth: np.ndarray, K: np.ndarray, R: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Bin-frame points (h, w, 3) metres of a z-depth map (h, w) metres, NaN where invalid.

    ``K`` 3x3 pinhole (pixel centres at integer coordinates), ``R`` 3x3 bin -> camera,
    ``C`` (3,) camera centre in the bin frame.
    """
    h, w = depth.shape
    Kinv = np.linalg.inv(K)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ Kinv.T  # camera frame, z = 1
    pts_cam = rays * depth[..., None].astype(np.float64)
    return pts_cam @ R + C  # R^T p + C, row-wise


@njit(cache=True)
def _rasterize(P, x0, y_top, res, r0, c0, out, max_edge):
    """Linear interpolation of the triangulated point grid P (h, w, 3) at cell centres.

    ``out`` (wr, wc) is the window of the grid starting at (r0, c0), NaN-initialised; where
    two triangles of the same depth map land on one cell the higher one (seen from above) wins.
    """
    h, w = P.shape[0], P.shape[1]
    wr, wc = out.shape
    me2 = max_edge * max_edge
    for i in range(h - 1):
        for j in range(w - 1):
            for t in range(2):
                if t == 0:
                    ia, ja, ib, jb, ic, jc = i, j, i, j + 1, i + 1, j + 1
                else:
                    ia, ja, ib, jb, ic, jc = i, j, i + 1, j + 1, i + 1, j
                za, zb, zc = P[ia, ja, 2], P[ib, jb, 2], P[ic, jc, 2]
                if not (np.isfinite(za) and np.isfinite(zb) and np.isfinite(zc)):
                    continue
                # grid coordinates with cell centres at integers
                ca = (P[ia, ja, 0] - x0) / res - 0.5 - c0
                ra = (y_top - P[ia, ja, 1]) / res - 0.5 - r0
                cb = (P[ib, jb, 0] - x0) / res - 0.5 - c0
                rb = (y_top - P[ib, jb, 1]) / res - 0.5 - r0
                cc = (P[ic, jc, 0] - x0) / res - 0.5 - c0
                rc = (y_top - P[ic, jc, 1]) / res - 0.5 - r0
                dza, dzb, dzc = (zb - za) / res, (zc - zb) / res, (za - zc) / res
                if (
                    (cb - ca) ** 2 + (rb - ra) ** 2 + dza * dza > me2
                    or (cc - cb) ** 2 + (rc - rb) ** 2 + dzb * dzb > me2
                    or (ca - cc) ** 2 + (ra - rc) ** 2 + dzc * dzc > me2
                ):
                    continue
                det = (cb - ca) * (rc - ra) - (cc - ca) * (rb - ra)
                if det == 0.0:
                    continue
                cmin = max(int(math.ceil(min(ca, cb, cc))), 0)
                cmax = min(int(math.floor(max(ca, cb, cc))), wc - 1)
                rmin = max(int(math.ceil(min(ra, rb, rc))), 0)
                rmax = min(int(math.floor(max(ra, rb, rc))), wr - 1)
                for r in range(rmin, rmax + 1):
                    for c in range(cmin, cmax + 1):
                        l1 = ((c - ca) * (rc - ra) - (cc - ca) * (r - ra)) / det
                        l2 = ((cb - ca) * (r - ra) - (c - ca) * (rb - ra)) / det
                        l0 = 1.0 - l1 - l2
                        # half-open edges would drop cells on shared edges; a tiny
                        # tolerance keeps them, and the max below makes duplicates harmless
                        if l0 < -1e-9 or l1 < -1e-9 or l2 < -1e-9:
                            continue
                        z = l0 * za + l1 * zb + l2 * zc
                        o = out[r, c]
                        if not (o >= z):  # NaN or lower
                            out[r, c] = z


def ortho_heights(
    depth: np.ndarray,
    K: np.ndarray,
    R: np.ndarray,
    C: np.ndarray,
    grid: DemGrid,
    valid: np.ndarray | None = None,
    max_edge_cells: float = 5.0,
) -> tuple[int, int, np.ndarray]:
    """One depth map reprojected into the ortho grid.

    depth (h, w) z-depth metres (NaN or ``valid == False`` = invalid); ``K`` 3x3 (dist zero),
    ``R`` 3x3 bin -> camera, ``C`` (3,) m. Triangles with a 3-D edge longer than
    ``max_edge_cells`` cells (or 4 pixel spacings, if longer) are skipped as discontinuities.
    Returns ``(r0, c0, window)``: the float32 heights
    (metres, NaN where not covered) of the grid window starting at row ``r0``, col ``c0``.
    """
    depth = np.asarray(depth, dtype=np.float64)
    K, R, C = (np.asarray(a, dtype=np.float64) for a in (K, R, C))
    if depth.ndim != 2 or min(depth.shape) < 2:
        raise FusionError(f"depth must be a 2-D image of at least 2x2, got shape {depth.shape}")
    if K.shape != (3, 3) or R.shape != (3, 3) or C.shape != (3,):
        raise FusionError(f"K and R must be 3x3 and C (3,), got {K.shape}, {R.shape}, {C.shape}")
    if abs(np.linalg.det(R) - 1.0) > 1e-6:
        raise FusionError(f"R is not a rotation (det {np.linalg.det(R):.6f})")
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != depth.shape:
            raise FusionError(f"valid {valid.shape} does not match depth {depth.shape}")
        depth = np.where(valid, depth, np.nan)
    depth = np.where(depth > 0, depth, np.nan)  # a non-positive depth is behind the camera
    P = backproject(depth, K, R, C)
    ok = np.isfinite(P[..., 2])
    if not ok.any():
        return 0, 0, np.empty((0, 0), np.float32)
    xs, ys = P[..., 0][ok], P[..., 1][ok]
    c0 = max(int(math.floor((xs.min() - grid.x0) / grid.res)) - 1, 0)
    c1 = min(int(math.ceil((xs.max() - grid.x0) / grid.res)) + 1, grid.cols)
    r0 = max(int(math.floor((grid.y_top - ys.max()) / grid.res)) - 1, 0)
    r1 = min(int(math.ceil((grid.y_top - ys.min()) / grid.res)) + 1, grid.rows)
    if c1 <= c0 or r1 <= r0:
        return 0, 0, np.empty((0, 0), np.float32)
    out = np.full((r1 - r0, c1 - c0), np.nan, np.float64)
    # the discontinuity test is in cells; a depth map coarser than the grid has longer edges
    step = np.hypot(*(P[:, 1:, :2] - P[:, :-1, :2]).reshape(-1, 2).T)
    step = step[np.isfinite(step)]
    spacing = float(np.median(step)) / grid.res if step.size else 1.0
    _rasterize(
        np.ascontiguousarray(P),
        grid.x0,
        grid.y_top,
        grid.res,
        r0,
        c0,
        out,
        max(float(max_edge_cells), 4.0 * spacing),
    )
    return r0, c0, out.astype(np.float32)


@njit(cache=True)
def _count(cells, counts):
    for i in range(cells.size):
        counts[cells[i]] += 1


@njit(cache=True)
def _scatter(cells, heights, cursor, sorted_h):
    for i in range(cells.size):
        k = cells[i]
        sorted_h[cursor[k]] = heights[i]
        cursor[k] += 1


@njit(cache=True)
def _insertion_sort(buf, n):
    for i in range(1, n):
        x = buf[i]
        j = i - 1
        while j >= 0 and buf[j] > x:
            buf[j + 1] = buf[j]
            j -= 1
        buf[j + 1] = x


@njit(cache=True)
def _segment_median_mad(sorted_h, offsets, med, mad, clip, est):
    """Per cell (segment of sorted_h): exact median and MAD; with clip > 0, est = the mean of
    the heights within clip x MAD_TO_SIGMA x MAD of the median (est is unused with clip 0)."""
    n_cells = offsets.size - 1
    nmax = 1
    for k in range(n_cells):
        nmax = max(nmax, offsets[k + 1] - offsets[k])
    buf = np.empty(nmax, np.float32)
    vals = np.empty(nmax, np.float32)
    for k in range(n_cells):
        a, b = offsets[k], offsets[k + 1]
        n = b - a
        if n == 0:
            continue
        for i in range(n):
            buf[i] = sorted_h[a + i]
        # segments are short (the redundancy, ~10-40): insertion sort beats a general sort
        if n <= 64:
            _insertion_sort(buf, n)
        else:
            buf[:n] = np.sort(buf[:n])
        h = n // 2
        m = buf[h] if n % 2 == 1 else np.float32(0.5) * (buf[h - 1] + buf[h])
        med[k] = m
        for i in range(n):
            vals[i] = buf[i]
            buf[i] = abs(buf[i] - m)
        if n <= 64:
            _insertion_sort(buf, n)
        else:
            buf[:n] = np.sort(buf[:n])
        mad[k] = buf[h] if n % 2 == 1 else np.float32(0.5) * (buf[h - 1] + buf[h])
        if clip > 0.0:
            thr = max(clip * MAD_TO_SIGMA * mad[k], 1e-6)
            s = 0.0
            c = 0
            for i in range(n):
                if abs(vals[i] - m) <= thr:
                    s += vals[i]
                    c += 1
            est[k] = s / c


@dataclass
class FusedDem:
    """Fusion result on a ``DemGrid``; all (rows, cols)."""

    height: np.ndarray  # float32 m, holes filled (NaN only if nothing was fused)
    count: np.ndarray  # int32, heights fused per cell
    mad: np.ndarray  # float32 m, median absolute deviation (NaN where count == 0)
    filled: np.ndarray  # bool, cell filled by the membrane interpolation
    edges: np.ndarray  # int16, number of depth-map footprint borders through the cell
    n_fused: int  # depth maps fused


class MedianAccumulator:
    """Collects (cell, height) pairs of many depth maps; reduces them to the exact median.

    Memory: 8 bytes per pair while collecting (int32 cell + float32 height) plus 4 bytes per
    pair and 13 bytes per cell while reducing; one depth map of w x h pixels gives about
    w x h pairs when the pixel footprint is one cell.
    """

    def __init__(self, grid: DemGrid):
        self.grid = grid
        self._cells: list[np.ndarray] = []
        self._heights: list[np.ndarray] = []
        self.counts = np.zeros(grid.size, np.int32)
        self.edges = np.zeros(grid.shape, np.int16)
        self.n_fused = 0

    @property
    def n_pairs(self) -> int:
        return int(sum(c.size for c in self._cells))

    def add_window(self, r0: int, c0: int, window: np.ndarray) -> int:
        """Add the heights of one ortho window (see ``ortho_heights``); returns pairs added."""
        import cv2

        self.n_fused += 1
        if window.size == 0:
            return 0
        ok = np.isfinite(window)
        rr, cc = np.nonzero(ok)
        cells = ((rr + r0) * self.grid.cols + (cc + c0)).astype(np.int32)
        self._cells.append(cells)
        self._heights.append(window[ok].astype(np.float32))
        _count(cells, self.counts)
        # footprint outline (holes of invalid depth closed first): where seams can appear
        from scipy.ndimage import binary_fill_holes

        u8 = binary_fill_holes(ok).astype(np.uint8)
        inner = cv2.erode(
            u8,
            np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8),
            borderType=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        border = u8 > inner
        sub = self.edges[r0 : r0 + window.shape[0], c0 : c0 + window.shape[1]]
        sub += border.astype(np.int16)
        return int(cells.size)

    def reduce(self, clip: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(height, mad, count), each (rows, cols); height and mad NaN where count == 0.

        height: the exact median of each cell's heights, or with ``clip`` > 0 the mean of
        those within ``clip`` x ``MAD_TO_SIGMA`` x MAD of it (consistent views; a mean is
        less noisy).
        """
        offsets = np.zeros(self.grid.size + 1, np.int64)
        np.cumsum(self.counts, out=offsets[1:])
        sorted_h = np.empty(int(offsets[-1]), np.float32)
        cursor = offsets[:-1].copy()
        for cells, heights in zip(self._cells, self._heights, strict=True):
            _scatter(cells, heights, cursor, sorted_h)
        del cursor
        med = np.full(self.grid.size, np.nan, np.float32)
        mad = np.full(self.grid.size, np.nan, np.float32)
        est = np.full(self.grid.size, np.nan, np.float32) if clip > 0 else med
        _segment_median_mad(sorted_h, offsets, med, mad, float(clip), est)
        shp = self.grid.shape
        return est.reshape(shp), mad.reshape(shp), self.counts.reshape(shp).copy()

    def fused(self, clip: float = 0.0, enclosed_only: bool = False) -> FusedDem:
        """The fused DEM: ``reduce(clip)``, its holes filled. With ``enclosed_only`` (a pass
        still growing) only the holes that fused cells surround are filled: the terrain not
        yet seen stays NaN, and a membrane over it would cost far more than the rest (its
        solve grows faster than its cells) for heights nobody measured."""
        med, mad, count = self.reduce(clip)
        unknown = ~np.isfinite(med)
        filled = enclosed_holes(unknown) if enclosed_only else unknown
        height = fill_holes(med, filled) if filled.any() and (~unknown).any() else med
        return FusedDem(height, count, mad, filled, self.edges.copy(), self.n_fused)


def enclosed_holes(unknown: np.ndarray) -> np.ndarray:
    """The cells of ``unknown`` (rows, cols) bool in holes that known cells surround: not
    connected (4-neighbours) to the grid's edge through unknown cells."""
    from scipy.ndimage import binary_fill_holes

    unknown = np.asarray(unknown, bool)
    return binary_fill_holes(~unknown) & unknown


def fill_holes(height: np.ndarray, where: np.ndarray | None = None) -> np.ndarray:
    """Membrane (Laplace) fill of the NaN cells of ``height`` (rows, cols), metres; with
    ``where`` (rows, cols) bool only of the NaN cells in it (the others stay NaN; each hole
    of ``where`` must touch a known cell, as ``enclosed_holes``' do).

    Each unknown cell is the mean of its 4-neighbours (discrete Laplace equation); known cells
    are Dirichlet values and the grid edge (and a NaN cell left unfilled) is insulating
    (Neumann), so large gaps at the border are filled smoothly too. Solved exactly with a
    sparse LU, or beyond ``LU_MAX_CELLS`` unknowns by multigrid (``solve_membrane``).
    Returns a float32 copy.
    """
    from scipy import sparse

    h = np.asarray(height, dtype=np.float64)
    if h.ndim != 2:
        raise FusionError(f"height must be 2-D, got shape {h.shape}")
    if where is not None and np.shape(where) != h.shape:
        raise FusionError(f"where has shape {np.shape(where)}, height {h.shape}")
    nan = ~np.isfinite(h)
    unknown = nan if where is None else nan & np.asarray(where, bool)
    n = int(unknown.sum())
    if n == 0:
        return h.astype(np.float32)
    if nan.all():
        raise FusionError("cannot fill holes: the DEM has no valid cell at all")
    rows, cols = h.shape
    idx = np.full(h.shape, -1, np.int64)
    idx[unknown] = np.arange(n)
    ur, uc = np.nonzero(unknown)
    diag = np.zeros(n)
    rhs = np.zeros(n)
    ii, jj = [], []
    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        nr, nc = ur + dr, uc + dc
        inside = (nr >= 0) & (nr < rows) & (nc >= 0) & (nc < cols)
        p = np.nonzero(inside)[0]
        inside[p] = ~nan[nr[p], nc[p]] | unknown[nr[p], nc[p]]  # an unfilled NaN: no edge
        diag += inside
        p = np.nonzero(inside)[0]
        q = idx[nr[p], nc[p]]
        unk = q >= 0
        ii.append(p[unk])
        jj.append(q[unk])
        kn = p[~unk]
        np.add.at(rhs, kn, h[nr[kn], nc[kn]])
    i_all, j_all = np.concatenate(ii), np.concatenate(jj)
    A = sparse.csr_matrix(
        (
            np.concatenate([diag, -np.ones(i_all.size)]),
            (np.concatenate([np.arange(n), i_all]), np.concatenate([np.arange(n), j_all])),
        ),
        shape=(n, n),
    )
    out = h.copy()
    out[unknown] = solve_membrane(A, rhs)
    return out.astype(np.float32)


LU_MAX_CELLS = 250_000  # unknown cells up to which the membrane is solved by a sparse LU


def solve_membrane(A, rhs: np.ndarray) -> np.ndarray:
    """x of A x = rhs for the membrane's symmetric positive definite 5-point system (n, n):
    an exact sparse LU up to ``LU_MAX_CELLS`` unknowns; beyond, algebraic multigrid (pyamg's
    smoothed aggregation, accelerated by conjugate gradients to a relative residual of
    1e-10), because the LU's fill-in makes its time and memory grow faster than the cells (a
    camera lost for a whole scan leaves a strip of millions at 1.5 mm)."""
    from scipy.sparse.linalg import spsolve

    if A.shape[0] <= LU_MAX_CELLS:
        return spsolve(A.tocsc(), rhs)
    import pyamg

    ml = pyamg.smoothed_aggregation_solver(A.tocsr(), symmetry="symmetric")
    residuals: list[float] = []
    x = ml.solve(rhs, tol=1e-10, accel="cg", maxiter=500, residuals=residuals)
    if not residuals or residuals[-1] > 1e-6 * max(residuals[0], 1e-300):
        raise FusionError(
            f"hole fill of {A.shape[0]} cells did not converge "
            f"(residual {residuals[-1] if residuals else float('nan'):.3g})"
        )
    return x


def hillshade(
    height: np.ndarray,
    res: float,
    azimuth_deg: float = 315.0,
    altitude_deg: float = 45.0,
    z_factor: float = 1.0,
) -> np.ndarray:
    """Hillshade (rows, cols) uint8 of ``height`` metres on cells of ``res`` metres; NaN -> 0."""
    h = np.asarray(height, dtype=np.float64)
    fill = np.nanmean(h) if np.isfinite(h).any() else 0.0
    hz = np.where(np.isfinite(h), h, fill) * z_factor
    gy, gx = np.gradient(hz, res)  # gy along rows (southwards)
    az, alt = math.radians(azimuth_deg), math.radians(altitude_deg)
    # surface normal in (east, north, up); rows run southwards so north slope is -gy
    nx, ny, nz = -gx, gy, np.ones_like(hz)
    norm = np.sqrt(nx * nx + ny * ny + nz * nz)
    lx, ly, lz = math.sin(az) * math.cos(alt), math.cos(az) * math.cos(alt), math.sin(alt)
    shade = np.clip((nx * lx + ny * ly + nz * lz) / norm, 0, 1)
    shade[~np.isfinite(h)] = 0
    return (255 * shade).astype(np.uint8)


def write_png(path, image: np.ndarray) -> None:
    """Write a uint8 image as PNG atomically (temporary name, then rename)."""
    import cv2

    with replaced_when_complete(path, keep_suffix=True) as tmp:
        if not cv2.imwrite(str(tmp), image):
            raise OSError(f"could not write PNG {path}")
