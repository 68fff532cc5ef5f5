"""Benchmark of the stereo matcher (issue #6); prints tables, writes PNGs to out/bench/stereo.

1. Speed: regolab's Census + 8-path SGM (one thread, and its two sweeps in two threads)
   against OpenCV StereoSGBM MODE_HH (8 paths, cv2.setNumThreads(1)) and MODE_SGBM_3WAY
   (parallel, fewer paths) in one process, on the same pair and disparity range: Middlebury
   teddy at 64 disparities and a simulated testbed pair (680x512, half resolution) at 128.
   Best of N runs; numba's first-call compilation is done before any timing.
2. Accuracy: teddy bad-2.0 (non-occluded, invalid counted as bad) clean and with the right
   image distorted; the testbed pairs' depth error against the simulation's truth, in mm.
3. Memory: the peak resident size (VmHWM) of a child process that matches the
   680x512 pair at 128 disparities, and of one that only imports and loads.

Run: ``.venv/bin/python tests/bench/bench_stereo.py`` (about a minute, plus ~20 s to build
and render the testbed pair the first time; it is cached in out/bench/stereo).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
OUT = ROOT / "out" / "bench" / "stereo"

from nodes.stereo.matcher import invalidate_outside  # noqa: E402
from nodes.stereo.metrics import bad_pixels, distort, load_teddy  # noqa: E402
from nodes.stereo.sgm import MatchParams, match  # noqa: E402

REPEATS = 11


def best_times(fns, n=REPEATS, clock=time.perf_counter):
    """Best wall time of each function, the runs interleaved so that a load change on the
    shared machine hits all alike."""
    best = [float("inf")] * len(fns)
    for _ in range(n):
        for i, fn in enumerate(fns):
            t = clock()
            fn()
            best[i] = min(best[i], clock() - t)
    return best


def opencv_sgbm(mode, d0, nd, threads):
    bs = 5
    sg = cv2.StereoSGBM_create(
        minDisparity=d0,
        numDisparities=nd,
        blockSize=bs,
        P1=8 * bs * bs,
        P2=32 * bs * bs,
        disp12MaxDiff=1,
        uniquenessRatio=5,
        speckleWindowSize=50,
        speckleRange=2,
        mode=mode,
    )

    def run(L, R):
        cv2.setNumThreads(threads)
        d = sg.compute(L, R).astype(np.float32) / 16.0
        d[d < d0] = np.nan
        return d

    return run


def testbed_pair():
    """A rectified pair of the simulated testbed (medium scale: 1360x1024 sensors, 680x512
    half resolution), its rectification and the true depth; cached as .npz."""
    OUT.mkdir(parents=True, exist_ok=True)
    cache = OUT / "testbed_pairs_v2.npz"
    if cache.is_file():
        z = np.load(cache, allow_pickle=True)
        return list(z["pairs"])
    from nodes.lib.debayer import bayer_to_gray_half
    from nodes.stereo.rectify import rectify_pair
    from sim.scenario import Scenario

    sc = Scenario(model=3, seed=1, scale="medium")
    cam = sc.rig.cameras[1]
    half = cam.half()
    g, poses = {}, {}
    for st in (3, 4, 5):
        g[st] = bayer_to_gray_half(sc.render(cam.name, st)["bayer"])
        poses[st] = sc.true_pose(st, cam.name)
    pairs = []
    z0, rel = sc.plan.nominal_height, sc.plan.relief
    for a, b in ((3, 4), (3, 5)):
        rect = rectify_pair(half.K, half.dist, *poses[a], *poses[b], (half.width, half.height))
        L, R = rect.apply(g[a], g[b])
        d0, nd = rect.disparity_range(z0 - rel, z0 + rel)
        w, h = rect.size
        truth = sc.true_depth(rect.K, np.zeros(5), rect.R, rect.C_left, w, h)
        ml, mr = rect.footprints(g[a].shape)
        pairs.append(
            {
                "name": f"{cam.name}/{a}-{b}",
                "L": L,
                "R": R,
                "d0": d0,
                "nd": nd,
                "f": rect.focal,
                "B": rect.baseline,
                "truth": truth,
                "mask_l": ml,
                "mask_r": mr,
            }
        )
    np.savez(cache, pairs=np.array(pairs, dtype=object))
    return pairs


def colour(d, lo, hi):
    x = np.clip((np.nan_to_num(d, nan=lo) - lo) / max(hi - lo, 1e-9) * 255, 0, 255).astype(np.uint8)
    c = cv2.applyColorMap(x, cv2.COLORMAP_TURBO)
    c[~np.isfinite(d)] = 0
    return c


def error_map(err, scale):
    """Green small, red large error, black invalid, grey no truth."""
    e = np.clip(np.abs(np.nan_to_num(err, nan=0.0)) / scale, 0, 1)
    img = np.stack([np.zeros_like(e), 255 * (1 - e), 255 * e], -1).astype(np.uint8)
    img[np.isnan(err)] = 0
    return img


def peak_rss_child(code: str) -> float:
    """Peak resident size (MiB) of a fresh interpreter running ``code``: VmHWM, since
    ru_maxrss keeps the forking parent's peak across exec."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run(
        [
            sys.executable,
            "-c",
            code + "\nimport re\nprint(re.search(r'VmHWM:\\s+(\\d+)', "
            "open('/proc/self/status').read()).group(1))",
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    if r.returncode != 0:
        raise RuntimeError(r.stderr)
    return int(r.stdout.split()[-1]) / 1024.0


def main() -> int:
    OUT.mkdir(parents=True, exist_ok=True)
    L, R, gt, nocc = load_teddy()
    pairs = testbed_pair()
    big = pairs[0]
    p1, p2, p0 = MatchParams(), MatchParams(threads=2), MatchParams(subpixel_radius=0)
    cases = [
        ("teddy 450x375", L, R, 0, 64),
        (
            f"testbed {big['L'].shape[1]}x{big['L'].shape[0]}",
            big["L"],
            big["R"],
            big["d0"] - (128 - big["nd"]) // 2,
            128,
        ),
    ]
    ws: dict = {}
    print(f"\n== speed (best of {REPEATS}; ms; ratio = OpenCV time / regolab time)")
    print(
        "   reg 1t: one thread; reg 2t: the two sweeps side by side; reg SGM-sub: one thread,\n"
        "   sub-pixel from SGM's costs only (as OpenCV does; no window-cost refinement);\n"
        "   cpu: thread CPU time of the single-threaded runs, immune to a loaded machine"
    )
    print(
        f"{'pair':<19}{'disp':>5}{'reg 1t':>8}{'reg 2t':>8}{'SGM-sub':>8}{'HH 1t':>8}{'3WAY':>7}"
        f"{'HH/1t':>7}{'HH/2t':>7}{'HH/SGMsub':>10}{'3WAY/2t':>8}{'cpu HH/1t':>10}"
        f"{'cpu HH/SGMsub':>14}"
    )
    for name, a, b, d0, nd in cases:
        for p in (p1, p2, p0):
            match(a, b, nd, d0, p, ws)  # compiles (or loads the cache) and pages in
        hh = opencv_sgbm(cv2.STEREO_SGBM_MODE_HH, d0, nd, 1)
        w3 = opencv_sgbm(cv2.STEREO_SGBM_MODE_SGBM_3WAY, d0, nd, os.cpu_count() or 2)
        # each timed call is made within this iteration: the loop variables are its own
        t1, t2, t0, th, t3 = best_times(
            [
                lambda: match(a, b, nd, d0, p1, ws),  # noqa: B023
                lambda: match(a, b, nd, d0, p2, ws),  # noqa: B023
                lambda: match(a, b, nd, d0, p0, ws),  # noqa: B023
                lambda: hh(a, b),  # noqa: B023
                lambda: w3(a, b),  # noqa: B023
            ]
        )
        c1, c0, ch = best_times(
            [
                lambda: match(a, b, nd, d0, p1, ws),  # noqa: B023
                lambda: match(a, b, nd, d0, p0, ws),  # noqa: B023
                lambda: hh(a, b),  # noqa: B023
            ],
            clock=time.thread_time,
        )
        ms = [1e3 * t for t in (t1, t2, t0, th, t3)]
        print(
            f"{name:<19}{nd:>5}" + "".join(f"{m:>8.1f}" for m in ms[:4]) + f"{ms[4]:>7.1f}"
            f"{th / t1:>7.2f}{th / t2:>7.2f}{th / t0:>10.2f}{t3 / t2:>8.2f}{ch / c1:>10.2f}"
            f"{ch / c0:>14.2f}"
        )
    cv2.setNumThreads(os.cpu_count() or 2)

    print("\n== teddy bad-2.0, non-occluded, invalid counted as bad (%; valid-only; invalid share)")
    Rd = distort(R, seed=0)
    hh = opencv_sgbm(cv2.STEREO_SGBM_MODE_HH, 0, 64, 1)
    w3 = opencv_sgbm(cv2.STEREO_SGBM_MODE_SGBM_3WAY, 0, 64, 2)
    results = {}
    for name, fn in (
        ("regolab", lambda a, b: match(a, b, 64, 0, p1, ws)),
        ("OpenCV HH", hh),
        ("OpenCV 3WAY", w3),
    ):
        for kind, rr in (("clean", R), ("distorted", Rd)):
            d = fn(L, rr)
            m = bad_pixels(d, gt, nocc)
            results[(name, kind)] = d
            print(f"{name:<12}{kind:<10}{m['bad']:>7.2f}{m['bad_valid']:>8.2f}{m['invalid']:>8.2f}")
    d = results[("regolab", "clean")]
    err = np.where(nocc & np.isfinite(gt), d - gt, np.nan)
    err[nocc & np.isfinite(gt) & ~np.isfinite(d)] = 99.0
    fig = np.hstack([cv2.cvtColor(L, cv2.COLOR_GRAY2BGR), colour(d, 0, 60), error_map(err, 2.0)])
    cv2.imwrite(str(OUT / "teddy.png"), fig)

    print("\n== testbed depth error against the simulation's truth (mm; model 3, true poses)")
    print(
        f"{'pair':<14}{'B m':>6}{'disp':>9}{'valid %':>9}{'median|e|':>11}{'bias':>8}{'RMSE':>8}"
        f"{'p95|e|':>8}{'rmse 3-sigma-clipped':>22}"
    )
    for k, pr in enumerate(pairs):
        d = invalidate_outside(
            match(pr["L"], pr["R"], pr["nd"], pr["d0"], p1, ws), pr["mask_l"], pr["mask_r"]
        )
        depth = np.float32(pr["f"] * pr["B"]) / d
        e = (depth - pr["truth"]) * 1e3
        ok = np.isfinite(e)
        ev = e[ok]
        clip = ev[np.abs(ev - np.median(ev)) < 3 * 1.4826 * np.median(np.abs(ev - np.median(ev)))]
        print(
            f"{pr['name']:<14}{pr['B']:>6.3f}{pr['d0']:>5}+{pr['nd']:<3}{100 * ok.mean():>9.1f}"
            f"{np.median(np.abs(ev)):>11.2f}{np.median(ev):>8.2f}{np.sqrt(np.mean(ev**2)):>8.1f}"
            f"{np.percentile(np.abs(ev), 95):>8.1f}{np.sqrt(np.mean(clip**2)):>22.2f}"
        )
        fig = np.hstack(
            [
                cv2.cvtColor(pr["L"], cv2.COLOR_GRAY2BGR),
                colour(d, pr["d0"], pr["d0"] + pr["nd"]),
                error_map(e, 10.0),
            ]
        )
        cv2.imwrite(str(OUT / f"testbed_{k}.png"), fig)

    print("\n== peak memory, the testbed pair at 128 disparities (VmHWM of a child process, MiB)")
    load = (
        "import numpy as np\nfrom nodes.stereo.sgm import match, MatchParams\n"
        f"z = np.load({str(OUT / 'testbed_pairs_v2.npz')!r}, allow_pickle=True)['pairs'][0]\n"
        "L, R = z['L'], z['R']\n"
    )
    base = peak_rss_child(load + "match(L[:32, :64], R[:32, :64], 16)")
    one = peak_rss_child(load + "match(L, R, 128, 0)")
    two = peak_rss_child(load + "match(L, R, 128, 0, MatchParams(threads=2))")
    h, w = big["L"].shape
    print(
        f"imports + tiny match: {base:.0f}; + match 1 thread: {one:.0f} (volumes 3 H W D = "
        f"{3 * h * w * 128 / 2**20:.0f}); 2 threads: {two:.0f} "
        f"(5 H W D = {5 * h * w * 128 / 2**20:.0f})"
    )
    print(
        f"\nfigures: {OUT}/teddy.png, testbed_*.png "
        "(left image | disparity | error: green 0, red >= 2 px / 10 mm)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
