"""Is the fused site as good as the real terrain for navigation? The same descent, the same
poses and sun, rendered (a) from a run's tiles (the fused site) and (b) from the same tiles
with the simulation's true terrain in the site; feature tracking and a simple visual
odometry on both, and their figures side by side.

    python -m nodes.lander_camera.navigation RUN_DIR [--out DIR] [--frames 30] [--size 512] [--h0 400]

writes navigation.json (in --out, default RUN_DIR): per tile set (``fused``, ``truth``) the KLT track count
(features alive after every frame, summed), mean track length (frames), ORB matches per
frame pair (ratio test and RANSAC inliers), and the odometry (essential matrix between
consecutive frames, scale from the true step): rotation error per step (deg), translation
direction error per step (deg), and the drift: the end position's error over the path
length (%); and ``ratio`` = fused / truth of each figure (the target: within 10 %).

The true site: inside the fused DEM's footprint the site tile's heights get scale x
(truth - fused) of the run's ``truth/height.tif`` and ``dem/pel_dem.tif`` (the same bin grid),
placed through the index's ``site`` (bin centre, scale, heading); the blending into the
base around it is the fused tile's.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import cv2
import numpy as np

from nodes.lib.geotiff import read_raster, write_raster
from nodes.lib.run_folder import RunFolder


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
        p = p if p.is_absolute() else Path(index["_dir"]) / p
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
    path = out / "index.json"
    tmp = out / ".index.json.part"
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, path)
    return path


def klt_tracks(frames: list[np.ndarray], max_corners: int = 400) -> dict:
    """KLT (pyramidal Lucas-Kanade, forward-backward checked to 1 px) through the frames,
    new corners added where tracks were lost: (``matches`` per pair: (pts_a, pts_b)),
    ``alive`` per step, ``mean_length`` of the finished tracks (frames)."""
    lk = dict(
        winSize=(21, 21),
        maxLevel=4,
        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),
    )
    g = [cv2.normalize(f, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8) for f in frames]
    pts = cv2.goodFeaturesToTrack(g[0], max_corners, 0.01, 7)
    pts = np.zeros((0, 1, 2), np.float32) if pts is None else pts
    age = np.ones(len(pts))
    lengths, alive, matches = [], [], []
    for a, b in zip(g, g[1:]):
        if len(pts):
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(a, b, pts, None, **lk)
            back, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, nxt, None, **lk)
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


def orb_matches(frames: list[np.ndarray], K: np.ndarray) -> list[int]:
    """ORB matches per consecutive pair: Lowe's ratio 0.8, then the essential-matrix inliers."""
    orb = cv2.ORB_create(1000)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    g = [cv2.normalize(f, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8) for f in frames]
    feats = [orb.detectAndCompute(x, None) for x in g]
    out = []
    for (ka, da), (kb, db) in zip(feats, feats[1:]):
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
        pa = np.float32([ka[m.queryIdx].pt for m in good])
        pb = np.float32([kb[m.trainIdx].pt for m in good])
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
    for (pa, pb), qa, qb in zip(matches, poses, poses[1:]):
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
    drift = float(np.linalg.norm(C_est - poses[-1].C)) / max(path, 1e-9)
    return {
        "rotation_err_deg_median": float(np.median(rot_err)),
        "direction_err_deg_median": float(np.median(dir_err)),
        "end_position_drift_pct": 100.0 * drift,
        "path_m": path,
    }


def evaluate(frames: list[np.ndarray], K: np.ndarray, poses) -> dict:
    tr = klt_tracks(frames)
    orb = orb_matches(frames, K)
    vo = odometry(tr["matches"], K, poses)
    return {
        "klt_tracks": int(np.sum(tr["alive"])),
        "klt_mean_length": tr["mean_length"],
        "orb_matches_mean": float(np.mean(orb)),
        **vo,
    }


def main(argv=None) -> int:
    from .camera import PinholeCamera
    from .render import Renderer
    from .scene import load_scene, site_facing_azimuth
    from .trajectory import descent

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--h0", type=float, default=400.0)
    ap.add_argument("--sun-el", type=float, default=10.0)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    dest = a.out or a.run
    idx_f = RunFolder(a.run).tile_index
    idx_t = truth_tiles(a.run, dest / "navigation" / "truth_tiles")
    az = site_facing_azimuth(idx_f)
    cam = PinholeCamera.from_fov(a.size, a.size, 50.0)
    res = {
        "frames": a.frames,
        "size": a.size,
        "h0_m": a.h0,
        "sun": {"az_deg": az, "el_deg": a.sun_el},
    }
    poses = None
    for name, idx in (("fused", idx_f), ("truth", idx_t)):
        s = load_scene(idx, az, a.sun_el)
        if poses is None:
            site = np.array([s.site["x"], s.site["y"], 0.0])
            site[2] = float(s.height(site[0], site[1]))
            poses = descent(site, a.frames, a.h0, offset_m=0.3 * a.h0)
        r = Renderer(s, cam)
        frames = [r.render(q.R, q.C, q.t).image for q in poses]
        res[name] = evaluate(frames, cam.K, poses)
        print(name, json.dumps(res[name]))
    res["ratio"] = {
        k: (res["fused"][k] / res["truth"][k] if res["truth"][k] else None)
        for k in res["fused"]
        if k != "path_m"
    }
    out = dest / "navigation.json"
    tmp = out.with_name(".navigation.json.part")
    tmp.write_text(json.dumps(res, indent=1))
    os.replace(tmp, out)
    print("ratio fused/truth", json.dumps(res["ratio"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
