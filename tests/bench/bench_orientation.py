"""Benchmark of the orientation node (issue #5): accuracy against the simulation's truth and
against COLMAP's own incremental reconstruction of the same images, the final adjustment's
time, the streaming path's per-frame latency, and the LSM kernel against a scipy reference.

    .venv/bin/python tests/bench/bench_orientation.py [--scale medium|full] [--model 3]
        [--models 1,2,3,4,5] [--no-colmap] [--out out/bench]

The first run renders the scans (medium: a few minutes; full: ~10 min on a loaded machine).

Rendered scans are cached (``$REGOLAB_BENCH_CACHE``, default /tmp/regolab_bench_cache), so a
second run skips the renderer. Writes ``<out>/orientation_errors.png``: the residual pose
errors per station and camera.
"""

from __future__ import annotations

import argparse
import os
import pickle
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from nodes.orientation.evaluate import pose_errors, umeyama  # noqa: E402
from nodes.orientation.pipeline import Frame, OrientParams, orient_frames, preview_covariance  # noqa: E402

CACHE = Path(os.environ.get("REGOLAB_BENCH_CACHE", "/tmp/regolab_bench_cache"))


def load_scan(model: int, scale: str, seed: int = 1):
    CACHE.mkdir(parents=True, exist_ok=True)
    fn = CACHE / f"scan_m{model}_{scale}_s{seed}.pkl"
    if fn.exists():
        return pickle.loads(fn.read_bytes())
    from tests.orientation.synth import render_scan

    t = time.perf_counter()
    sc, frames, Rt, Ct, X, cams = render_scan(model, seed, scale)
    doc = dict(
        frames=frames,
        Rt=Rt,
        Ct=Ct,
        x=X,
        cams=cams,
        z_ref=sc.plan.nominal_height,
        relief=sc.plan.relief,
        render_s=time.perf_counter() - t,
    )
    tmp = fn.with_suffix(".tmp")
    tmp.write_bytes(pickle.dumps(doc))
    os.replace(tmp, fn)
    return doc


def colmap_reconstruct(scan: dict, threads: int = 2):
    """COLMAP's incremental mapper on the same gray frames, with the calibrated intrinsics
    held fixed; poses are returned for the frames it registered (None elsewhere)."""
    import cv2
    import pycolmap

    pycolmap.logging.minloglevel = 2  # COLMAP's progress log would bury the table
    work = Path(tempfile.mkdtemp(prefix="colmap_bench_"))
    try:
        img_dir = work / "images"
        img_dir.mkdir()
        names = []
        for f in scan["frames"]:
            name = f"{f.camera}/{f.station:03d}.png"
            (img_dir / f.camera).mkdir(exist_ok=True)
            cv2.imwrite(str(img_dir / name), f.gray)
            names.append(name)
        db = work / "db.db"
        t0 = time.perf_counter()
        ext = pycolmap.FeatureExtractionOptions()
        ext.num_threads = threads
        for cname, cam in scan["cams"].items():
            K, d = cam.K, cam.dist
            ro = pycolmap.ImageReaderOptions()
            ro.camera_model = "FULL_OPENCV"
            ro.camera_params = ",".join(
                str(v)
                for v in [
                    K[0, 0],
                    K[1, 1],
                    K[0, 2] + 0.5,
                    K[1, 2] + 0.5,
                    d[0],
                    d[1],
                    d[2],
                    d[3],
                    d[4],
                    0,
                    0,
                    0,
                ]
            )
            sub = [n for n in names if n.startswith(cname + "/")]
            pycolmap.extract_features(
                db,
                img_dir,
                image_names=sub,
                camera_mode=pycolmap.CameraMode.SINGLE,
                reader_options=ro,
                extraction_options=ext,
                device=pycolmap.Device.cpu,
            )
        mo = pycolmap.FeatureMatchingOptions()
        mo.num_threads = threads
        pycolmap.match_exhaustive(db, matching_options=mo, device=pycolmap.Device.cpu)
        opts = pycolmap.IncrementalPipelineOptions()
        opts.ba_refine_focal_length = False
        opts.ba_refine_extra_params = False
        opts.ba_refine_principal_point = False
        opts.num_threads = threads
        opts.multiple_models = False
        recs = pycolmap.incremental_mapping(db, img_dir, work / "sparse", options=opts)
        elapsed = time.perf_counter() - t0
        if not recs:
            return None, elapsed, 0.0
        rec = max(recs.values(), key=lambda r: r.num_reg_images())
        poses: list[tuple[np.ndarray, np.ndarray] | None] = [None] * len(names)
        for im in rec.images.values():
            if not im.has_pose:
                continue
            M = im.cam_from_world().matrix()
            R = M[:, :3]
            poses[names.index(im.name)] = (R, -R.T @ M[:, 3])
        # COLMAP's reprojection error is in its own pixel units (same as ours)
        return poses, elapsed, float(rec.compute_mean_reprojection_error())
    finally:
        shutil.rmtree(work, ignore_errors=True)


def lsm_reference(img1, xy1, img2, xy2, half=7, max_iter=20, tol=1e-3):
    """Vectorised numpy/scipy Gauss-Newton LSM (the same model), the speed reference."""
    from scipy import ndimage

    g1, g2 = img1.astype(float), img2.astype(float)
    dy, dx = np.mgrid[-half : half + 1, -half : half + 1].astype(float)
    dx, dy = dx.ravel(), dy.ravel()
    c1, c2 = ndimage.spline_filter(g1), ndimage.spline_filter(g2)
    gy, gx = np.gradient(g2)
    cgx, cgy = ndimage.spline_filter(gx), ndimage.spline_filter(gy)

    def s(c, x, y):
        return ndimage.map_coordinates(c, [y.ravel(), x.ravel()], order=3, prefilter=False).reshape(
            x.shape
        )

    tpl = s(c1, xy1[:, :1] + dx, xy1[:, 1:] + dy)
    n = len(xy1)
    A = np.tile(np.eye(2), (n, 1, 1))
    t = xy2.astype(float).copy()
    r = np.tile([0.0, 1.0], (n, 1))
    act = np.ones(n, bool)
    for _ in range(max_iter):
        i = np.flatnonzero(act)
        if not len(i):
            break
        x = t[i, :1] + A[i, 0, :1] * dx + A[i, 0, 1:] * dy
        y = t[i, 1:] + A[i, 1, :1] * dx + A[i, 1, 1:] * dy
        g, ggx, ggy = s(c2, x, y), s(cgx, x, y), s(cgy, x, y)
        sc = r[i, 1:]
        J = np.stack(
            [
                sc * ggx * dx,
                sc * ggx * dy,
                sc * ggy * dx,
                sc * ggy * dy,
                sc * ggx,
                sc * ggy,
                np.ones_like(g),
                g,
            ],
            2,
        )
        v = tpl[i] - (r[i, :1] + sc * g)
        d = np.linalg.solve(
            np.einsum("kmi,kmj->kij", J, J), np.einsum("kmi,km->ki", J, v)[..., None]
        )[..., 0]
        A[i] += d[:, :4].reshape(-1, 2, 2)
        t[i] += d[:, 4:6]
        r[i] += d[:, 6:]
        act[i[np.abs(d[:, 4:6]).max(1) < tol]] = False
    return t


def bench_lsm(scan):
    from nodes.orientation.foerstner import foerstner_points
    from nodes.orientation.matching import lsm_refine

    f1, f2 = scan["frames"][0], scan["frames"][len(scan["cams"])]  # along-track neighbours
    xy, _ = foerstner_points(f1.gray, max_points=400, grid=5, border=20)
    xy = np.rint(xy)
    # a start from our own pass, so that both solvers face the same problem
    from nodes.orientation.matching import ncc_match

    cand, _, ok = ncc_match(
        f1.gray, xy, f2.gray, xy + [0, -0.2 * f1.gray.shape[0]], radius=(30, 30)
    )
    xy, cand = xy[ok], cand[ok]
    lsm_refine(f1.gray, xy[:5], f2.gray, cand[:5])  # numba compile outside the timing
    t = time.perf_counter()
    ours = lsm_refine(f1.gray, xy, f2.gray, cand)
    t_ours = time.perf_counter() - t
    t = time.perf_counter()
    ref = lsm_reference(f1.gray, xy, f2.gray, cand)
    t_ref = time.perf_counter() - t
    d = np.abs(ours.xy2[ours.ok] - ref[ours.ok]).max(axis=1)
    return len(xy), t_ours, t_ref, float(np.median(d)) if len(d) else np.nan


def bench_streaming(scan, n=30):
    """Per-frame work of the node (decode aside): until the preview pose is out (covariance,
    preview.json rewrite, atomic), then the frame's share of the final work done at once
    (Förstner points, spline coefficients)."""
    from nodes.orientation.pipeline import prepare_frame
    from nodes.orientation.poses_file import write_poses

    d = Path(tempfile.mkdtemp(prefix="orient_stream_"))
    preview = {}
    t_prev, t_prep = [], []
    try:
        for k in range(n):
            f0 = scan["frames"][k % len(scan["frames"])]
            f = Frame(f0.key, f0.station, f0.camera, f0.gray, f0.R, f0.C)
            t = time.perf_counter()
            cov = preview_covariance(f.R, f.C, np.r_[f.C[0], 0.0, f.C[2]], 0.002, 0.02)
            preview[f.key] = {"R": f.R, "C": f.C, "oriented": False}
            write_poses(d / "preview.json", preview)
            t_prev.append(time.perf_counter() - t)
            t = time.perf_counter()
            prepare_frame(f)
            t_prep.append(time.perf_counter() - t)
            assert cov.shape == (6, 6)
    finally:
        shutil.rmtree(d, ignore_errors=True)
    return np.median(t_prev), np.max(t_prev), np.median(t_prep)


def plot_errors(path, scan, R, C, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    Rt, Ct = scan["Rt"], scan["Ct"]
    e = pose_errors(R, C, Rt, Ct)
    n = pose_errors([f.R for f in scan["frames"]], [f.C for f in scan["frames"]], Rt, Ct)
    st = np.array([f.station for f in scan["frames"]])
    cams = sorted(scan["cams"])
    fc = np.array([cams.index(f.camera) for f in scan["frames"]])
    fig, ax = plt.subplots(2, 2, figsize=(12, 7), sharex=True)
    for k, name in enumerate(cams):
        m = fc == k
        for a, key, ref in (
            (ax[0, 0], "rot_deg_aligned", n),
            (ax[1, 0], "centre_mm_aligned", n),
            (ax[0, 1], "rot_deg", n),
            (ax[1, 1], "centre_mm", n),
        ):
            a.plot(st[m], e[key][m] * (1000 if "rot" in key else 1), "o-", label=f"{name} refined")
            a.plot(
                st[m],
                ref[key][m] * (1000 if "rot" in key else 1),
                "x:",
                alpha=0.5,
                label=f"{name} nominal",
            )
    ax[0, 0].set_ylabel("rotation error, mdeg")
    ax[1, 0].set_ylabel("centre error, mm")
    ax[0, 0].set_title("after the similarity alignment")
    ax[0, 1].set_title("before alignment (datum from the axes)")
    for a in ax.ravel():
        a.set_yscale("log")
        a.grid(True, alpha=0.3)
    ax[1, 0].set_xlabel("station")
    ax[1, 1].set_xlabel("station")
    ax[0, 1].legend(fontsize=7, ncol=2)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def row(name, e, rms, extra=""):
    return (
        f"| {name:<26} | {e['rot_rms_deg_aligned']:9.5f} | {e['centre_rms_mm_aligned']:8.3f} | "
        f"{e['rot_rms_deg']:9.5f} | {e['centre_rms_mm']:8.3f} | {rms:8.4f} | {extra}"
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", default="medium")
    ap.add_argument("--model", type=int, default=3)
    ap.add_argument(
        "--models", default="1,2,3,4,5", help="models for the small-scale accuracy table"
    )
    ap.add_argument("--no-colmap", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "out" / "bench"))
    a = ap.parse_args(argv)
    hdr = (
        "| run                        | rot° (al) | cen mm(al)| rot° raw  | cen mm raw "
        "| reproj px | notes\n"
        "|----------------------------|-----------|-----------|-----------|------------"
        "|-----------|------"
    )

    print(
        "## orientation accuracy vs truth, all models "
        "(small scale; targets 0.002°, 0.3 mm, 0.1 px)\n"
    )
    print(hdr)
    for m in [int(v) for v in a.models.split(",") if v]:
        s = load_scan(m, "small")
        r = orient_frames(
            s["frames"], s["cams"], OrientParams(z_ref=s["z_ref"], relief=s["relief"])
        )
        e = pose_errors(r.R, r.C, s["Rt"], s["Ct"])
        n = pose_errors([f.R for f in s["frames"]], [f.C for f in s["frames"]], s["Rt"], s["Ct"])
        print(
            row(
                f"model {m} regolab",
                e,
                r.total_rms_px,
                f"{r.oriented.sum()}/{len(r.oriented)} oriented, "
                f"E/H pairs {r.stats['pairs_E']}/{r.stats['pairs_H']}",
            )
        )
        print(row(f"model {m} nominal", n, np.nan))
    sys.stdout.flush()

    s = load_scan(a.model, a.scale)
    print(
        f"\n## {a.scale} scan, model {a.model}: {len(s['frames'])} frames "
        f"(render {s['render_s']:.0f} s, cached)\n"
    )
    print(hdr)
    r = orient_frames(s["frames"], s["cams"], OrientParams(z_ref=s["z_ref"], relief=s["relief"]))
    e = pose_errors(r.R, r.C, s["Rt"], s["Ct"])
    n = pose_errors([f.R for f in s["frames"]], [f.C for f in s["frames"]], s["Rt"], s["Ct"])
    print(
        row(
            "regolab",
            e,
            r.total_rms_px,
            f"{r.oriented.sum()}/{len(r.oriented)} oriented, {r.stats['observations']} obs",
        )
    )
    print(row("nominal (axes)", n, np.nan))
    t_colmap = np.nan
    if not a.no_colmap:
        poses, t_colmap, crms = colmap_reconstruct(s)
        if poses is None:
            print("| COLMAP incremental         | failed: no model")
        else:
            idx = [i for i, p in enumerate(poses) if p is not None]
            Rc = np.array([poses[i][0] for i in idx])
            Cc = np.array([poses[i][1] for i in idx])
            # COLMAP's gauge is arbitrary: a similarity to the truth is its datum
            sc_, Q, d = umeyama(Cc, s["Ct"][idx])
            ec = pose_errors(Rc @ Q.T, sc_ * Cc @ Q.T + d, s["Rt"][idx], s["Ct"][idx])
            print(
                row(
                    "COLMAP incremental",
                    ec,
                    crms,
                    f"{len(idx)}/{len(poses)} registered, raw = after its sim3 to truth",
                )
            )
    print("\n## time\n\n| what | regolab | reference | ratio |\n|---|---|---|---|")
    print(
        f"| final adjustment, {len(s['frames'])} frames (points+matching+BA) "
        f"| {r.stats['total_s']:.1f} s "
        f"| COLMAP incremental {t_colmap:.1f} s | {t_colmap / r.stats['total_s']:.2f} |"
    )
    print(
        f"| of which matching / bundle "
        f"| {r.stats['matching_s']:.1f} s / {r.stats['bundle_s']:.2f} s | | |"
    )
    npts, t_o, t_r, agree = bench_lsm(s)
    print(
        f"| LSM, {npts} points | {t_o * 1e3:.1f} ms | numpy/scipy {t_r * 1e3:.1f} ms "
        f"| {t_r / t_o:.1f} "
        f"(median diff {agree:.1e} px) |"
    )
    med, mx, prep = bench_streaming(s)
    print(
        f"| streaming: frame in -> preview pose out "
        f"| {med * 1e3:.2f} ms median, {mx * 1e3:.2f} ms max | | |"
    )
    print(f"| streaming: then per-frame points + splines | {prep * 1e3:.0f} ms median | | |")
    png = Path(a.out) / "orientation_errors.png"
    plot_errors(
        png, s, r.R, r.C, f"orientation: residual pose errors, model {a.model}, {a.scale} scan"
    )
    print(f"\nplot: {png}")


if __name__ == "__main__":
    main()
