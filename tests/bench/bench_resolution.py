"""Where the DEM's blur comes from (issue #14): the resolution after each stage of the chain.

    python tests/bench/bench_resolution.py --model 3 --seed 11 --scale medium [--variants ...]

One simulated scan (``sim.scenario``) is rendered once (true poses, the camera node's
half-resolution gray; cached in ``--cache``), then DEMs are made in this process with the
chain's own code and scored with ``nodes.fusion.metrics.resolution_figures`` against the
truth raster:

- ``truth``: the truth raster itself (the measure's ceiling: all kept);
- ``true depth``: every pair's true depth on its rectified reference grid (what a perfect
  matcher would give) through the same reprojection, median and hole fill as the fusion node;
- ``sgm``: the matcher with the stereo node's defaults on the true poses;
- after each matcher row, the same maps ``refined on the frames``: the fusion node's final
  step (``nodes.fusion.refine.refine_fused`` with the node's defaults) on every frame of the
  scan (``--no-refine``: not), and with ``--refine-passes 2 3``, with so many passes each;
- one row per ``--variants`` entry: the matcher with ``name=value,...`` changed (stereo
  node parameter names, e.g. ``census_width=7,census_height=5``).

``--clips 0 2.5``: each DEM also with the per-cell mean of the heights within 2.5 MAD of the
median instead of the median (0). ``--full``: the frames' full-resolution gray (OpenCV's
edge-aware demosaic), the full camera models and a DEM of half the plan's cell.

Prints a table (half-transfer wavelength, transfer at the issue's wavelengths, feature
ratios, RMSE after the plane, median |e|, matching CPU time without the JIT compile) with
the default matcher as the reference measured in the same run, and writes it as JSON with
``--json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from nodes.fusion.__main__ import PARAMS as FUSION_PARAMS  # noqa: E402
from nodes.fusion.__main__ import refine_settings  # noqa: E402
from nodes.fusion.dem import DemGrid, MedianAccumulator, ortho_heights  # noqa: E402
from nodes.fusion.metrics import KEEPS_AT_MM, dem_metrics, resolution_figures  # noqa: E402
from nodes.fusion.refine import View, refine_fused  # noqa: E402
from nodes.lib.debayer import bayer_to_gray_half, full_gray8  # noqa: E402
from nodes.lib.geotiff import Raster  # noqa: E402
from nodes.runtime.params import defaults  # noqa: E402
from nodes.stereo.__main__ import PARAMS as STEREO_PARAMS  # noqa: E402
from nodes.stereo.__main__ import match_params  # noqa: E402
from nodes.stereo.matcher import match_pair  # noqa: E402
from nodes.stereo.pairs import along_track_pairs  # noqa: E402
from nodes.stereo.rectify import rectify_pair  # noqa: E402
from sim.scenario import Scenario  # noqa: E402


def frames(sc: Scenario, cache: Path, full: bool = False) -> dict:
    """{(station, camera): (gray (h, w) uint8, R, C)} of every frame at its true pose: the
    camera node's half-resolution gray, or with ``full`` its full (``full_gray8``)."""
    tail = "_full_rggb" if full else ""  # the gray of full_gray8 (R + 2G + B) / 4
    f = cache / f"frames_m{sc.model}_s{sc.seed}_{sc.scale}{tail}.npz"
    if f.is_file():
        z = np.load(f)
        out: dict = {}
        for k in z.files:
            if k.endswith("|g"):
                st, cam = k[:-2].split("/")
                out[(int(st), cam)] = (z[k], z[k[:-2] + "|R"], z[k[:-2] + "|C"])
        return out
    out = {}
    arrays: dict[str, Any] = {}
    for k, x in enumerate(sc.plan.stations):
        for cam in sc.rig.cameras:
            bayer = sc.render(cam.name, k)["bayer"]
            g = full_gray8(bayer) if full else bayer_to_gray_half(bayer)
            R, C = sc.true_pose(k, cam.name, x)
            out[(k, cam.name)] = (g, R, C)
            key = f"{k}/{cam.name}"
            arrays[key + "|g"], arrays[key + "|R"], arrays[key + "|C"] = g, R, C
    cache.mkdir(parents=True, exist_ok=True)
    tmp = f.with_name(f.stem + ".part.npz")
    np.savez(tmp, **arrays)
    tmp.replace(f)
    return out


def pairs(sc: Scenario, gaps=(1, 2)) -> list[tuple[str, int, int]]:
    """(camera, station a, station b) as the scheduler makes them (reach 2), or of the
    station ``gaps`` given."""
    n = len(sc.plan.stations)
    return [
        (cam.name, a, b)
        for cam in sc.rig.cameras
        for a, b in along_track_pairs(range(n), max(gaps))
        if b - a in gaps
    ]


def accumulate(grid: DemGrid, maps) -> MedianAccumulator:
    """The fusion node's reprojection of (depth, K, R, C, valid) maps into the grid."""
    acc = MedianAccumulator(grid)
    for depth, K, R, C, valid in maps:
        acc.add_window(*ortho_heights(depth, K, R, C, grid, valid))
    return acc


def fuse(grid: DemGrid, maps, clips=(0.0,)) -> list[np.ndarray]:
    """The fusion node's reprojection, per-cell reduction and hole fill of (depth, K, R, C,
    valid): one DEM per ``clips`` value (0: the exact median; else the mean of the heights
    within clip MADs of it)."""
    acc = accumulate(grid, maps)
    return [acc.fused(c).height for c in clips]


def score(
    name: str, height: np.ndarray, truth: Raster, features, seconds: float = float("nan")
) -> dict:
    dem = Raster(height, truth.x0, truth.y_top, truth.res, "bin")
    r = resolution_figures(dem, truth, features)
    m = dem_metrics(dem, truth, res=truth.res)
    return {
        "stage": name,
        "half_transfer_mm": r["half_transfer_mm"],
        "keeps": r["keeps"],
        "stone_height_ratio_median": r["stone_height_ratio_median"],
        "stone_recall": r["stone_recall"],
        "crater_depth_ratio_median": r["crater_depth_ratio_median"],
        "n_stones": r["n_stones"],
        "n_craters": r["n_craters"],
        "rmse_plane_mm": m["rmse_plane"] * 1e3,
        "median_abs_mm": m["median_abs_plane"] * 1e3,
        "match_s": seconds,
    }


def fusion_label(clip: float) -> str:
    return f", clip {clip:g}" if clip else ""


def parse_variant(text: str) -> dict:
    """``name=value,...`` of stereo node parameters; ``gaps=2+3``: only the pairs of those
    station gaps (the scheduler's are 1+2)."""
    out = {}
    for item in text.split(","):
        k, _, v = item.partition("=")
        if k == "gaps":
            out[k] = tuple(int(g) for g in v.split("+"))
            continue
        if k not in STEREO_PARAMS:
            raise SystemExit(f"--variants: {k!r} is not a stereo node parameter")
        out[k] = STEREO_PARAMS[k].kind(v)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=int, default=3)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--scale", default="small")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/regolab-bench-resolution"))
    ap.add_argument("--variants", nargs="*", default=[])
    ap.add_argument("--skip-true", action="store_true", help="leave out the true-depth rows")
    ap.add_argument(
        "--no-refine", action="store_true", help="leave out the rows refined on the frames"
    )
    ap.add_argument(
        "--refine-passes",
        type=int,
        nargs="*",
        default=[],
        help="also the refinement with these numbers of passes (fusion.refine_passes)",
    )
    ap.add_argument("--json", type=Path)
    ap.add_argument(
        "--clips", type=float, nargs="*", default=[0.0], help="fusion: 0 median, k clipped mean"
    )
    ap.add_argument(
        "--full",
        action="store_true",
        help="match full-resolution gray (edge-aware demosaic) into a DEM of half the cell",
    )
    a = ap.parse_args(argv)
    sc = Scenario(model=a.model, seed=a.seed, scale=a.scale)
    g = sc.plan.dem_grid
    if a.full:
        g = g._replace(res=g.res / 2, rows=2 * g.rows, cols=2 * g.cols)
    grid = DemGrid.from_dict(g)
    truth = Raster(sc.truth_dem(g), g.x0, g.y_top, g.res, "bin")
    feats = sc.terrain.features
    t0 = time.perf_counter()
    fr = frames(sc, a.cache, a.full)
    print(
        f"model {a.model} seed {a.seed} {a.scale}: {len(fr)} frames "
        f"({time.perf_counter() - t0:.0f} s), {len(pairs(sc))} pairs",
        flush=True,
    )
    zr = (sc.plan.nominal_height - sc.plan.relief, sc.plan.nominal_height + sc.plan.relief)
    rows = [score("truth", truth.data, truth, feats)]
    stereo = defaults(STEREO_PARAMS)
    if a.full:  # the same search in twice the pixels
        stereo["margin_px"] *= 2
        stereo["max_disparities"] *= 2
    cam_of = {c.name: c if a.full else c.half() for c in sc.rig.cameras}
    if not a.skip_true:
        maps = []
        for cam, sa, sb in pairs(sc):
            h = cam_of[cam]
            (_, Rl, Cl), (_, Rr, Cr) = fr[(sa, cam)], fr[(sb, cam)]
            rect = rectify_pair(h.K, h.dist, Rl, Cl, Rr, Cr, (h.width, h.height))
            d = sc.true_depth(rect.K, np.zeros(5), rect.R, rect.C_left, h.width, h.height)
            maps.append((d, rect.K, rect.R, rect.C_left, np.isfinite(d)))
        for c, hgt in zip(a.clips, fuse(grid, maps, a.clips), strict=True):
            rows.append(score(f"true depth{fusion_label(c)}", hgt, truth, feats))
    print_rows(rows, header=True)
    for label, over in [("sgm (stereo node defaults)", {})] + [
        (v, parse_variant(v)) for v in a.variants
    ]:
        gaps = over.pop("gaps", (1, 2))
        mp = match_params({**stereo, **over})
        maps, secs = [], 0.0
        ws: dict = {}
        for i, (cam, sa, sb) in enumerate(pairs(sc, gaps)):
            h = cam_of[cam]
            (gl, Rl, Cl), (gr, Rr, Cr) = fr[(sa, cam)], fr[(sb, cam)]
            margin, most = stereo["margin_px"], stereo["max_disparities"]
            args = (gl, gr, h.K, h.dist, Rl, Cl, Rr, Cr, zr, mp, margin, most, ws)
            if i == 0:
                match_pair(*args)  # compiles the kernels: not part of the time
            t1 = time.process_time()
            ar = match_pair(*args).arrays
            secs += time.process_time() - t1
            maps.append((ar["depth"], ar["K"], ar["R"], ar["C"], ar["valid"]))
        for c, hgt in zip(a.clips, fuse(grid, maps, a.clips), strict=True):
            rows.append(score(label + fusion_label(c), hgt, truth, feats, secs))
            print_rows(rows[-1:])
        if not a.no_refine:  # the fusion node's final step, on every frame of the scan
            views = [View(g, cam_of[c].K, cam_of[c].dist, R, C) for (_, c), (g, R, C) in fr.items()]
            fused = accumulate(grid, maps).fused()
            node = refine_settings(defaults(FUSION_PARAMS)) or {}
            for passes in dict.fromkeys([node.get("passes", 1), *a.refine_passes]):
                t1 = time.perf_counter()
                refined = refine_fused(fused, grid, views, **{**node, "passes": passes})
                secs_r = time.perf_counter() - t1
                tail = "" if passes == 1 else f" ({passes} passes)"
                rows.append(
                    score(
                        label + ", refined on the frames" + tail, refined.height, truth, feats, secs
                    )
                )
                rows[-1]["refine_s"] = secs_r
                print_rows(rows[-1:])
                print(f"  (the refinement: {secs_r:.1f} s wall, {len(views)} frames)")
    print("\nall rows:")
    print_rows(rows, header=True)
    ref = next(r for r in rows if r["stage"].startswith("sgm"))
    for r in rows:
        if r["match_s"] == r["match_s"] and r is not ref:
            print(f"{r['stage']}: matching time {r['match_s'] / ref['match_s']:.2f}x the defaults'")
    if a.json:
        a.json.write_text(
            json.dumps({"model": a.model, "seed": a.seed, "scale": a.scale, "rows": rows}, indent=1)
        )
    return 0


def print_rows(rows, header=False):
    keys = [f"{w:g}" for w in KEEPS_AT_MM]
    if header:
        print(
            f"{'stage':62s} {'half mm':>7s} "
            + " ".join(f"{k + 'mm':>7s}" for k in keys)
            + f" {'stone':>6s} {'recall':>6s} {'crater':>6s} {'rmse':>6s} {'med':>6s}"
            + f" {'match s':>7s}"
        )
    for r in rows:
        print(
            f"{r['stage'][:62]:62s} {r['half_transfer_mm']:7.1f} "
            + " ".join(f"{r['keeps'][k]:7.2f}" for k in keys)
            + f" {r['stone_height_ratio_median']:6.2f} {r['stone_recall']:6.2f}"
            f" {r['crater_depth_ratio_median']:6.2f} {r['rmse_plane_mm']:6.2f}"
            f" {r['median_abs_mm']:6.2f} {r['match_s']:7.1f}",
            flush=True,
        )


if __name__ == "__main__":
    sys.exit(main())
