"""PLY products read back with open3d: a height raster as a mesh, a depth map as points."""

import subprocess
import sys

import numpy as np
import open3d as o3d

from nodes.lib.depth_files import write_depth_file
from nodes.lib.geotiff import Raster, write_raster
from nodes.report.products import depth_points, height_mesh, raster_mesh, write_mesh, write_points


def test_a_raster_becomes_a_mesh_with_its_heights_and_normals_up(tmp_path):
    h = np.add.outer(np.linspace(0, 1, 6), np.linspace(0, 2, 7)).astype(np.float32)
    h[2, 3] = np.nan
    write_raster(tmp_path / "h.tif", Raster(h, 10.0, 20.0, 0.5, "bin"))
    V, T = raster_mesh(tmp_path / "h.tif")
    assert len(V) == 6 * 7 - 1
    assert len(T) == 2 * (5 * 6 - 4)  # the four squares around the hole are gone
    # the vertex of cell (0, 0) is at its centre with its height
    assert np.allclose(V[0], [10.25, 19.75, h[0, 0]])
    out = write_mesh(tmp_path / "h.ply", V, T)
    m = o3d.io.read_triangle_mesh(str(out))
    assert np.allclose(np.asarray(m.vertices), V) and len(m.triangles) == len(T)
    m.compute_triangle_normals()
    assert (np.asarray(m.triangle_normals)[:, 2] > 0).all()
    assert not list(tmp_path.glob(".*part*"))


def test_a_depth_map_becomes_points_on_the_surface_it_saw(tmp_path):
    # a camera 1.2 m above the plane z = 0.05, looking straight down (OpenCV axes)
    K = np.array([[300.0, 0, 79.5], [0, 300.0, 59.5], [0, 0, 1]])
    R = np.diag([1.0, -1.0, -1.0])
    C = np.array([0.4, 0.3, 1.25])
    depth = np.full((120, 160), 1.2, np.float32)
    valid = np.ones_like(depth, bool)
    valid[:10] = False
    depth[~valid] = np.nan
    f = write_depth_file(
        tmp_path,
        {"pair_id": "3_cam0-4_cam0", "pass_id": "refined"},
        {"depth": depth, "valid": valid, "K": K, "R": R, "C": C, "dist": np.zeros(5)},
    )
    P, gray = depth_points(f)
    assert len(P) == valid.sum() and gray is None
    assert np.allclose(P[:, 2], 0.05, atol=1e-9)
    # the principal point looks at the point below the camera
    assert np.allclose(P[:, :2].mean(0), C[:2] + [0, -10 * 1.2 / 300 / 2], atol=1e-6)
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "nodes.report.products",
            "points",
            str(f),
            "--out",
            str(tmp_path / "pc"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    pc = o3d.io.read_point_cloud(str(tmp_path / "pc" / (f.stem + ".ply")))
    assert np.allclose(np.asarray(pc.points), P)


def test_bad_input_is_named(tmp_path):
    bad = tmp_path / "x.npz"
    np.savez(bad, a=np.zeros(2))
    r = subprocess.run(
        [sys.executable, "-m", "nodes.report.products", "points", str(bad), "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "x.npz" in r.stderr, r.stderr
    V, T = height_mesh(np.full((3, 3), np.nan), np.arange(3.0), np.arange(3.0))
    assert len(V) == 0 and len(T) == 0
    write_points(tmp_path / "one.ply", np.zeros((1, 3)))
