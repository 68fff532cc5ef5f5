"""Benchmark of the simulated testbed's renderer: rays per second and seconds per frame.

Reference: open3d's RaycastingScene on the same terrain (a crop, triangulated), casting the
same rays. Prints a table; numba compilation is done before timing.

    .venv/bin/python tests/bench/bench_sim.py [--threads N]
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def _best(fn, n=2):
    """Best of ``n`` runs, in CPU seconds of this process (the machine is shared, so wall
    time mostly measures the neighbours; with one numba thread CPU time is the cost)."""
    best = np.inf
    out = None
    for _ in range(n):
        t = time.process_time()
        out = fn()
        best = min(best, time.process_time() - t)
    return best, out


def heightfield_mesh(h: np.ndarray, x0: float, y0: float, res: float):
    """Vertices (N, 3) float32 and triangles (M, 3) uint32 of a heightfield grid (two
    triangles per cell, the same split the bilinear patch is compared against)."""
    r, c = h.shape
    ys, xs = np.mgrid[0:r, 0:c]
    v = np.column_stack([x0 + xs.ravel() * res, y0 + ys.ravel() * res, h.ravel()]).astype(
        np.float32
    )
    i = (ys[:-1, :-1] * c + xs[:-1, :-1]).ravel()
    tri = np.concatenate(
        [np.column_stack([i, i + 1, i + c]), np.column_stack([i + 1, i + c + 1, i + c])]
    ).astype(np.uint32)
    return v, tri


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--model", type=int, default=3)
    a = ap.parse_args(argv)
    import numba

    numba.set_num_threads(a.threads)
    from sim.render import HeightfieldCaster
    from sim.scenario import Scenario

    rows = []
    # -- full-size frames on the full bin
    t0 = time.process_time()
    sc = Scenario(model=a.model, seed=1, scale="full")
    terrain = sc.terrain
    t_build = time.process_time() - t0
    cam = sc.rig.cameras[2]
    k = len(sc.plan.stations) // 2
    R, C = sc.true_pose(k, cam.name)
    caster = sc.caster
    caster.radiance_image(cam.K, cam.dist, R, C, 64, 48, 2)  # compile
    sc.render(cam.name, k)
    t_rad, _ = _best(lambda: caster.radiance_image(cam.K, cam.dist, R, C, cam.width, cam.height, 2))
    t_frame, _ = _best(lambda: sc.render(cam.name, k))
    t_depth, _ = _best(lambda: sc.true_depth(cam.K, cam.dist, R, C, cam.width, cam.height))
    n_rays = cam.width * cam.height * 4
    rows.append(
        (
            f"terrain build (full bin, model {a.model})",
            f"{t_build:.1f} s",
            f"{terrain.height.size / 1e6:.1f} M samples",
        )
    )
    rows.append(
        (
            "radiance image 1360x1024, 2x2 rays/pixel",
            f"{t_rad:.2f} s",
            f"{n_rays / t_rad / 1e6:.2f} M rays/s",
        )
    )
    rows.append(
        (
            "full frame incl. sensor model",
            f"{t_frame:.2f} s",
            f"{len(sc.plan.stations) * len(sc.rig.cameras)} frames: "
            f"{t_frame * len(sc.plan.stations) * len(sc.rig.cameras) / 60:.1f} min",
        )
    )
    rows.append(
        (
            "true depth 1360x1024, 1 ray/pixel",
            f"{t_depth:.2f} s",
            f"{cam.width * cam.height / t_depth / 1e6:.2f} M rays/s",
        )
    )

    # -- the same rays against open3d on a crop of the same terrain
    import open3d as o3d

    half = cam.half()
    i0, j0 = [
        int(v)
        for v in ((C[1] - terrain.y0) / terrain.res - 600, (C[0] - terrain.x0) / terrain.res - 600)
    ]
    crop = terrain.height[i0 : i0 + 1200, j0 : j0 + 1200]
    cx0, cy0 = terrain.x0 + j0 * terrain.res, terrain.y0 + i0 * terrain.res
    sub = HeightfieldCaster(crop, cx0, cy0, terrain.res)
    v, tri = heightfield_mesh(crop, cx0, cy0, terrain.res)
    t0 = time.process_time()
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(v)
    mesh.triangle.indices = o3d.core.Tensor(tri)
    scene.add_triangles(mesh)
    scene.cast_rays(o3d.core.Tensor(np.zeros((1, 6), np.float32)))  # builds the BVH
    t_o3d_build = time.process_time() - t0
    # rays of the half-res camera through the middle of the crop
    import cv2

    vv, uu = np.mgrid[0 : half.height, 0 : half.width]
    n = cv2.undistortPoints(
        np.column_stack([uu.ravel(), vv.ravel()]).astype(np.float64).reshape(-1, 1, 2),
        half.K,
        half.dist,
    ).reshape(-1, 2)
    d = np.column_stack([n, np.ones(len(n))]) @ R
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(C, d.shape).copy()
    sub.cast(o[:10], d[:10])
    t_ours, t_hit = _best(lambda: sub.cast(o, d))
    rays = o3d.core.Tensor(np.column_stack([o, d]).astype(np.float32))
    t_ref, ans = _best(lambda: scene.cast_rays(rays))
    t_ref_hit = ans["t_hit"].numpy().astype(np.float64)
    both = np.isfinite(t_hit) & np.isfinite(t_ref_hit)
    dz = np.abs(t_hit[both] - t_ref_hit[both]) * np.abs(d[both, 2])
    rows.append(
        (
            f"open3d mesh build ({crop.shape[0]}x{crop.shape[1]} crop)",
            f"{t_o3d_build:.2f} s",
            f"{tri.shape[0] / 1e6:.1f} M triangles",
        )
    )
    rows.append(
        (
            f"cast {len(d) / 1e3:.0f} k rays: numba heightfield",
            f"{t_ours:.3f} s",
            f"{len(d) / t_ours / 1e6:.2f} M rays/s",
        )
    )
    rows.append(
        (
            f"cast {len(d) / 1e3:.0f} k rays: open3d (reference)",
            f"{t_ref:.3f} s",
            f"{len(d) / t_ref / 1e6:.2f} M rays/s",
        )
    )
    rows.append(
        (
            "speed ratio numba / open3d",
            f"{t_ref / t_ours:.2f}x",
            f"hits differ by median {np.median(dz) * 1e6:.0f} um (bilinear vs triangles)",
        )
    )
    rows.append(("open3d threads", "", "open3d uses all cores; its CPU time is summed over them"))
    rows.append(
        (
            "peak memory",
            f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB",
            f"numba threads {a.threads}",
        )
    )
    w = max(len(r[0]) for r in rows)
    print(f"{'bench_sim (CPU seconds)':<{w}}  {'time':>10}  note")
    for name, tm, note in rows:
        print(f"{name:<{w}}  {tm:>10}  {note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
