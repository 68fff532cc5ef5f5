"""Is the fused site as good as the real terrain for navigation? The same descent, the same
poses and sun, rendered (a) from a run's tiles (the fused site) and (b) from the same tiles
with the simulation's true terrain in the site; feature tracking and a simple visual
odometry on both, and their figures side by side.

    python -m nodes.lander_camera.navigation RUN_DIR [--out DIR] [--frames 200] [--size 256]
        [--h0 400] [--descents 4]

writes navigation.json (in --out, default RUN_DIR): per tile set (``fused``, ``truth``)
the KLT track count (features alive after every frame, summed), mean track length
(frames), ORB matches per frame pair (ratio test and RANSAC inliers), and the odometry
(essential matrix between consecutive frames, scale from the true step): rotation error
per step (deg), translation direction error per step (deg), the drift over stretches of a
tenth of the descent (KITTI's relative translation error, %: ``relative_drift_pct``) and
the end position's error over the path length (%, reported, not compared: one draw of a
random walk); and ``ratio`` = fused / truth of each compared figure,
``worst_deviation_pct`` the largest |ratio - 1| (the target: within 10 %); and
navigation_frames.png, the first descent's frames at four altitudes on both sites side by
side. The run's report (``nodes.report.build``) shows both.

The frames should come as a navigation camera takes them, close enough for tracks to last
(the default 200 from 400 m to 2 m zoom 2.7 % a frame); with a few dozen, the zoom between
frames outruns the KLT window, tracks die within a frame or two, and every figure measures
the tracker's losses instead of the site (README, "Measured by its use").

The true site: inside the fused DEM's footprint the site tile's heights get scale x
(truth - fused) of the run's ``truth/height.tif`` and ``dem/pel_dem.tif`` (the same bin grid),
placed through the index's ``site`` (bin centre, scale, heading); the blending into the
base around it is the fused tile's.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from nodes.lib.geotiff import read_raster, write_raster
from nodes.lib.run_folder import RunFolder
from nodes.runtime.atomic import replaced_when_complete, write_text


def bin_coords(site: dict, X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bin-frame metres of CRS points (the inverse of ``nodes.fusion.blend.bin_to_crs``)."""
    h = math.radians(float(site.get("heading_deg", 0.0)))
    ch, sh = math.cos(h), math.sin(h)
    k = float(site["scale"])
    dx, dy = (X - site["x"]) / k, (Y - site["y"]) / k
    return site["bin_centre"][0] + dx * ch - dy * sh, site["bin_centre"][1] + dx * sh + dy * ch


def truth_tiles(run: Path, out: Path) -> Path:
    """A copy of ``run``'s tile index in ``out`` whose site tiles (the highest priority) hold
    the true terrain inside the fused DEM's footprint; the other tiles are the run's."""
    from .scene import load_index, sample_bilinear

    folder = RunFolder(run)
    index = load_index(folder.tile_index)
    site = index["site"]
    dem = read_raster(folder.dem_raster("pel_dem"))
    truth = read_raster(folder.truth_height)
    if dem.shape != truth.shape or abs(dem.res - truth.res) > 1e-12:
        raise ValueError(f"dem {dem.shape} and truth {truth.shape} are not on one grid")
    diff = (truth.data - dem.data).astype(np.float32)
    top = max(int(t["priority"]) for t in index["tiles"])
    out.mkdir(parents=True, exist_ok=True)
    tiles = []
    for t in index["tiles"]:
        p = Path(t["path"])
        # absolute: the new index lies elsewhere, and a relative run folder (out=out/pel)
        # would otherwise be read against it
        p = (p if p.is_absolute() else Path(index["_dir"]) / p).resolve()
        t = dict(t)
        if int(t["priority"]) == top:
            r = read_raster(p, scale=float(t.get("scale", 1.0)))
            xs, ys = r.cell_centres()
            X, Y = np.meshgrid(xs, ys)
            bx, by = bin_coords(site, X, Y)
            cx, cy = dem.cell_centres()
            d = sample_bilinear(diff, float(cx[0]), float(cy[0]), dem.res, bx, by)
            ok = np.isfinite(d) & np.isfinite(r.data)
            r.data = np.where(ok, r.data + float(site["scale"]) * d, r.data).astype(np.float32)
            name = "truth_" + p.name
            write_raster(out / name, r)
            t["path"], t["scale"] = name, 1.0
        else:
            t["path"] = str(p)
        tiles.append(t)
    doc = {k: v for k, v in index.items() if not k.startswith("_")}
    doc["tiles"] = tiles
    return write_text(out / "index.json", json.dumps(doc, indent=1))


def stretch8(frame: np.ndarray) -> np.ndarray:
    """A frame stretched to 8 bits between its own minimum and maximum, as the trackers
    take it (idempotent: a frame already stretched comes back the same)."""
    return cv2.normalize(frame, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def klt_tracks(g: list[np.ndarray], max_corners: int = 400) -> dict:
    """KLT (pyramidal Lucas-Kanade, forward-backward checked to 1 px) through the 8-bit
    frames ``g`` (``stretch8``), new corners added where tracks were lost: (``matches`` per
    pair: (pts_a, pts_b)), ``alive`` per step, ``mean_length`` of the finished tracks
    (frames)."""
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)

    def lk(a, b, p):
        return cv2.calcOpticalFlowPyrLK(
            a, b, p, None, winSize=(21, 21), maxLevel=4, criteria=criteria
        )

    pts = cv2.goodFeaturesToTrack(g[0], max_corners, 0.01, 7)
    pts = np.zeros((0, 1, 2), np.float32) if pts is None else pts
    age = np.ones(len(pts))
    lengths, alive, matches = [], [], []
    for a, b in zip(g[:-1], g[1:], strict=True):
        if len(pts):
            nxt, st, _ = lk(a, b, pts)
            back, st2, _ = lk(b, a, nxt)
            good = (
                (st.ravel() == 1)
                & (st2.ravel() == 1)
                & (np.linalg.norm((back - pts).reshape(-1, 2), axis=1) < 1.0)
            )
        else:
            nxt, good = pts, np.zeros(0, bool)
        matches.append((pts[good].reshape(-1, 2), nxt[good].reshape(-1, 2)))
        lengths += list(age[~good])
        pts, age = nxt[good], age[good] + 1
        alive.append(int(good.sum()))
        if len(pts) < max_corners // 2:
            mask = np.full(b.shape, 255, np.uint8)
            for x, y in pts.reshape(-1, 2):
                cv2.circle(mask, (int(x), int(y)), 7, 0, -1)
            new = cv2.goodFeaturesToTrack(b, max_corners - len(pts), 0.01, 7, mask=mask)
            if new is not None:
                pts = np.concatenate([pts, new.astype(np.float32)])
                age = np.concatenate([age, np.ones(len(new))])
    lengths += list(age)
    return {
        "matches": matches,
        "alive": alive,
        "mean_length": float(np.mean(lengths)) if lengths else 0.0,
    }


def orb_matches(g: list[np.ndarray], K: np.ndarray) -> list[int]:
    """ORB matches per consecutive pair of the 8-bit frames ``g`` (``stretch8``): Lowe's
    ratio 0.8, then the essential-matrix inliers."""
    orb = cv2.ORB.create(1000)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    feats = [orb.detectAndCompute(x, None) for x in g]
    out = []
    for (ka, da), (kb, db) in zip(feats[:-1], feats[1:], strict=True):
        if da is None or db is None or len(ka) < 8 or len(kb) < 8:
            out.append(0)
            continue
        good = [
            m
            for m, n in (p for p in bf.knnMatch(da, db, k=2) if len(p) == 2)
            if m.distance < 0.8 * n.distance
        ]
        if len(good) < 8:
            out.append(len(good))
            continue
        pa = np.array([ka[m.queryIdx].pt for m in good], np.float32)
        pb = np.array([kb[m.trainIdx].pt for m in good], np.float32)
        try:
            _, inl = cv2.findEssentialMat(pa, pb, K, cv2.RANSAC, 0.999, 1.0)
        except cv2.error:  # degenerate points (a flat, featureless frame)
            inl = None
        out.append(int(inl.sum()) if inl is not None else 0)
    return out


def odometry(matches, K: np.ndarray, poses) -> dict:
    """Visual odometry from the KLT matches: per step the relative pose of the essential
    matrix (RANSAC, 1 px), scaled by the true step length; errors against the true poses."""
    rot_err, dir_err = [], []
    C_est = np.asarray(poses[0].C, float).copy()
    R_est = np.asarray(poses[0].R, float).copy()
    path = 0.0
    track = [(R_est.copy(), C_est.copy())]
    for (pa, pb), qa, qb in zip(matches, poses[:-1], poses[1:], strict=True):
        R_rel_true = qb.R @ qa.R.T
        step = np.asarray(qb.C, float) - np.asarray(qa.C, float)
        path += float(np.linalg.norm(step))
        ok = False
        if len(pa) >= 8:
            try:
                E, inl = cv2.findEssentialMat(pa, pb, K, cv2.RANSAC, 0.999, 1.0)
                if E is not None and E.shape == (3, 3):
                    _, R_rel, t_rel, _ = cv2.recoverPose(E, pa, pb, K, mask=inl)
                    ok = True
            except cv2.error:  # degenerate points: the step is lost
                pass
        if not ok:  # lost: the step is not estimated
            R_rel, t_rel = np.eye(3), np.zeros((3, 1))
        ang = np.degrees(np.arccos(np.clip((np.trace(R_rel @ R_rel_true.T) - 1) / 2, -1, 1)))
        rot_err.append(float(ang))
        # camera b's centre in a's frame: C_b - C_a = -R_b^T t (x_b = R_rel x_a + t)
        d_true = qa.R @ step
        d_est = -(R_rel.T @ t_rel).ravel()
        n1, n2 = np.linalg.norm(d_true), np.linalg.norm(d_est)
        dir_err.append(
            float(np.degrees(np.arccos(np.clip(d_true @ d_est / (n1 * n2), -1, 1))))
            if n2 > 0
            else 180.0
        )
        # chain: the estimated step in the scene, scaled to the true length
        R_b = R_rel @ R_est
        C_est = C_est + (R_est.T @ (d_est / n2 * n1) if n2 > 0 else 0.0)
        R_est = R_b
        track.append((R_est.copy(), C_est.copy()))
    drift = float(np.linalg.norm(C_est - poses[-1].C)) / max(path, 1e-9)
    return {
        "rotation_err_deg_median": float(np.median(rot_err)),
        "direction_err_deg_median": float(np.median(dir_err)),
        "relative_drift_pct": relative_drift_pct(track, poses),
        "end_position_drift_pct": 100.0 * drift,
        "path_m": path,
    }


def relative_drift_pct(track, poses, window: int | None = None) -> float:
    """The odometry's drift as KITTI's benchmark measures it: over every stretch of
    ``window`` steps (default a tenth of the descent, at least 2), the error of the
    estimated displacement in the stretch's first camera frame over the stretch's true path,
    averaged over all stretches (per cent). One end position is a single draw of a random
    walk; the mean over the stretches is a figure two descents agree on.

    track: per frame the estimated (R, C), bin -> camera rotation and centre; poses: the
    true ones (``.R``, ``.C``)."""
    n = len(poses)
    w = max(2, (n - 1) // 10) if window is None else int(window)
    if n <= w:
        return float("nan")
    C_true = np.array([np.asarray(q.C, float) for q in poses])
    step = np.linalg.norm(np.diff(C_true, axis=0), axis=1)
    errs = []
    for i in range(n - w):
        j = i + w
        length = float(step[i:j].sum())
        if length <= 0:
            continue
        d_true = np.asarray(poses[i].R, float) @ (C_true[j] - C_true[i])
        R_i, C_i = track[i]
        d_est = R_i @ (track[j][1] - C_i)
        errs.append(float(np.linalg.norm(d_est - d_true)) / length)
    return 100.0 * float(np.mean(errs)) if errs else float("nan")


def evaluate(frames: list[np.ndarray], K: np.ndarray, poses) -> dict:
    """The figures of one rendering of a descent (``FIGURES``) and ``klt_alive``, the KLT
    tracks alive after each frame pair. Deterministic: OpenCV's RANSAC draws from its own
    generator, seeded here, so that the figures do not depend on what ran before."""
    cv2.setRNGSeed(0)
    g = [stretch8(f) for f in frames]
    tr = klt_tracks(g)
    orb = orb_matches(g, K)
    vo = odometry(tr["matches"], K, poses)
    return {
        "klt_tracks": int(np.sum(tr["alive"])),
        "klt_mean_length": tr["mean_length"],
        "orb_matches_mean": float(np.mean(orb)),
        **vo,
        "klt_alive": [int(x) for x in tr["alive"]],
    }


NAVIGATION_JSON = "navigation.json"  # in the run folder, beside report.json
NAVIGATION_FRAMES = "navigation_frames.png"  # beside it: the first descent, both sites
# where in the first descent its frames are shown (shares of the frames: high to low)
FRAME_SHARES = (0.15, 0.35, 0.6, 0.85)
# the figures compared between the fused site and the truth (the target: within 10 %)
FIGURES = (
    "klt_tracks",
    "klt_mean_length",
    "orb_matches_mean",
    "rotation_err_deg_median",
    "direction_err_deg_median",
    "relative_drift_pct",
)
TARGET_PCT = 10.0


def compare(fused: dict, truth: dict) -> dict:
    """``ratio`` fused / truth of each of ``FIGURES`` (1 where both are 0, None where only
    the truth's is) and ``worst_deviation_pct``, the largest |ratio - 1| in per cent (None
    if no ratio)."""
    ratio = {
        k: (fused[k] / truth[k] if truth[k] else (1.0 if fused[k] == 0 else None)) for k in FIGURES
    }
    dev = [abs(r - 1.0) * 100.0 for r in ratio.values() if r is not None]
    return {
        "ratio": ratio,
        "worst_deviation_pct": max(dev) if dev else None,
        "target_pct": TARGET_PCT,
    }


def mean_figures(runs: list[dict]) -> dict:
    """The figures of several descents of one site: each the mean over them (the end drift,
    path and every ``FIGURES`` entry), ``klt_alive`` the mean frame by frame, and
    ``per_descent`` the figures of each."""
    keys = [k for k in runs[0] if k != "klt_alive"]
    out: dict = {k: float(np.mean([r[k] for r in runs])) for k in keys}
    out["klt_tracks"] = int(round(out["klt_tracks"]))
    out["klt_alive"] = np.mean([r["klt_alive"] for r in runs], axis=0).round(1).tolist()
    out["per_descent"] = [{k: r[k] for k in FIGURES} for r in runs]
    return out


def approach_azimuths(n: int, first: float = 200.0) -> list[float]:
    """``n`` approach azimuths (deg) spread evenly around the site, the first ``first``."""
    if n < 1:
        raise ValueError(f"the navigation check needs at least one descent, got {n}")
    return [float((first + k * 360.0 / n) % 360.0) for k in range(n)]


def evaluate_run(
    run: Path,
    dest: Path | None = None,
    frames: int = 200,
    size: int = 256,
    h0: float = 400.0,
    sun_el: float = 10.0,
    fused_scene=None,
    descents: int = 4,
) -> dict:
    """The navigation evaluation of a run folder (``tiles/``, ``dem/pel_dem.tif``,
    ``truth/height.tif``): the same descents (``descents`` of them, from approach azimuths
    spread around the site, each ``frames`` frames from ``h0`` m, ``size`` px square, 50
    deg) under the same sun (facing the site's slope, ``sun_el`` deg high) rendered from
    the fused site and from the true one; per site the mean of each figure over the descents
    (one descent's figures move by tens of per cent with its approach; README). Writes
    ``navigation.json`` into ``dest`` (default ``run``) and returns it. ``fused_scene``: the
    run's tiles already loaded (relit, not reloaded)."""
    from .camera import PinholeCamera
    from .render import Renderer
    from .scene import load_scene, relight, site_facing_azimuth
    from .trajectory import descent

    run = Path(run)
    dest = Path(dest) if dest is not None else run
    azimuths = approach_azimuths(descents)
    idx_f = RunFolder(run).tile_index
    idx_t = truth_tiles(run, dest / "navigation" / "truth_tiles")
    az = site_facing_azimuth(idx_f)
    cam = PinholeCamera.from_fov(size, size, 50.0)
    res: dict = {
        "frames": frames,
        "size": size,
        "h0_m": h0,
        "approach_az_deg": azimuths,
        "sun": {"az_deg": az, "el_deg": sun_el},
    }
    paths = None
    runs: dict = {}
    picks = sorted({min(frames - 1, int(f * frames)) for f in FRAME_SHARES})
    shown: dict = {}  # per site the first descent's frames at ``picks``
    # OpenCV's tracking and matching let go of the GIL: one descent is tracked while the
    # next one renders
    with ThreadPoolExecutor(max_workers=2) as pool:
        for name, idx in (("fused", idx_f), ("truth", idx_t)):
            if name == "fused" and fused_scene is not None:
                s = relight(fused_scene, az, sun_el)
            else:
                s = load_scene(idx, az, sun_el)
            if paths is None:  # the fused site's ground, so that both sites fly the same poses
                site = np.array([s.site["x"], s.site["y"], 0.0])
                site[2] = float(s.height(site[0], site[1]))
                paths = [
                    descent(site, frames, h0, offset_m=0.3 * h0, approach_az_deg=a)
                    for a in azimuths
                ]
            r = Renderer(s, cam)
            runs[name] = []
            for k, poses in enumerate(paths):
                g = [stretch8(r.render(q.R, q.C, q.t).image) for q in poses]
                if k == 0:
                    shown[name] = [g[i] for i in picks]
                runs[name].append(pool.submit(evaluate, g, cam.K, poses))
            del r, s
        for name in runs:
            res[name] = mean_figures([f.result() for f in runs[name]])
    assert paths is not None  # set by the first site
    res["altitudes_m"] = [float(q.altitude_m) for q in paths[0]]
    res.update(compare(res["fused"], res["truth"]))
    frames_picture(
        shown["fused"],
        shown["truth"],
        [res["altitudes_m"][i] for i in picks],
        dest / NAVIGATION_FRAMES,
    )
    write_text(dest / NAVIGATION_JSON, json.dumps(res, indent=1))
    return res


def frames_picture(fused: list, truth: list, altitudes_m: list, path: Path) -> Path:
    """The same frames of a descent side by side, the fused site (left) and the true one
    (right), a row per altitude (labelled): what the trackers see on each. fused, truth:
    8-bit frames (h, w), equal in number to ``altitudes_m``."""
    if not (len(fused) == len(truth) == len(altitudes_m) > 0):
        raise ValueError(
            f"{len(fused)} fused, {len(truth)} true frames and {len(altitudes_m)} altitudes"
        )
    h, w = fused[0].shape
    gap = max(2, w // 64)
    rows = []
    for a, b, alt in zip(fused, truth, altitudes_m, strict=True):
        row = np.hstack([a, np.full((h, gap), 255, np.uint8), b])
        for x, text in ((4, f"fused {alt:.0f} m"), (w + gap + 4, f"truth {alt:.0f} m")):
            for colour, thick in ((0, 3), (255, 1)):  # outlined: legible on any ground
                cv2.putText(row, text, (x, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, thick)
        rows.append(row)
        rows.append(np.full((gap, row.shape[1]), 255, np.uint8))
    with replaced_when_complete(path, keep_suffix=True) as tmp:
        if not cv2.imwrite(str(tmp), np.vstack(rows[:-1])):
            raise OSError(f"cannot write {tmp}")
    return path


def navigation_figure(doc: dict, path: Path) -> Path:
    """The report's picture of a ``navigation.json``: each figure fused / truth against the
    target band (with the spread of the single descents' ratios), and the KLT tracks alive
    frame by frame for both renderings."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    names = list(doc["ratio"])
    vals = [doc["ratio"][k] if doc["ratio"][k] is not None else np.nan for k in names]
    t = doc.get("target_pct", TARGET_PCT) / 100.0
    a.axhspan(1.0 - t, 1.0 + t, color="tab:green", alpha=0.2, label=f"target +-{t * 100:g} %")
    a.axhline(1.0, color="k", lw=0.8)
    ok = [abs(v - 1.0) <= t if np.isfinite(v) else False for v in vals]
    a.bar(range(len(names)), vals, color=["tab:green" if o else "tab:red" for o in ok])
    per_f, per_t = doc["fused"].get("per_descent"), doc["truth"].get("per_descent")
    if per_f and per_t and len(per_f) == len(per_t) > 1:  # the spread of single descents
        r = np.array(
            [
                [f[k] / t_[k] if t_.get(k) else np.nan for k in names]
                for f, t_ in zip(per_f, per_t, strict=True)
            ]
        )
        with warnings.catch_warnings():  # a figure no descent has: no bar, no warning
            warnings.simplefilter("ignore", RuntimeWarning)
            lo, hi = np.nanmin(r, axis=0), np.nanmax(r, axis=0)
        a.errorbar(
            range(len(names)),
            vals,
            yerr=[np.clip(np.array(vals) - lo, 0, None), np.clip(hi - np.array(vals), 0, None)],
            fmt="none",
            ecolor="k",
            capsize=4,
            label=f"single descents (min .. max of {len(per_f)})",
        )
    a.set_xticks(range(len(names)), [k.replace("_", " ") for k in names], rotation=30, ha="right")
    a.set_ylabel("fused / truth")
    a.set_title("navigation figures, fused site against the true one")
    a.legend(loc="best", fontsize=8)
    alt = doc.get("altitudes_m", [])[1:]
    for name, style in (("fused", "-"), ("truth", "--")):
        alive = doc[name].get("klt_alive", [])
        x = alt[: len(alive)] if len(alt) >= len(alive) else range(1, len(alive) + 1)
        b.plot(list(x), alive, style, label=name)
    if len(alt) >= len(doc["fused"].get("klt_alive", [])):
        b.set_xscale("log")
        b.invert_xaxis()
        b.set_xlabel("altitude (m)")
    else:
        b.set_xlabel("frame")
    b.set_ylabel("KLT tracks alive (mean over the descents)")
    n = len(doc.get("approach_az_deg", [0]))
    b.set_title(
        f"{n} descent{'s' if n > 1 else ''} of {doc['frames']} frames from {doc['h0_m']:g} m, "
        f"sun {doc['sun']['el_deg']:g} deg"
    )
    b.legend()
    fig.tight_layout()
    try:
        with replaced_when_complete(path, keep_suffix=True) as tmp:
            fig.savefig(tmp, dpi=90)
    finally:
        plt.close(fig)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--h0", type=float, default=400.0)
    ap.add_argument("--sun-el", type=float, default=10.0)
    ap.add_argument("--descents", type=int, default=4)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    res = evaluate_run(a.run, a.out, a.frames, a.size, a.h0, a.sun_el, descents=a.descents)
    for name in ("fused", "truth"):
        print(name, json.dumps({k: res[name][k] for k in FIGURES}))
    print("ratio fused/truth", json.dumps(res["ratio"]))
    print(f"worst deviation {res['worst_deviation_pct']:.1f} % (target {TARGET_PCT:g} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
