"""Orienting a set of frames from the images alone (the paper's chain, section 3.3).

Förstner points in every frame -> candidate matches by NCC in every overlapping frame,
searched along the span of the epipolar line that the nominal poses and the plan's relief
allow -> Gruen least-squares matching (affine + radiometric) -> per pair, five-point RANSAC
or homography by GRIC rejects false matches -> tracks anchored at their template frame,
triangulated with the nominal poses and checked in every further view (the triplet test) ->
robust rig bundle adjustment, datum from the axes and the calibration.

Also the preview pose: nominal pose and its covariance from the axis and beam uncertainty.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from scipy import ndimage

from nodes.lib.calibration import CameraModel
from nodes.orientation.bundle import bundle_adjust, pose_covariance
from nodes.orientation.foerstner import foerstner_points
from nodes.orientation.matching import lsm_refine, ncc_match
from nodes.orientation.relative import relative_orientation
from nodes.orientation.settings import OrientParams

if TYPE_CHECKING:
    from nodes.orientation.colmap_model import TieBlock

log = logging.getLogger("orientation")


@dataclass
class Frame:
    key: str  # "<station>/<camera>"
    station: int
    camera: str
    gray: np.ndarray  # (H, W) uint8, half resolution
    R: np.ndarray  # nominal rotation bin -> camera
    C: np.ndarray  # nominal centre, metres
    points: np.ndarray | None = None  # Förstner points (N, 2), filled by prepare_frame
    coef: np.ndarray | None = None  # cubic B-spline coefficients of gray, idem


@dataclass
class OrientationResult:
    keys: list[str]
    R: np.ndarray  # (F, 3, 3)
    C: np.ndarray  # (F, 3)
    covariance: np.ndarray  # (F, 6, 6) rotation vector (rad), centre (m)
    oriented: np.ndarray  # (F,) bool
    rms_px: np.ndarray  # (F,) reprojection RMS per frame
    n_points: np.ndarray  # (F,) observations per frame in the adjustment
    total_rms_px: float
    stats: dict = field(default_factory=dict)
    block: TieBlock | None = None  # what the final adjustment measured (colmap_model.py)


def preview_covariance(
    R: np.ndarray, C: np.ndarray, beam_pivot: np.ndarray | None, sigma_t: float, sigma_r_deg: float
) -> np.ndarray:
    """6x6 covariance (rotation vector rad, centre m) of a nominal pose: beam translation
    ``sigma_t`` and rotation ``sigma_r_deg`` per axis, the rotation acting about the beam's
    pivot (lever arm from the pivot to the camera); pivot None = at the camera."""
    sr = np.radians(sigma_r_deg)
    cov = np.zeros((6, 6))
    # a beam rotation w (bin frame) rotates the camera by R w in its own frame
    Rr = np.asarray(R, np.float64)
    cov[:3, :3] = Rr @ (np.eye(3) * sr**2) @ Rr.T
    cov[3:, 3:] = np.eye(3) * sigma_t**2
    if beam_pivot is not None:
        a = np.asarray(C, np.float64) - np.asarray(beam_pivot, np.float64)
        ax = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        cov[3:, 3:] += ax @ (np.eye(3) * sr**2) @ ax.T
        cov[3:, :3] = -ax @ (np.eye(3) * sr**2) @ Rr.T
        cov[:3, 3:] = cov[3:, :3].T
    return cov


def prepare_frame(frame: Frame, params: OrientParams | None = None) -> Frame:
    """The per-frame part of the work (Förstner points, spline coefficients), done in place
    so that the node can do it as each frame arrives, during the scan."""
    frame.points, frame.coef = frame_features(frame.gray, params or OrientParams())
    return frame


def frame_features(gray: np.ndarray, p: OrientParams) -> tuple[np.ndarray, np.ndarray]:
    """Förstner points of the (H, W) image, (N, 2) x, y in pixels, and its cubic B-spline
    coefficients, (H, W) float64."""
    xy, _ = foerstner_points(
        gray, sigma=p.sigma, max_points=p.max_points, grid=p.grid, border=p.half + 3
    )
    # templates are centred on pixels: no resampling of image 1
    return np.rint(xy), ndimage.spline_filter(gray.astype(np.float64), order=3)


def _prepared(frame: Frame, p: OrientParams) -> tuple[np.ndarray, np.ndarray]:
    """The frame's points and spline coefficients, computed into it if not yet."""
    if frame.points is None or frame.coef is None:
        frame.points, frame.coef = frame_features(frame.gray, p)
    return frame.points, frame.coef


def _rays_to_plane(cam: CameraModel, R, C, xy, z):
    n = cv2.undistortPoints(np.asarray(xy, np.float64).reshape(-1, 1, 2), cam.K, cam.dist).reshape(
        -1, 2
    )
    d = np.column_stack([n, np.ones(len(n))]) @ np.asarray(R)  # R^T applied to rows
    lam = (z - C[2]) / d[:, 2]
    return C + lam[:, None] * d


def _project(cam: CameraModel, R, C, X):
    rvec = cv2.Rodrigues(np.asarray(R, np.float64))[0]
    uv, _ = cv2.projectPoints(
        np.asarray(X, np.float64).reshape(-1, 3),
        rvec,
        -np.asarray(R) @ np.asarray(C),
        cam.K,
        cam.dist,
    )
    return uv.reshape(-1, 2)


def _normalised(cam: CameraModel, xy):
    return cv2.undistortPoints(
        np.asarray(xy, np.float64).reshape(-1, 1, 2), cam.K, cam.dist
    ).reshape(-1, 2)


def orient_frames(
    frames: list[Frame], cameras: dict[str, CameraModel], params: OrientParams | None = None
) -> OrientationResult:
    """Poses of ``frames`` from their images, the nominal poses as a start and datum.

    frames: the scan's frames (any order; all cameras of one station share the beam pose).
    cameras: name -> the half-resolution camera model of the frames' grid
    (``CameraModel.half()``), whose ``R_beam``/``C_beam`` are the rig calibration.
    Returns poses for every frame; a frame that could not be oriented keeps its nominal pose
    with ``oriented`` False.
    """
    p = params or OrientParams()
    if not frames:
        raise ValueError("orient_frames needs at least one frame")
    for f in frames:
        if f.camera not in cameras:
            raise ValueError(
                f"frame {f.key}: camera {f.camera!r} not in the calibration {sorted(cameras)}"
            )
        c = cameras[f.camera]
        if f.gray.shape != (c.height, c.width):
            raise ValueError(
                f"frame {f.key}: image {f.gray.shape} but camera {f.camera} is "
                f"{c.height}x{c.width} (half resolution expected)"
            )
    t0 = time.perf_counter()
    F = len(frames)
    cam_names = sorted(cameras)
    cam_list = [cameras[n] for n in cam_names]
    fc = np.array([cam_names.index(f.camera) for f in frames])
    fs = np.array([f.station for f in frames])
    Rn = np.array([np.asarray(f.R, np.float64) for f in frames])
    Cn = np.array([np.asarray(f.C, np.float64) for f in frames])

    prepared = [_prepared(f, p) for f in frames]
    pts = [xy for xy, _ in prepared]
    coef = [c for _, c in prepared]
    t_pts = time.perf_counter()

    obs_point, obs_frame, obs_xy = [], [], []
    n_track = 0
    pair_stats = []
    for i, fi in enumerate(frames):
        ci = cameras[fi.camera]
        xy1 = pts[i]
        if len(xy1) == 0:
            continue
        Xr = _rays_to_plane(ci, Rn[i], Cn[i], xy1, p.z_ref)
        Xlo = _rays_to_plane(ci, Rn[i], Cn[i], xy1, p.z_ref - p.relief)
        Xhi = _rays_to_plane(ci, Rn[i], Cn[i], xy1, p.z_ref + p.relief)
        track_of = np.arange(n_track, n_track + len(xy1))
        has = np.zeros(len(xy1), bool)
        for j, fj in enumerate(frames):
            if j == i:
                continue
            cj = cameras[fj.camera]
            pr = _project(cj, Rn[j], Cn[j], Xr)
            inside = (
                (pr[:, 0] >= p.half + 2)
                & (pr[:, 0] < cj.width - p.half - 3)
                & (pr[:, 1] >= p.half + 2)
                & (pr[:, 1] < cj.height - p.half - 3)
            )
            if inside.mean() < p.min_overlap:
                continue
            idx = np.flatnonzero(inside)
            plo = _project(cj, Rn[j], Cn[j], Xlo[idx])
            phi = _project(cj, Rn[j], Cn[j], Xhi[idx])
            centre = 0.5 * (plo + phi)
            radius = 0.5 * np.abs(phi - plo) + p.pose_px
            cand, score, ok = ncc_match(
                fi.gray, xy1[idx], fj.gray, centre, radius, p.half, p.min_ncc
            )
            idx, cand = idx[ok], cand[ok]
            if len(idx) < p.min_pair:
                continue
            # the local affine map between the frames on the reference plane starts LSM
            X1 = _rays_to_plane(ci, Rn[i], Cn[i], xy1[idx] + [1.0, 0.0], p.z_ref)
            X2 = _rays_to_plane(ci, Rn[i], Cn[i], xy1[idx] + [0.0, 1.0], p.z_ref)
            p0 = _project(cj, Rn[j], Cn[j], Xr[idx])
            A = np.stack(
                [_project(cj, Rn[j], Cn[j], X1) - p0, _project(cj, Rn[j], Cn[j], X2) - p0], axis=2
            )
            res = lsm_refine(
                fi.gray,
                xy1[idx],
                fj.gray,
                cand,
                p.half,
                affine_init=A,
                max_sigma_px=p.lsm_sigma_px,
                coef1=coef[i],
                coef2=coef[j],
            )
            idx, xy2 = idx[res.ok], res.xy2[res.ok]
            if len(idx) < p.min_pair:
                continue
            # relative orientation rejects what the geometry of the pair cannot explain
            n1, n2 = _normalised(ci, xy1[idx]), _normalised(cj, xy2)
            Rrel = Rn[j] @ Rn[i].T
            trel = -Rn[j] @ (Cn[j] - Cn[i])
            ro = relative_orientation(
                n1, n2, float(cj.K[0, 0]), p.gric_sigma_px, p.ransac_px, Rrel, trel
            )
            good = ro.inliers
            pair_stats.append((i, j, len(idx), int(good.sum()), ro.model))
            if good.sum() < p.min_pair:
                continue
            idx, xy2 = idx[good], xy2[good]
            obs_point.append(track_of[idx])
            obs_frame.append(np.full(len(idx), j))
            obs_xy.append(xy2)
            has[idx] = True
        # the anchor observation: the template centre itself
        anchored = np.flatnonzero(has)
        obs_point.append(track_of[anchored])
        obs_frame.append(np.full(len(anchored), i))
        obs_xy.append(xy1[anchored])
        n_track += len(xy1)
    t_match = time.perf_counter()
    stats: dict[str, Any] = {
        "n_frames": F,
        "points_s": t_pts - t0,
        "matching_s": t_match - t_pts,
        "pairs": len(pair_stats),
        "pairs_H": sum(1 for s in pair_stats if s[4] == "H"),
        "pairs_E": sum(1 for s in pair_stats if s[4] == "E"),
    }
    cov_prev = np.array(
        [preview_covariance(Rn[i], Cn[i], None, p.sigma_t, p.sigma_r_deg) for i in range(F)]
    )
    fallback = OrientationResult(
        [f.key for f in frames],
        Rn.copy(),
        Cn.copy(),
        cov_prev,
        np.zeros(F, bool),
        np.full(F, np.inf),
        np.zeros(F, int),
        np.inf,
        stats,
    )
    if not obs_point:
        log.warning("no tie points at all: no frame can be oriented")
        return fallback
    op = np.concatenate(obs_point)
    of = np.concatenate(obs_frame)
    oxy = np.concatenate(obs_xy)
    op, of, oxy, X0 = _triangulate_and_check(cam_list, fc, Rn, Cn, op, of, oxy, p.check_px)
    # frames and stations without enough observations stay out of the adjustment
    cnt = np.bincount(of, minlength=F)
    st_cnt = {s: cnt[fs == s].sum() for s in np.unique(fs)}
    use_f = np.array([st_cnt[fs[i]] >= p.min_points for i in range(F)])
    use_f &= _main_block(fs, op, of, use_f, p.min_points)
    if use_f.sum() == 0:
        log.warning("too few tie points: no frame can be oriented")
        return fallback
    fmap = -np.ones(F, int)
    fmap[use_f] = np.arange(use_f.sum())
    keep = use_f[of]
    op, of2, oxy = op[keep], fmap[of[keep]], oxy[keep]
    up, op2 = np.unique(op, return_inverse=True)
    X0 = X0[up]
    stats["observations"] = int(len(op2))
    stats["tie_points"] = int(len(up))
    t_ba0 = time.perf_counter()
    ba = bundle_adjust(
        cam_list,
        fs[use_f],
        fc[use_f],
        Rn[use_f],
        Cn[use_f],
        op2,
        of2,
        oxy,
        X0,
        sigma_C=p.sigma_t,
        sigma_R_deg=p.sigma_r_deg,
        covariance=False,
        solver_options={"num_threads": int(p.threads)},
    )
    stats["bundle_s"] = time.perf_counter() - t_ba0
    stats["bundle_report"] = ba.report
    stats["total_s"] = time.perf_counter() - t0
    R, C, cov = Rn.copy(), Cn.copy(), cov_prev.copy()
    oriented = np.zeros(F, bool)
    rms = np.full(F, np.inf)
    npts = np.zeros(F, int)
    ui = np.flatnonzero(use_f)
    R[ui], C[ui] = ba.R, ba.C
    rms[ui] = ba.frame_rms_px
    npts[ui] = ba.frame_points
    oriented[ui] = (ba.frame_points >= p.min_points) & (ba.frame_rms_px <= p.max_rms_px) & ba.usable
    # the covariance of a refined pose: its own measurement (tie points held) plus the datum
    # left by the axes, which the images cannot improve
    n_st = max(len(np.unique(fs[use_f])), 1)
    for k, i in enumerate(ui.tolist()):
        m = ba.inlier & (of2 == k)
        meas = pose_covariance(cam_list[fc[i]], R[i], C[i], ba.X[op2[m]], max(ba.rms_px, 0.01))
        dat = preview_covariance(
            R[i], C[i], None, p.sigma_t / np.sqrt(n_st), p.sigma_r_deg / np.sqrt(n_st)
        )
        cov[i] = dat + (meas if np.all(np.isfinite(meas)) else cov_prev[i])
    for i in np.flatnonzero(~oriented).tolist():
        R[i], C[i], cov[i] = Rn[i], Cn[i], cov_prev[i]
        log.warning(
            "frame %s cannot be oriented (%d tie points, rms %.3f px): nominal pose kept",
            frames[i].key,
            npts[i],
            rms[i],
        )
    from nodes.orientation.colmap_model import TieBlock

    block = TieBlock(cam_list, ui, fs[use_f], fc[use_f], op2, of2, oxy, ba.inlier, ba.X, ba.R, ba.C)
    return OrientationResult(
        [f.key for f in frames], R, C, cov, oriented, rms, npts, ba.rms_px, stats, block
    )


def _main_block(fs, op, of, use_f, min_links):
    """Frames of the largest set of stations tied together by at least ``min_links`` shared
    tie points: a station tied to nothing else would float freely in the adjustment."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    st = np.unique(fs)
    sidx = np.searchsorted(st, fs[of])
    m = use_f[of]
    pts, sidx = op[m], sidx[m]
    # station pairs that share a point
    order = np.lexsort((sidx, pts))
    pts, sidx = pts[order], sidx[order]
    a, b = [], []
    start = 0
    for k in range(1, len(pts) + 1):
        if k == len(pts) or pts[k] != pts[start]:
            u = np.unique(sidx[start:k])
            if len(u) > 1:
                ii, jj = np.meshgrid(u, u)
                a.append(ii.ravel())
                b.append(jj.ravel())
            start = k
    n = len(st)
    if not a:
        keep_st = np.zeros(n, bool)
        keep_st[np.argmax(np.bincount(np.searchsorted(st, fs[use_f]), minlength=n))] = True
        return keep_st[np.searchsorted(st, fs)]
    a, b = np.concatenate(a), np.concatenate(b)
    w = coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)).tocsr()
    w.data = (w.data >= min_links).astype(float)
    w.eliminate_zeros()
    ncomp, lab = connected_components(w, directed=False)
    sizes = np.bincount(lab, minlength=ncomp)
    return (lab == np.argmax(sizes))[np.searchsorted(st, fs)]


def _triangulate_and_check(cams, fc, R, C, op, of, xy, check_px):
    """Least-squares ray intersection of every track with the nominal poses; observations
    that miss by more than ``check_px`` are dropped (a third view checks a pair's match) and
    tracks are re-triangulated; tracks left with fewer than two views go."""
    for _ in range(2):
        up, inv = np.unique(op, return_inverse=True)
        X, ok = _intersect(cams, fc, R, C, inv, of, xy, len(up))
        err = np.full(len(op), np.inf)
        for i in np.unique(of):
            m = of == i
            err[m] = np.linalg.norm(_project(cams[fc[i]], R[i], C[i], X[inv[m]]) - xy[m], axis=1)
        good = ok[inv] & (err <= check_px)
        op, of, xy = op[good], of[good], xy[good]
        up2, cnt = np.unique(op, return_counts=True)
        multi = np.isin(op, up2[cnt >= 2])
        op, of, xy = op[multi], of[multi], xy[multi]
    X, _ = _intersect(cams, fc, R, C, op, of, xy, op.max() + 1 if len(op) else 0)
    return op, of, xy, X


def _intersect(cams, fc, R, C, pt, of, xy, P):
    """Points (P, 3) nearest, in the least-squares sense, to the rays of their observations
    (point index ``pt``, frame ``of``, pixel ``xy``); ok where two rays meet at an angle."""
    d = np.zeros((len(pt), 3))
    for i in np.unique(of):
        m = of == i
        n = _normalised(cams[fc[i]], xy[m])
        v = np.column_stack([n, np.ones(len(n))]) @ R[i]
        d[m] = v / np.linalg.norm(v, axis=1, keepdims=True)
    M = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    A = np.zeros((P, 3, 3))
    b = np.zeros((P, 3))
    np.add.at(A, pt, M)
    np.add.at(b, pt, np.einsum("nij,nj->ni", M, C[of]))
    ok = (np.bincount(pt, minlength=P) >= 2) & (np.abs(np.linalg.det(A)) > 1e-12)
    X = np.zeros((P, 3))
    X[ok] = np.linalg.solve(A[ok], b[ok][:, :, None])[:, :, 0]
    return X, ok
