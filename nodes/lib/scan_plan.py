"""The scan plan: halting points of the beam and the DEM grid, from the bin and the rig.

File format (``plan.json``, written by ``save_plan``, read by ``load_plan``)::

    {"format": "regolab-plan", "version": 1,
     "stations": [x0, x1, ...],            # nominal beam axis positions, metres, bin frame
     "dem_grid": {"x0": ..., "y_top": ..., "res": 0.003, "cols": ..., "rows": ...},
     "usable_area": [xmin, ymin, xmax, ymax],
     "nominal_height": 0.0, "relief": 0.3,  # metres: sand level and expected height range
     "bin_length": 6.0, "bin_width": 5.0, "overlap_along": 0.8, "step": 0.307,
     "footprint_along": 1.536, "overlap_across": 0.5}

``dem_grid`` follows ``nodes.lib.geotiff``: north-up (row 0 at ``y_top``), cell corners at
integer multiples of ``res`` from (x0, y_top), centre of (row, col) at
(x0 + (col + 0.5) res, y_top - (row + 0.5) res). ``usable_area`` is the part of the bin
seen by at least ``min_views`` stations (so every point has a stereo partner on each side)
and by at least one camera across the track; the DEM grid covers it.

The footprint of a camera is its image outline cast onto the sand level, the plane
z = nominal_height; overlaps are quoted there (terrain above it is nearer the cameras and
overlaps a little less).
"""

from __future__ import annotations

import itertools
import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from nodes.lib.calibration import Rig
from nodes.lib.jsondoc import read_document
from nodes.runtime.atomic import write_text


class PlanError(ValueError):
    """A plan file is missing, unreadable or malformed; the message names it."""


class DemGrid(NamedTuple):
    x0: float  # left edge, metres (bin frame)
    y_top: float  # top edge (largest y)
    res: float  # cell size, metres
    cols: int
    rows: int

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """1-D cell-centre x (cols,) and y (rows,) coordinates, metres."""
        return (
            self.x0 + (np.arange(self.cols) + 0.5) * self.res,
            self.y_top - (np.arange(self.rows) + 0.5) * self.res,
        )


@dataclass
class ScanPlan:
    stations: list[float]  # nominal beam axis x per halting point, metres
    dem_grid: DemGrid
    usable_area: tuple[float, float, float, float]
    nominal_height: float = 0.0
    relief: float = 0.3
    bin_length: float = 6.0
    bin_width: float = 5.0
    overlap_along: float = 0.8
    step: float = 0.0
    footprint_along: float = 0.0
    overlap_across: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def n_stations(self) -> int:
        return len(self.stations)


def camera_footprint(
    K: np.ndarray,
    dist: np.ndarray,
    R: np.ndarray,
    C: np.ndarray,
    width: int,
    height: int,
    z: float,
    n_edge: int = 16,
) -> np.ndarray:
    """Outline of an image cast onto the plane ``z`` (metres), as (4 * n_edge, 2) x, y points.

    K, dist: OpenCV intrinsics of the full sensor; R, C: bin -> camera rotation and centre.
    """
    import cv2

    t = np.linspace(0.0, 1.0, n_edge, endpoint=False)
    w, h = width - 0.5, height - 0.5
    edge = np.concatenate(
        [
            np.stack([-0.5 + t * (w + 0.5), np.full_like(t, -0.5)], 1),
            np.stack([np.full_like(t, w), -0.5 + t * (h + 0.5)], 1),
            np.stack([w - t * (w + 0.5), np.full_like(t, h)], 1),
            np.stack([np.full_like(t, -0.5), h - t * (h + 0.5)], 1),
        ]
    )
    n = cv2.undistortPoints(edge.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    rays = np.column_stack([n, np.ones(len(n))]) @ np.asarray(R)  # rows: R^T @ ray
    s = (z - C[2]) / rays[:, 2]
    if np.any(s <= 0):
        raise PlanError("a camera does not look down at the terrain plane")
    return C[:2] + s[:, None] * rays[:, :2]


def make_plan(
    rig: Rig,
    bin_length: float,
    bin_width: float,
    overlap_along: float = 0.8,
    nominal_height: float = 0.0,
    relief: float = 0.3,
    dem_res: float = 0.003,
    extra_stations: int = 2,
    min_views: int = 3,
) -> ScanPlan:
    """Halting points that give ``overlap_along`` between successive images, and the DEM grid.

    rig: calibration (beam-frame camera poses); bin_length, bin_width: the terrain section,
    metres, x in [0, bin_length], y in [0, bin_width]. The stations are evenly spaced by
    ``step = (1 - overlap_along) * footprint_along`` (the shortest along-track footprint of
    the rig's cameras), so that the first footprint starts at x = 0 and the last ends at
    ``bin_length``; ``extra_stations`` more on each end give points near the ends the same
    number of views as the middle (the beam may travel past the section).
    """
    if not rig.cameras:
        raise PlanError("the rig has no cameras")
    if not (bin_length > 0 and bin_width > 0):
        raise PlanError(f"bin size must be positive, got {bin_length} x {bin_width}")
    if not 0.0 <= overlap_along < 1.0:
        raise PlanError(f"overlap_along must be in [0, 1), got {overlap_along}")
    if dem_res <= 0 or extra_stations < 0 or min_views < 1:
        raise PlanError("dem_res must be > 0, extra_stations >= 0, min_views >= 1")
    z = nominal_height
    fps = []
    for cam in rig.cameras:
        R, C = cam.nominal_pose(0.0)
        fps.append(camera_footprint(cam.K, cam.dist, R, C, cam.width, cam.height, z))
    # the along-track interval every camera sees whole (relative to the axis position)
    lo_x = max(inner_interval(fp, 0)[0] for fp in fps)
    hi_x = min(inner_interval(fp, 0)[1] for fp in fps)
    F = hi_x - lo_x
    if F <= 0:
        raise PlanError("the cameras' along-track footprints do not overlap")
    step = (1.0 - overlap_along) * F
    n_core = max(1, math.ceil((bin_length - F) / step - 1e-9) + 1)
    first = -lo_x - extra_stations * step
    stations = [round(first + k * step, 6) for k in range(n_core + 2 * extra_stations)]
    # along track: seen by >= min_views stations
    xs = np.linspace(0.0, bin_length, 2001)
    views = sum(((xs >= s + lo_x) & (xs <= s + hi_x)).astype(int) for s in stations)
    ok = xs[views >= min_views]
    if ok.size == 0:
        raise PlanError(f"no part of the bin is seen by {min_views} stations")
    # across track: the union of the cameras' inner intervals
    ys = np.linspace(0.0, bin_width, 2001)
    seen = np.zeros(ys.shape, bool)
    for fp in fps:
        y0, y1 = inner_interval(fp, 1)
        seen |= (ys >= y0) & (ys <= y1)
    if not seen.all():
        # keep the widest contiguous covered run
        runs, start = [], None
        for i, s in enumerate(np.append(seen, False)):
            if s and start is None:
                start = i
            elif not s and start is not None:
                runs.append((start, i - 1))
                start = None
        i0, i1 = max(runs, key=lambda r: r[1] - r[0])
        y_lo, y_hi = ys[i0], ys[i1]
    else:
        y_lo, y_hi = 0.0, bin_width
    usable = (float(ok.min()), float(y_lo), float(ok.max()), float(y_hi))
    x0 = math.floor(usable[0] / dem_res + 1e-9) * dem_res
    y_top = math.ceil(usable[3] / dem_res - 1e-9) * dem_res
    cols = int(math.ceil((usable[2] - x0) / dem_res - 1e-9))
    rows = int(math.ceil((y_top - usable[1]) / dem_res - 1e-9))
    across = _across_overlap(fps)
    return ScanPlan(
        stations,
        DemGrid(round(x0, 9), round(y_top, 9), dem_res, cols, rows),
        usable,
        nominal_height,
        relief,
        bin_length,
        bin_width,
        overlap_along,
        round(step, 6),
        round(F, 6),
        round(across, 4),
    )


def inner_interval(fp: np.ndarray, axis: int) -> tuple[float, float]:
    """The interval along ``axis`` over which the footprint spans its whole other extent."""
    other = 1 - axis
    o = fp[:, other]
    # inner bounds: the outline's points on the two sides perpendicular to the axis, away
    # from the corners (the sides along the axis sit at the other coordinate's extremes)
    mid = np.abs(o - 0.5 * (o.max() + o.min())) < 0.25 * (o.max() - o.min())
    c = 0.5 * (fp[:, axis].max() + fp[:, axis].min())
    lo = fp[mid & (fp[:, axis] < c), axis].max()
    hi = fp[mid & (fp[:, axis] > c), axis].min()
    return float(lo), float(hi)


def _across_overlap(fps: list[np.ndarray]) -> float:
    """Smallest overlap fraction between across-track neighbours (0 for one camera)."""
    iv = sorted(inner_interval(fp, 1) for fp in fps)
    if len(iv) < 2:
        return 0.0
    return float(
        min((a[1] - b[0]) / min(a[1] - a[0], b[1] - b[0]) for a, b in itertools.pairwise(iv))
    )


def save_plan(plan: ScanPlan, path: str | os.PathLike) -> Path:
    """Write ``plan`` as JSON to ``path`` atomically (temporary name, then rename)."""
    doc = {"format": "regolab-plan", "version": 1, **asdict(plan)}
    doc["dem_grid"] = plan.dem_grid._asdict()
    doc["usable_area"] = list(plan.usable_area)
    return write_text(path, json.dumps(doc, indent=1))


def load_plan(path: str | os.PathLike) -> ScanPlan:
    """Read a plan file; raises ``PlanError`` naming the file and the bad key."""
    path = Path(path)
    doc = read_document(path, "plan file", PlanError, "regolab-plan", 1)
    st = doc.get("stations")
    if (
        not isinstance(st, list)
        or not st
        or not all(isinstance(s, (int, float)) and math.isfinite(s) for s in st)
    ):
        raise PlanError(f"{path}: 'stations' must be a non-empty list of numbers")
    g: Any = doc.get("dem_grid")  # checked by the conversions below
    try:
        grid = DemGrid(
            float(g["x0"]), float(g["y_top"]), float(g["res"]), int(g["cols"]), int(g["rows"])
        )
    except (TypeError, KeyError, ValueError) as e:
        raise PlanError(f"{path}: 'dem_grid' needs x0, y_top, res, cols, rows ({e!r})") from None
    if grid.res <= 0 or grid.cols <= 0 or grid.rows <= 0:
        raise PlanError(f"{path}: 'dem_grid' res, cols and rows must be positive")
    ua = doc.get("usable_area")
    if (
        not isinstance(ua, list)
        or len(ua) != 4
        or not all(isinstance(v, (int, float)) for v in ua)
        or ua[0] >= ua[2]
        or ua[1] >= ua[3]
    ):
        raise PlanError(f"{path}: 'usable_area' must be [xmin, ymin, xmax, ymax] with min < max")
    kw = {}
    for k in (
        "nominal_height",
        "relief",
        "bin_length",
        "bin_width",
        "overlap_along",
        "step",
        "footprint_along",
        "overlap_across",
    ):
        if k in doc:
            if not isinstance(doc[k], (int, float)):
                raise PlanError(f"{path}: {k!r} must be a number")
            kw[k] = float(doc[k])
    xmin, ymin, xmax, ymax = (float(v) for v in ua)
    return ScanPlan(
        [float(s) for s in st],
        grid,
        (xmin, ymin, xmax, ymax),
        extra=doc.get("extra") or {},
        **kw,
    )
