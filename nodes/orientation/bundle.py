"""Robust bundle adjustment of a rig scan with Ceres (through pycolmap).

The model is the beam's: at each station the cameras move together, their poses on the beam
fixed by the rig calibration (pycolmap's rig with constant ``sensor_from_rig``); the unknowns
are one rigid pose per station and the tie points. The residuals are reprojection errors in
pixels under a Cauchy loss; the intrinsics are the calibration's and stay fixed. The gauge is
one held station (the constant rig baselines fix the scale); optionally the nominal centres
enter as pycolmap position priors instead (see ``use_priors``).

The datum (origin, orientation; the scale is the calibration's, through the rig's baseline)
is then set by the rigid transform that best fits the stations to their nominal poses, centres
and rotations both weighted by the axis uncertainty, so that poses are comparable with truth.

Conventions: poses are (R bin -> camera, C camera centre in the bin frame), OpenCV pixels
(centres at integers); pycolmap puts pixel centres at +0.5, added on the way in and out.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pycolmap

from nodes.lib.calibration import CameraModel


@dataclass
class BundleResult:
    R: np.ndarray  # (F, 3, 3) refined rotations bin -> camera
    C: np.ndarray  # (F, 3) refined centres, metres
    X: np.ndarray  # (P, 3) tie points, metres
    residuals: np.ndarray  # (N, 2) reprojection residuals of the observations, pixels
    inlier: np.ndarray  # (N,) bool, observations kept in the final adjustment
    rms_px: float  # RMS of the kept residuals (both coordinates), pixels
    frame_rms_px: np.ndarray  # (F,) per frame
    frame_points: np.ndarray  # (F,) kept observations per frame
    covariance: np.ndarray  # (F, 6, 6) rotation vector (rad), centre (m); NaN if unknown
    usable: bool
    report: str


def _rigid(R: np.ndarray, C: np.ndarray) -> pycolmap.Rigid3d:
    R = np.asarray(R, np.float64)
    return pycolmap.Rigid3d(np.column_stack([R, -R @ np.asarray(C, np.float64)]))


def _pose(T: pycolmap.Rigid3d) -> tuple[np.ndarray, np.ndarray]:
    M = T.matrix()
    R = M[:, :3]
    return R, -R.T @ M[:, 3]


def _colmap_camera(cam: CameraModel, camera_id: int) -> pycolmap.Camera:
    K, d = cam.K, cam.dist
    params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, d[0], d[1], d[2], d[3], d[4], 0, 0, 0]
    return pycolmap.Camera(
        camera_id=camera_id, model="FULL_OPENCV", width=cam.width, height=cam.height, params=params
    )


def sensor_from_rig(cameras: list[CameraModel], k: int) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of camera ``k`` in the rig frame, that of camera 0 (the reference sensor), from
    their poses on the beam."""
    R0, t0 = cameras[0].R_beam, -cameras[0].R_beam @ cameras[0].C_beam
    Rk, tk = cameras[k].R_beam, -cameras[k].R_beam @ cameras[k].C_beam
    R = Rk @ R0.T
    return R, tk - R @ t0


def rig_reconstruction(
    cameras: list[CameraModel],
    fs: np.ndarray,
    fc: np.ndarray,
    rig_R: dict,
    rig_t: dict,
    names: list[str],
    xy: np.ndarray,
    op: np.ndarray,
    of: np.ndarray,
    used: np.ndarray,
    X: np.ndarray,
) -> tuple[pycolmap.Reconstruction, dict[int, int]]:
    """A pycolmap reconstruction of a rig scan: one camera per rig camera, the rig (camera 0
    the reference, the others held on the beam), one frame per station (``rig_R``/``rig_t``
    station -> rig_from_world), image ``i`` (``names[i]``) of station ``fs[i]`` and camera
    ``fc[i]`` with its ``used`` observations as keypoints (``xy`` in OpenCV's convention),
    and a 3-D point (``X[p]``) per tie point seen in two images or more. Returns it and the
    point id of each such tie point."""
    F = len(fs)
    rec = pycolmap.Reconstruction()
    for k, cam in enumerate(cameras):
        rec.add_camera(_colmap_camera(cam, k + 1))
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, 1))
    for k in range(1, len(cameras)):
        Rs, ts = sensor_from_rig(cameras, k)
        rig.add_sensor(
            pycolmap.sensor_t(pycolmap.SensorType.CAMERA, k + 1),
            pycolmap.Rigid3d(np.column_stack([Rs, ts])),
        )
    rec.add_rig(rig)
    stations = np.unique(fs)
    for s in stations:
        fr = pycolmap.Frame(frame_id=int(s) + 1, rig_id=1)
        fr.rig_from_world = pycolmap.Rigid3d(np.column_stack([rig_R[s], rig_t[s]]))
        for i in np.flatnonzero(fs == s).tolist():
            fr.add_data_id(
                pycolmap.data_t(
                    pycolmap.sensor_t(pycolmap.SensorType.CAMERA, int(fc[i]) + 1), int(i) + 1
                )
            )
        rec.add_frame(fr)
    obs_idx = [np.flatnonzero(used & (of == i)) for i in range(F)]
    for i in range(F):
        im = pycolmap.Image(
            name=names[i], keypoints=xy[obs_idx[i]] + 0.5, camera_id=int(fc[i]) + 1, image_id=i + 1
        )
        im.frame_id = int(fs[i]) + 1
        rec.add_image(im)
    for s in stations:
        rec.register_frame(int(s) + 1)
    # tracks: observation -> (image, point2D index)
    p2d = np.empty(len(op), int)
    for i in range(F):
        p2d[obs_idx[i]] = np.arange(len(obs_idx[i]))
    uidx = np.flatnonzero(used)
    order = uidx[np.argsort(op[uidx], kind="stable")]
    pts, starts = np.unique(op[order], return_index=True)
    ends = np.append(starts[1:], len(order))
    pid_of = {}
    for p, a, b in zip(pts, starts, ends, strict=True):
        sel = order[a:b]
        if len(np.unique(of[sel])) < 2:
            continue
        tr = pycolmap.Track()
        for o in sel:
            tr.add_element(int(of[o]) + 1, int(p2d[o]))
        pid_of[int(p)] = rec.add_point3D(X[p], tr)
    return rec, pid_of


def bundle_adjust(
    cameras: list[CameraModel],
    frame_station: np.ndarray,
    frame_camera: np.ndarray,
    R_init: np.ndarray,
    C_init: np.ndarray,
    obs_point: np.ndarray,
    obs_frame: np.ndarray,
    obs_xy: np.ndarray,
    X_init: np.ndarray,
    C_prior: np.ndarray | None = None,
    sigma_C: float = 0.002,
    sigma_R_deg: float = 0.02,
    loss_scale_px: float = 0.5,
    reject_sigma: float = 4.0,
    rounds: int = 3,
    datum: bool = True,
    min_reject_px: float = 0.1,
    solver_options: dict | None = None,
    R_prior: np.ndarray | None = None,
    max_iterations: int = 100,
    covariance: bool = True,
    use_priors: bool = False,
) -> BundleResult:
    """Adjust station poses and tie points of a rig scan.

    cameras: the rig's camera models at the resolution of ``obs_xy`` (e.g. ``half()``).
    frame_station: (F,) int station index of each frame; frame_camera: (F,) int index into
    ``cameras``. All frames of one station must share the rig pose: their initial poses are
    taken from the first frame of the station and the calibration. R_init (F, 3, 3),
    C_init (F, 3): initial poses (nominal). obs_point, obs_frame: (N,) int the tie point and
    frame of each observation; obs_xy: (N, 2) its pixel position (OpenCV's convention);
    X_init: (P, 3) initial tie points in metres. C_prior: (F, 3) prior centres (default
    C_init) with std ``sigma_C`` metres; R_prior (default R_init) with ``sigma_R_deg``
    enters only the datum fit. loss_scale_px: Cauchy scale of the first round; later rounds
    use 3 robust sigmas of the previous residuals. After each adjustment, observations
    beyond ``reject_sigma`` robust sigmas (and at least ``min_reject_px``) are dropped and
    the adjustment re-run, ``rounds`` times in all. use_priors: the nominal centres enter the
    adjustment as pycolmap pose priors; off by default, because pycolmap's pose-prior
    adjuster first aligns the block to the priors by a similarity, which rescales the rig;
    the station nearest the middle of the scan is held instead, and the datum fit sets
    origin and orientation.
    """
    fs = np.asarray(frame_station, int)
    fc = np.asarray(frame_camera, int)
    R_init = np.asarray(R_init, np.float64)
    C_init = np.asarray(C_init, np.float64)
    op = np.asarray(obs_point, int)
    of = np.asarray(obs_frame, int)
    xy = np.asarray(obs_xy, np.float64)
    X = np.asarray(X_init, np.float64).copy()
    F = len(fs)
    if fc.shape != (F,) or R_init.shape != (F, 3, 3) or C_init.shape != (F, 3):
        raise ValueError(
            f"frame arrays disagree: stations {fs.shape}, cameras {fc.shape}, "
            f"R_init {R_init.shape}, C_init {C_init.shape} (want F={F})"
        )
    if not (op.shape == of.shape == (len(xy),)) or xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(
            f"observation arrays disagree: point {op.shape}, frame {of.shape}, xy {xy.shape}"
        )
    if X.ndim != 2 or X.shape[1] != 3 or (len(op) and (op.max() >= len(X) or op.min() < 0)):
        raise ValueError(f"X_init must be (P, 3) covering every obs_point, got {X.shape}")
    if len(of) and (of.max() >= F or of.min() < 0):
        raise ValueError("obs_frame refers to a frame that does not exist")
    if fc.min() < 0 or fc.max() >= len(cameras):
        raise ValueError("frame_camera refers to a camera that does not exist")
    C_prior = C_init if C_prior is None else np.asarray(C_prior, np.float64)
    R_prior = R_init if R_prior is None else np.asarray(R_prior, np.float64)

    inlier = np.ones(len(op), bool)
    stations = np.unique(fs)
    gauge_station = stations[len(stations) // 2]
    R_cur, C_cur = R_init.copy(), C_init.copy()
    # the rig pose of a station from its first frame:
    # cam0_from_world = (sensor_from_rig)^-1 o cam_from_world
    rig_R = {}
    rig_t = {}
    for s in stations:
        i = np.flatnonzero(fs == s)[0]
        Rs, ts = sensor_from_rig(cameras, fc[i])
        Rc = R_cur[i]
        tc = -Rc @ C_cur[i]
        rig_R[s] = Rs.T @ Rc
        rig_t[s] = Rs.T @ (tc - ts)
    report = []
    usable = False
    cov_out = np.full((F, 6, 6), np.nan)
    loss_scale = loss_scale_px
    for rnd in range(rounds):
        used = inlier
        rec, pid_of = rig_reconstruction(
            cameras, fs, fc, rig_R, rig_t, [f"f{i}" for i in range(F)], xy, op, of, used, X
        )
        opts = pycolmap.BundleAdjustmentOptions()
        opts.refine_focal_length = False
        opts.refine_principal_point = False
        opts.refine_extra_params = False
        opts.refine_sensor_from_rig = False
        opts.print_summary = False
        opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
        opts.ceres.loss_function_scale = loss_scale

        opts.ceres.solver_options.max_num_iterations = max_iterations
        # each round starts where the last ended, and below a relative cost change of 1e-6
        # Ceres only crawls: the poses no longer move (README "A 1.5 mm DEM")
        opts.ceres.solver_options.function_tolerance = 1e-6
        opts.ceres.solver_options.parameter_tolerance = 1e-10
        opts.ceres.solver_options.num_threads = 1
        for k, v in (solver_options or {}).items():
            setattr(opts.ceres.solver_options, k, v)
        cfg = pycolmap.BundleAdjustmentConfig()
        for i in range(F):
            cfg.add_image(i + 1)
        for k in range(len(cameras)):
            cfg.set_constant_cam_intrinsics(k + 1)
        if use_priors:
            priors = []
            for i in range(F):
                pr = pycolmap.PosePrior()
                pr.corr_data_id = rec.image(i + 1).data_id
                pr.position = C_prior[i]
                pr.position_covariance = np.eye(3) * sigma_C**2
                pr.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
                priors.append(pr)
            popts = pycolmap.PosePriorBundleAdjustmentOptions()
            ba = pycolmap.create_pose_prior_ceres_bundle_adjuster(opts, popts, cfg, priors, rec)
        else:
            # gauge: one station held; the rig's constant baselines fix the scale. The datum
            # itself comes from the fit to the nominal poses below.
            cfg.set_constant_rig_from_world_pose(int(gauge_station) + 1)
            ba = pycolmap.create_default_ceres_bundle_adjuster(opts, cfg, rec)
        summary = ba.solve()
        usable = bool(summary.is_solution_usable())
        report.append(f"round {rnd}: {summary.brief_report()}")
        for s in stations:
            rig_from_world = rec.frame(int(s) + 1).rig_from_world
            if rig_from_world is None:
                raise RuntimeError(f"station {s}: the adjustment lost its rig pose")
            Rm = rig_from_world.matrix()
            rig_R[s], rig_t[s] = Rm[:, :3].copy(), Rm[:, 3].copy()
        for p, pid in pid_of.items():
            X[p] = rec.point3D(pid).xyz
        for i in range(F):
            R_cur[i], C_cur[i] = _pose(rec.image(i + 1).cam_from_world())
        res = _residuals(cameras, fc, R_cur, C_cur, X, op, of, xy)
        in_track = np.isin(op, list(pid_of.keys()))
        r = np.linalg.norm(res, axis=1)
        sig = (
            np.median(r[used & in_track]) / np.sqrt(np.log(4.0)) if (used & in_track).any() else 1.0
        )
        # Rayleigh median -> sigma per coordinate; the threshold at least min_reject_px, so
        # that good points survive, and no more: matches hurt by occlusion or non-affine
        # relief sit at 0.1-1 px, far above the 0.01-0.03 px of good ones: a floor of 1 px
        # would keep them at full weight
        inlier = (
            used
            & in_track
            & (r <= max(reject_sigma * sig, min_reject_px) if rnd < rounds - 1 else used & in_track)
        )
        loss_scale = max(3.0 * sig, 0.02)
        if rnd == rounds - 1 and covariance and usable:
            cov_out = _covariances(ba, rec, F, R_cur)
    if datum:
        # rigid: the residuals do not change
        R_cur, C_cur, X = _datum(
            fs, R_cur, C_cur, X, R_prior, C_prior, sigma_C, np.radians(sigma_R_deg)
        )
    res = _residuals(cameras, fc, R_cur, C_cur, X, op, of, xy)
    kept = inlier
    r2 = (res[kept] ** 2).sum(1)
    rms = float(np.sqrt(r2.mean() / 2)) if kept.any() else np.inf
    frms = np.full(F, np.inf)
    fpts = np.bincount(of[kept], minlength=F)
    for i in range(F):
        m = kept & (of == i)
        if m.any():
            frms[i] = float(np.sqrt((res[m] ** 2).sum(1).mean() / 2))
    return BundleResult(
        R_cur, C_cur, X, res, kept, rms, frms, fpts, cov_out, usable, "\n".join(report)
    )


def pose_covariance(
    cam: CameraModel, R: np.ndarray, C: np.ndarray, X: np.ndarray, sigma_px: float
) -> np.ndarray:
    """6x6 covariance (rotation vector rad, left perturbation R = exp([w]) R; centre m) of
    one camera's pose from its observed tie points X (N, 3), the points held fixed: the
    inverse of J^T J / sigma_px^2, J by central differences. Optimistic (the points' own
    uncertainty and the datum are not in it); NaN when fewer than 3 points."""
    X = np.asarray(X, np.float64).reshape(-1, 3)
    if len(X) < 3:
        return np.full((6, 6), np.nan)
    h = np.r_[np.full(3, 1e-6), np.full(3, 1e-6)]
    J = np.zeros((2 * len(X), 6))
    for k in range(6):
        cols = []
        for sgn in (1.0, -1.0):
            d = np.zeros(6)
            d[k] = sgn * h[k]
            Rk = cv2.Rodrigues(d[:3])[0] @ R
            Ck = C + d[3:]
            uv, _ = cv2.projectPoints(X, cv2.Rodrigues(Rk)[0], -Rk @ Ck, cam.K, cam.dist)
            cols.append(uv.reshape(-1))
        J[:, k] = (cols[0] - cols[1]) / (2 * h[k])
    N = J.T @ J / max(sigma_px, 1e-6) ** 2
    try:
        return np.linalg.inv(N)
    except np.linalg.LinAlgError:
        return np.full((6, 6), np.nan)


def _residuals(cameras, fc, R, C, X, op, of, xy):
    res = np.zeros_like(xy)
    for i in range(len(fc)):
        m = of == i
        if not m.any():
            continue
        cam = cameras[fc[i]]
        rvec = cv2.Rodrigues(R[i])[0]
        uv, _ = cv2.projectPoints(X[op[m]], rvec, -R[i] @ C[i], cam.K, cam.dist)
        res[m] = uv.reshape(-1, 2) - xy[m]
    return res


def _covariances(ba, rec, F, R):
    out = np.full((F, 6, 6), np.nan)
    try:
        cov = pycolmap.estimate_ba_covariance(pycolmap.BACovarianceOptions(), rec, ba)
    except Exception as e:  # the estimate is a bonus: poses stand without it
        import logging

        logging.getLogger("orientation").warning("covariance estimation failed: %s", e)
        return out
    if cov is None:
        return out
    for i in range(F):
        try:
            c = cov.get_cam_cov_from_world(i + 1)
        except Exception:
            continue
        if c is None:
            continue
        c = np.asarray(c)
        if c.shape != (6, 6):
            continue
        # cam_from_world (rotation tangent, t) -> (rotation vector, C = -R^T t)
        t = rec.image(i + 1).cam_from_world().translation
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        J = np.zeros((6, 6))
        J[:3, :3] = np.eye(3)
        J[3:, :3] = -R[i].T @ tx
        J[3:, 3:] = -R[i].T
        out[i] = J @ c @ J.T
    return out


def _datum(fs, R, C, X, R_prior, C_prior, sigma_C, sigma_R):
    """Rigid transform (Q, d), X' = Q X + d, best fitting the frames to their priors."""
    from scipy.optimize import least_squares

    c0 = C.mean(0)

    def apply(p):
        Q = cv2.Rodrigues(p[:3])[0]
        return Q, c0 + p[3:] - Q @ c0

    def res(p):
        Q, d = apply(p)
        rc = ((C @ Q.T + d) - C_prior).ravel() / sigma_C
        rr = []
        for s in np.unique(fs):
            i = np.flatnonzero(fs == s)[0]
            # one rotation residual per station: the rig moves as one
            rr.append(cv2.Rodrigues(R[i] @ Q.T @ R_prior[i].T)[0].ravel() / sigma_R)
        return np.concatenate([rc, np.concatenate(rr)])

    sol = least_squares(res, np.zeros(6), x_scale=np.r_[np.full(3, sigma_R), np.full(3, sigma_C)])
    Q, d = apply(sol.x)
    return R @ Q.T, C @ Q.T + d, X @ Q.T + d
