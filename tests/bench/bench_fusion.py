"""Benchmark of the fusion node (issue #7); prints tables, writes PNGs to out/bench/fusion.

1. DEM: ~200 depth maps of 512 x 680 pixels (half resolution, 3 mm GSD) into the full
   2000 x 1700 grid of a 6 m x 5.1 m bin: reprojection, exact median + MAD, hole fill; peak
   memory (ru_maxrss of a child process that does only the fusion). References: the exact
   median by ``np.lexsort`` (numpy) and the reprojection by ``scipy.interpolate.griddata``
   (Delaunay, linear) on a few depth maps.
2. Blend: the 600 m x 510 m site into a 2 km tile of a 10 m base (eq. 3-5, n = 200), tiles
   and index; reference: the numpy/scipy eq. 3/4 loop. Figures: the diffusion steps (paper's
   fig. 5) and error maps of preview and final DEMs on the simulated testbed.

Numba kernels are compiled (cached) before any timing. Run: ``.venv/bin/python
tests/bench/bench_fusion.py`` (about 2-3 minutes on 2 cores).
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
OUT = ROOT / "out" / "bench" / "fusion"

from nodes.fusion import synthetic as S  # noqa: E402
from nodes.fusion.dem import DemGrid, MedianAccumulator, ortho_heights  # noqa: E402

BX, BY = 6.0, 5.1
GRID = DemGrid(0.0, BY, 0.003, 1700, 2000)
W, H, F, D = 512, 680, 500.0, 1.5  # image x along bin x: 1.54 m along, 2.04 m across
REPEATS = 3  # depth maps per frame (its pairs with neighbours)


def terrain():
    return S.Terrain.random(BX, BY, seed=1, n_craters=4, n_bumps=6)


def views():
    return S.beam_views(BX, BY, W, H, F, D, overlap_along=0.8, overlap_across=0.5)


def warm():
    g = DemGrid(0, 0.1, 0.003, 30, 30)
    v = S.beam_views(0.09, 0.09, 20, 16, 500.0, 1.5)[0]
    acc = MedianAccumulator(g)
    acc.add_window(*ortho_heights(S.true_depth(S.Terrain(), v), v.K, v.R, v.C, g))
    acc.reduce()
    from nodes.fusion import blend as B

    B.anisotropic_diffusion(np.zeros((8, 8)), np.ones((8, 8)), 2, 2, 0.2)


def child_fuse(depth_dir: str) -> dict:
    """The fusion alone (depth maps loaded one at a time): times and peak memory."""
    warm()
    vs = views()
    acc = MedianAccumulator(GRID)
    t0, c0 = time.perf_counter(), time.process_time()
    t_load = 0.0
    for i, v in enumerate(vs):
        tl = time.perf_counter()
        clean = np.load(Path(depth_dir) / f"{i}.npy")
        t_load += time.perf_counter() - tl
        for r in range(REPEATS):
            tl = time.perf_counter()
            d = S.corrupt(clean, 0.0005, 0.01, seed=i * 10 + r, invalid_fraction=0.02)
            t_load += time.perf_counter() - tl
            acc.add_window(*ortho_heights(d, v.K, v.R, v.C, GRID))
    t_reproj = time.perf_counter() - t0 - t_load
    n_pairs = acc.n_pairs
    t1 = time.perf_counter()
    med, mad, count = acc.reduce()
    t_median = time.perf_counter() - t1
    t2 = time.perf_counter()
    from nodes.fusion.dem import fill_holes

    filled = ~np.isfinite(med)
    height = fill_holes(med)
    t_fill = time.perf_counter() - t2
    cpu_total = time.process_time() - c0  # CPU time: the machine is shared, wall is not
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # before the reference
    # reference exact median: one lexsort of the pairs (numpy), on a quarter of the depth
    # maps (it is slow), against ours on the same quarter; the results must be identical
    q = len(acc._cells) // 4
    sub = MedianAccumulator(GRID)
    from nodes.fusion.dem import _count

    for c_, h_ in zip(acc._cells[:q], acc._heights[:q], strict=True):
        sub._cells.append(c_)
        sub._heights.append(h_)
        _count(c_, sub.counts)
    t3 = time.perf_counter()
    med_q, _, _ = sub.reduce()
    t_ours_q = time.perf_counter() - t3
    cells = np.concatenate(sub._cells)
    hs = np.concatenate(sub._heights)
    t3 = time.perf_counter()
    order = np.lexsort((hs, cells))
    sc, sh = cells[order], hs[order]
    starts = np.flatnonzero(np.r_[True, sc[1:] != sc[:-1]])
    n = np.diff(np.r_[starts, sc.size])
    ref = 0.5 * (sh[starts + (n - 1) // 2] + sh[starts + n // 2])
    t_ref = time.perf_counter() - t3
    same = bool(np.array_equal(med_q.ravel()[sc[starts]], ref.astype(np.float32)))
    del cells, hs, order, sc, sh, sub, med_q
    truth = S.truth_raster(terrain(), GRID)
    from nodes.fusion.metrics import dem_metrics

    usable = np.zeros(GRID.shape, bool)
    usable[:, int(0.5 / 0.003) : -int(0.5 / 0.003)] = True
    m = dem_metrics(height, truth, usable, filled, acc.edges, GRID.res)
    return {
        "n_maps": acc.n_fused,
        "n_pairs": n_pairs,
        "t_reproj": t_reproj,
        "t_median": t_median,
        "t_fill": t_fill,
        "t_ref_median": t_ref,
        "same": same,
        "t_ours_q": t_ours_q,
        "n_q": q,
        "cpu_total": cpu_total,
        "filled": float(filled.mean()),
        "maxrss_mib": maxrss,
        "metrics": m,
    }


def bench_dem():
    print("== DEM fusion: depth maps -> 2000 x 1700 grid (3 mm)")
    ter = terrain()
    vs = views()
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        for i, v in enumerate(vs):
            np.save(Path(tmp) / f"{i}.npy", S.true_depth(ter, v, iterations=8))
        t_gen = time.perf_counter() - t
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        r = subprocess.run(
            [sys.executable, __file__, "--child-fuse", tmp],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
        res = json.loads(r.stdout.strip().splitlines()[-1])
        # reference reprojection: Delaunay + linear interpolation at cell centres
        from scipy.interpolate import griddata

        from nodes.fusion.dem import backproject

        n_ref = 1  # griddata on a 160 x 160 pixel crop of a depth map
        t_ours, t_grid, diffs = 0.0, 0.0, []
        for i in range(n_ref):
            v = vs[len(vs) // 2 + i]
            d = np.load(Path(tmp) / f"{len(vs) // 2 + i}.npy")[200:360, 150:310]
            K = v.K.copy()
            K[0, 2] -= 150
            K[1, 2] -= 200
            t = time.perf_counter()
            r0, c0, win = ortho_heights(d, K, v.R, v.C, GRID)
            t_ours += time.perf_counter() - t
            t = time.perf_counter()
            P = backproject(d, K, v.R, v.C).reshape(-1, 3)
            xs, ys = GRID.cell_centres()
            X, Y = np.meshgrid(xs[c0 : c0 + win.shape[1]], ys[r0 : r0 + win.shape[0]])
            ref = griddata(P[:, :2], P[:, 2], (X, Y), method="linear")
            t_grid += time.perf_counter() - t
            both = np.isfinite(win) & np.isfinite(ref)
            diffs.append(np.abs(win[both] - ref[both]).max())
    m = res["metrics"]
    mb = res["n_pairs"] * 12 / 2**20
    print(f"(ray-cast {len(vs)} true depth maps for the test data: {t_gen:.1f} s, not timed)")
    rows = [
        ("depth maps fused", f"{res['n_maps']} x {H}x{W} px", ""),
        ("(cell, height) pairs", f"{res['n_pairs'] / 1e6:.1f} M", f"{mb:.0f} MiB at 12 B/pair"),
        (
            "reprojection (ours, numba)",
            f"{res['t_reproj']:.1f} s",
            f"{1e3 * res['t_reproj'] / res['n_maps']:.0f} ms/map",
        ),
        (
            "reprojection ref. griddata",
            f"{1e3 * t_grid / n_ref:.0f} ms/crop",
            f"ratio {t_grid / max(t_ours, 1e-9):.1f}x slower; max |diff| {max(diffs) * 1e6:.2f} um",
        ),
        ("exact median + MAD (ours)", f"{res['t_median']:.1f} s", ""),
        (
            f"same, {res['n_q']} maps: ours / lexsort",
            f"{res['t_ours_q']:.1f} / {res['t_ref_median']:.1f} s",
            f"ratio {res['t_ref_median'] / res['t_ours_q']:.1f}x (lexsort: median only); "
            f"identical: {res['same']}",
        ),
        ("membrane fill", f"{res['t_fill']:.1f} s", f"{100 * res['filled']:.2f} % of grid"),
        (
            "total (reproj + median + fill)",
            f"{res['t_reproj'] + res['t_median'] + res['t_fill']:.1f} s",
            f"wall; CPU time incl. test-data noise {res['cpu_total']:.1f} s",
        ),
        ("peak memory (child RSS)", f"{res['maxrss_mib']:.0f} MiB", "target < 4096 MiB"),
        (
            "RMSE / after plane",
            f"{m['rmse'] * 1e3:.3f} / {m['rmse_plane'] * 1e3:.3f} mm",
            "usable 5 m x 5.1 m, target <= 1.5",
        ),
        ("median abs (plane)", f"{m['median_abs_plane'] * 1e3:.3f} mm", "target <= 0.5"),
        (
            "coverage / filled",
            f"{m['coverage']:.3f} / {100 * m['filled_fraction']:.2f} %",
            "target 1 / <= 2 %",
        ),
        ("seam ratio", f"{m['seam_ratio']:.3f}", "target <= 1.2"),
    ]
    table(rows)


def bench_blend():
    from nodes.fusion import blend as B
    from nodes.fusion.figures import diffusion_figure
    from nodes.fusion.metrics import inclusion_metrics

    print("\n== Blend: 600 m x 510 m site (0.3 m) into a 2 km tile of a 10 m base, n = 200")
    warm()
    xy = B.site_xy("IAU_2015:30135", -89.4427, -137.3979)
    base = S.synthetic_base(xy, size_m=12000.0, res=10.0, n_craters=40, seed=2)
    dem = GRID.raster(S.truth_raster(terrain(), GRID))
    t = time.perf_counter()
    inc = B.include_site(dem, base, -89.4427, -137.3979, 20.0, snapshots=(5, 25, 75))
    t_inc = time.perf_counter() - t
    u0, a = inc.u0.data.astype(np.float64), inc.a.data.astype(np.float64)
    t = time.perf_counter()
    ours, _ = B.anisotropic_diffusion(u0, a, 2.0, 200, 0.2)
    t_ours = time.perf_counter() - t
    t = time.perf_counter()
    ref = B.diffusion_reference(u0, a, 2.0, 200, 0.2)
    t_ref = time.perf_counter() - t
    diff = float(np.abs(ref - ours).max())
    t = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        idx = json.loads(B.write_tiles(tmp, inc, base, radius_m=6000.0).read_text())
    t_tiles = time.perf_counter() - t
    m = inclusion_metrics(inc)
    # the same on a plane + noise base (the paper's equations alone), and on sim.lunar's
    flat = S.synthetic_base(xy, size_m=12000.0, res=10.0, n_craters=0, seed=2)
    m0 = inclusion_metrics(B.include_site(dem, flat, -89.4427, -137.3979, 20.0, keep_plane=False))
    try:
        import sim.lunar as lunar

        sb = lunar.make_base_dem(-89.4427, -137.3979, size_m=6000.0)
        ms = {
            kp: inclusion_metrics(B.include_site(dem, sb, -89.4427, -137.3979, 20.0, keep_plane=kp))
            for kp in (True, False)
        }
    except ImportError:
        ms = None
    table(
        [
            (
                "include_site (place, eq. 3-5)",
                f"{t_inc:.1f} s",
                f"site tile {inc.site.shape[0]}x{inc.site.shape[1]}, blend {inc.blend.shape[0]}^2",
            ),
            ("eq. 3/4, n=200 (ours, numba)", f"{1e3 * t_ours:.0f} ms", ""),
            (
                "eq. 3/4 ref. numpy/scipy",
                f"{1e3 * t_ref:.0f} ms",
                f"ratio {t_ref / t_ours:.1f}x; max |diff| {diff:.1e} m",
            ),
            ("tiles + index (12 km)", f"{t_tiles:.1f} s", f"{len(idx['tiles'])} tiles"),
            (
                "slope error, plane+noise base",
                f"{m0['slope_error_deg']:.3f} deg",
                f"eq. 3-5 alone (keep_plane off); base {m0['slope_base_deg']:.2f} deg, "
                "target <= 0.1",
            ),
            ("slope error, cratered base", f"{m['slope_error_deg']:.3f} deg", "keep_plane on"),
            *(
                [
                    (
                        "slope error, sim.lunar base",
                        f"{ms[True]['slope_blend_error_deg']:.3f} deg",
                        f"keep_plane on; off: {ms[False]['slope_blend_error_deg']:.2f} deg of "
                        f"{ms[True]['slope_base_deg']:.2f}",
                    ),
                    ("noise reduction, sim.lunar", f"{ms[True]['noise_reduction']:.4f}", ""),
                ]
                if ms
                else []
            ),
            (
                "noise reduction (hp 2 cells)",
                f"{m0['noise_reduction']:.4f} / {m['noise_reduction']:.4f}",
                "plane+noise / cratered, target >= 0.9",
            ),
            ("detail error w-u_n-(v-mean v)", f"{m['detail_error']:.1e} m", "inside full mask"),
            (
                "border step / base relief",
                f"{m['border_step']:.2f} / {m['base_relief']:.2f} m",
                "step <= relief",
            ),
        ]
    )
    p = diffusion_figure(inc, OUT / "diffusion_steps.png")
    print(f"figure: {p.relative_to(ROOT)}")


def bench_figures():
    """Error maps, preview (nominal poses) and final (true poses), on the simulated testbed."""
    try:
        from sim.scenario import Scenario
    except ImportError:
        print("(sim.scenario not available: no error maps)")
        return
    from nodes.fusion.figures import error_maps
    from nodes.fusion.metrics import dem_metrics

    sc = Scenario(model=3, seed=1, scale="small")
    grid = DemGrid.from_dict(sc.plan.dem_grid)
    acc = {
        "preview (nominal poses)": MedianAccumulator(grid),
        "final (true poses)": MedianAccumulator(grid),
    }
    n = 0
    for k, x in enumerate(sc.plan.stations):
        for cam in sc.rig.cameras:
            h = cam.half()
            R, C = sc.true_pose(k, cam.name, x)
            d = S.corrupt(
                sc.true_depth(h.K, np.zeros(5), R, C, h.width, h.height),
                0.0005,
                0.01,
                n,
                invalid_fraction=0.02,
            )
            n += 1
            Rn, Cn = sc.nominal_pose(cam.name, x)
            acc["preview (nominal poses)"].add_window(*ortho_heights(d, h.K, Rn, Cn, grid))
            acc["final (true poses)"].add_window(*ortho_heights(d, h.K, R, C, grid))
    truth = sc.truth_dem()
    errs = {}
    print("\n== DEM error on sim.scenario model 3 'small' (true depth + noise/outliers)")
    rows = []
    for name, a in acc.items():
        f = a.fused()
        m = dem_metrics(f.height, truth, None, f.filled, f.edges, grid.res)
        errs[name] = f.height - truth
        rows.append(
            (
                name,
                f"RMSE {m['rmse'] * 1e3:.3f} mm",
                f"after plane {m['rmse_plane'] * 1e3:.3f}"
                f" mm, median abs {m['median_abs_plane'] * 1e3:.3f} mm, seam ratio "
                f"{m['seam_ratio']:.2f}",
            )
        )
    table(rows)
    p = error_maps(OUT / "dem_error_maps.png", errs)
    print(f"figure: {p.relative_to(ROOT)}")


def bench_with_stereo():
    """The DEM from real stereo depth maps (nodes.stereo on sim frames, true poses): the
    chain's accuracy at this point, and the stereo depth error in its own geometry."""
    try:
        from nodes.lib.debayer import bayer_to_gray_half
        from nodes.stereo.matcher import match_pair
        from nodes.stereo.pairs import along_track_pairs
        from sim.scenario import Scenario
    except ImportError as e:
        print(f"(no stereo section: {e})")
        return
    from nodes.fusion.metrics import dem_metrics

    sc = Scenario(model=3, seed=1, scale="small")
    grid = DemGrid.from_dict(sc.plan.dem_grid)
    z = (sc.plan.nominal_height - sc.plan.relief, sc.plan.nominal_height + sc.plan.relief)
    acc = MedianAccumulator(grid)
    errs = []
    t_fuse = 0.0
    for cam in sc.rig.cameras:
        h = cam.half()
        gray = {
            k: bayer_to_gray_half(sc.render(cam.name, k)["bayer"])
            for k in range(len(sc.plan.stations))
        }
        for a, b in along_track_pairs(range(len(sc.plan.stations))):
            Ra, Ca = sc.true_pose(a, cam.name)
            Rb, Cb = sc.true_pose(b, cam.name)
            ar = match_pair(gray[a], gray[b], h.K, h.dist, Ra, Ca, Rb, Cb, z).arrays
            H, W = ar["depth"].shape
            td = sc.true_depth(ar["K"], np.zeros(5), ar["R"], ar["C"], W, H)
            errs.append((ar["depth"] - td)[ar["valid"]])
            t = time.perf_counter()
            acc.add_window(
                *ortho_heights(ar["depth"], ar["K"], ar["R"], ar["C"], grid, ar["valid"])
            )
            t_fuse += time.perf_counter() - t
    f = acc.fused()
    m = dem_metrics(f.height, sc.truth_dem(), None, f.filled, f.edges, grid.res)
    depth_err = np.concatenate(errs)
    depth_err = depth_err[np.isfinite(depth_err)]
    med = float(np.median(depth_err))
    print(
        "\n== With the stereo matcher: sim.scenario model 3 'small', true poses, "
        f"{acc.n_fused} depth maps"
    )
    table(
        [
            (
                "stereo depth - true depth",
                f"median {med * 1e3:.2f} mm",
                f"MAD {np.median(np.abs(depth_err - med)) * 1e3:.2f} mm per depth map "
                "(its own geometry)",
            ),
            (
                "fused DEM - truth",
                f"RMSE {m['rmse'] * 1e3:.2f} mm",
                f"after plane {m['rmse_plane'] * 1e3:.2f} mm, median abs "
                f"{m['median_abs_plane'] * 1e3:.2f} mm, filled {100 * m['filled_fraction']:.2f} %, "
                f"seam ratio {m['seam_ratio']:.2f}",
            ),
            ("fusion time", f"{t_fuse:.2f} s", ""),
        ]
    )


def table(rows):
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    for a, b, c in rows:
        print(f"  {a:<{w0}}  {b:>{w1}}  {c}")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--child-fuse":
        print(json.dumps(child_fuse(sys.argv[2])))
        sys.exit(0)
    OUT.mkdir(parents=True, exist_ok=True)
    bench_dem()
    bench_blend()
    bench_figures()
    bench_with_stereo()
