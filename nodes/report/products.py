"""Products for external renderers, on request: a height raster as a triangle mesh and a depth
map's points as a point cloud, both PLY (open3d), in the raster's or the bin frame (metres).

    python -m nodes.report.products mesh out/pel/tiles/site.tif site.ply [--step 2]
    python -m nodes.report.products points out/pel/depth/refined/*.npz --out clouds/

A mesh has one vertex per valid cell centre (every ``step``-th) and two triangles per square
of four valid vertices; a cloud has one point per valid depth pixel, gray from the matched
image when the file has it. Files are written beside and renamed when complete.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from nodes.runtime.atomic import replaced_when_complete


class ProductError(ValueError):
    """A product cannot be made from its input: the text names the file and what is wrong."""


def height_mesh(
    height: np.ndarray, xs: np.ndarray, ys: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (N, 3) m, triangles (M, 3) int) of the height field ``height`` (rows, cols)
    m at cell centres ``xs`` (cols,), ``ys`` (rows,); NaN cells are left out with every
    triangle touching them. Triangles are counter-clockwise seen from above (normals up)."""
    h = np.asarray(height, np.float64)
    rows, cols = h.shape
    valid = np.isfinite(h)
    index = -np.ones((rows, cols), np.int64)
    index[valid] = np.arange(valid.sum())
    X, Y = np.meshgrid(xs, ys)
    V = np.column_stack([X[valid], Y[valid], h[valid]])
    a, b = index[:-1, :-1], index[:-1, 1:]  # row r (north), columns c, c+1
    c, d = index[1:, :-1], index[1:, 1:]  # row r+1 (south)
    quad = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0)
    # y falls with the row: (c, b, a) and (c, d, b) turn counter-clockwise in x, y
    T = np.concatenate(
        [np.column_stack([c[quad], b[quad], a[quad]]), np.column_stack([c[quad], d[quad], b[quad]])]
    )
    return V, T


def raster_mesh(path: str | os.PathLike, step: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The mesh of a GeoTIFF height raster (``nodes.lib.geotiff``), every ``step``-th cell."""
    from nodes.lib.geotiff import read_raster

    if step < 1:
        raise ProductError(f"{path}: step must be >= 1, got {step}")
    r = read_raster(path)
    xs, ys = r.cell_centres()
    return height_mesh(r.data[::step, ::step], xs[::step], ys[::step])


def depth_points(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """(points (N, 3) m in the bin frame, gray (N,) uint8 or None) of a depth file
    (``nodes/lib/depth_files.py``: depth, valid, K, R, C)."""
    from nodes.fusion.dem import backproject
    from nodes.lib.depth_files import read_depth_file

    fields, arrays = read_depth_file(path)
    missing = [k for k in ("depth", "K", "R", "C") if k not in arrays]
    if missing:
        raise ProductError(f"{path}: not a depth map (no {', '.join(missing)})")
    depth = np.asarray(arrays["depth"], np.float32)
    ok = np.isfinite(depth) & np.asarray(arrays.get("valid", np.isfinite(depth)), bool)
    P = backproject(np.where(ok, depth, np.nan), arrays["K"], arrays["R"], arrays["C"])
    gray = arrays.get("left")
    return P[ok], (None if gray is None or gray.shape != depth.shape else np.asarray(gray)[ok])


def _write(path: Path, geometry, write) -> Path:
    with replaced_when_complete(path, keep_suffix=True) as tmp:
        if not write(str(tmp), geometry):
            raise ProductError(f"{path}: open3d could not write it")
    return path


def write_mesh(path: str | os.PathLike, V: np.ndarray, T: np.ndarray) -> Path:
    """A binary PLY triangle mesh with vertex normals."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(T.astype(np.int32))
    )
    m.compute_vertex_normals()
    return _write(Path(path), m, lambda p, g: o3d.io.write_triangle_mesh(p, g, write_ascii=False))


def write_points(path: str | os.PathLike, P: np.ndarray, gray: np.ndarray | None = None) -> Path:
    """A binary PLY point cloud, gray as its colour when given."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(P, np.float64)))
    if gray is not None:
        g = np.asarray(gray, np.float64) / (255.0 if gray.dtype == np.uint8 else 65535.0)
        pc.colors = o3d.utility.Vector3dVector(np.repeat(g[:, None], 3, axis=1))
    return _write(Path(path), pc, lambda p, g: o3d.io.write_point_cloud(p, g, write_ascii=False))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m nodes.report.products", description=__doc__.split("\n\n")[0]
    )
    sp = ap.add_subparsers(dest="cmd", required=True)
    m = sp.add_parser("mesh", help="a height GeoTIFF as a PLY triangle mesh")
    m.add_argument("raster")
    m.add_argument("ply")
    m.add_argument(
        "--step", type=int, default=1, help="every n-th cell (a 0.3 m site of 6667^2 cells: 4)"
    )
    p = sp.add_parser("points", help="depth maps (.npz) as PLY point clouds")
    p.add_argument("depth", nargs="+")
    p.add_argument("--out", required=True, help="folder for <pair_id>.ply")
    a = ap.parse_args(argv)
    try:
        if a.cmd == "mesh":
            V, T = raster_mesh(a.raster, a.step)
            print(f"{write_mesh(a.ply, V, T)}: {len(V)} vertices, {len(T)} triangles")
        else:
            for f in a.depth:
                P, gray = depth_points(f)
                ply = write_points(Path(a.out) / (Path(f).stem + ".ply"), P, gray)
                print(f"{ply}: {len(P)} points")
    except (ProductError, OSError, ValueError) as e:
        print(f"products: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
