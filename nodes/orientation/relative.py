"""Relative orientation of a calibrated pair: five-point RANSAC, the model chosen by GRIC.

The minimal solvers are OpenCV's (``findEssentialMat``, Nistér's five-point algorithm, and
``findHomography``), both inside USAC with MAGSAC++ scoring. Which model explains the pair
is decided by Torr's Geometric Robust Information Criterion (Torr 1998):

    GRIC = sum_i rho(e_i^2 / sigma^2) + lambda1 d n + lambda2 k,
    rho(x) = min(x, lambda3 (r - d)),  lambda1 = ln r,  lambda2 = ln(r n),  lambda3 = 2,

with r = 4 (two image points per correspondence), d the dimension of the model's variety
(3 for E, 2 for H), k its number of parameters (5 for E, 8 for H) and e the Sampson
distance (E) or half the symmetric transfer distance (H) in pixels. A plane (terrain model 1)
or a pure rotation is explained by H with fewer parameters, which GRIC prefers; then the
baseline direction is not observable from the pair and the pair is used only to reject
false matches.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class RelativeOrientation:
    model: str  # "E" or "H" (the one GRIC chose), "" when the pair failed
    inliers: np.ndarray  # (N,) bool, inliers of the chosen model
    R: np.ndarray | None  # 3x3 rotation camera 1 -> camera 2 (from E; from H if a nominal is given)
    t: np.ndarray | None  # (3,) unit baseline, x2 ~ R x1 + t
    E: np.ndarray | None
    H: np.ndarray | None
    gric_E: float
    gric_H: float
    n_inliers_E: int
    n_inliers_H: int


def gric(e2: np.ndarray, sigma: float, d: int, k: int, r: int = 4) -> float:
    """Torr's GRIC of squared residuals ``e2`` (pixels^2) for a model of variety dimension
    ``d`` and ``k`` parameters on data of dimension ``r``; noise std ``sigma`` pixels."""
    e2 = np.asarray(e2, dtype=np.float64)
    n = e2.size
    rho = np.minimum(e2 / sigma**2, 2.0 * (r - d))
    return float(rho.sum() + np.log(r) * d * n + np.log(r * n) * k)


def sampson_E(E: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Squared Sampson distances (normalised units^2) of pairs x1, x2 (N, 2) to x2^T E x1 = 0."""
    h1 = np.column_stack([x1, np.ones(len(x1))])
    h2 = np.column_stack([x2, np.ones(len(x2))])
    Ex1 = h1 @ E.T
    Etx2 = h2 @ E
    num = np.einsum("ij,ij->i", h2, Ex1) ** 2
    return num / (Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2 + 1e-300)


def transfer_H(H: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Mean squared symmetric transfer distance (normalised units^2) of x1, x2 (N, 2) under H."""

    def tr(M, x):
        p = np.column_stack([x, np.ones(len(x))]) @ M.T
        return p[:, :2] / p[:, 2:]

    d1 = ((tr(H, x1) - x2) ** 2).sum(1)
    d2 = ((tr(np.linalg.inv(H), x2) - x1) ** 2).sum(1)
    return 0.5 * (d1 + d2)


def relative_orientation(
    x1: np.ndarray,
    x2: np.ndarray,
    focal_px: float,
    sigma_px: float = 0.1,
    threshold_px: float = 1.0,
    R_nominal: np.ndarray | None = None,
    t_nominal: np.ndarray | None = None,
    seed: int = 0,
) -> RelativeOrientation:
    """Relative orientation of a calibrated pair from normalised image coordinates.

    x1, x2: (N, 2) undistorted normalised coordinates (K^-1 x) of corresponding points,
    N >= 8. focal_px: the focal length in pixels that converts residuals to pixels.
    sigma_px: matching noise std in pixels (GRIC's sigma). threshold_px: MAGSAC's
    inlier threshold. R_nominal, t_nominal: the expected relative pose (x2 ~ R x1 + t),
    used to pick among the decompositions of H. Returns the model chosen by GRIC with its
    inliers; R, t are None when H was chosen and no nominal pose was given.
    """
    x1 = np.asarray(x1, np.float64)
    x2 = np.asarray(x2, np.float64)
    if x1.shape != x2.shape or x1.ndim != 2 or x1.shape[1] != 2:
        raise ValueError(f"x1 and x2 must both have shape (N, 2), got {x1.shape} and {x2.shape}")
    if focal_px <= 0:
        raise ValueError(f"focal_px must be positive, got {focal_px}")
    n = len(x1)
    empty = RelativeOrientation("", np.zeros(n, bool), None, None, None, None, np.inf, np.inf, 0, 0)
    if n < 8:
        return empty
    cv2.setRNGSeed(seed)
    thr = threshold_px / focal_px
    E, mE = cv2.findEssentialMat(
        x1, x2, np.eye(3), method=cv2.USAC_MAGSAC, prob=0.99999, threshold=thr, maxIters=10000
    )
    H, mH = cv2.findHomography(x1, x2, cv2.USAC_MAGSAC, thr, maxIters=10000, confidence=0.99999)
    if E is not None and E.shape != (3, 3):
        E = E[:3]  # several solutions: the first is the best scored
    if E is not None and mE is not None and mE.sum() >= 8:
        E, mE = _refine_E(E, x1, x2, mE.ravel().astype(bool), thr)
    if H is not None and mH is not None and mH.sum() >= 8:
        # least-squares polish on the inliers, then the inliers of the polished model
        H2, _ = cv2.findHomography(x1[mH.ravel() > 0], x2[mH.ravel() > 0], 0)
        if H2 is not None:
            H = H2
            mH = (transfer_H(H, x1, x2) < thr**2).astype(np.uint8)
    gE = gH = np.inf
    f2 = focal_px**2
    if E is not None:
        gE = gric(sampson_E(E, x1, x2) * f2, sigma_px, d=3, k=5)
    if H is not None:
        # the symmetric transfer distance counts the noise of both images twice; half of it
        # approximates the distance to H's variety in the joint image space
        gH = gric(0.5 * transfer_H(H, x1, x2) * f2, sigma_px, d=2, k=8)
    if not np.isfinite(min(gE, gH)):
        return empty
    inE = mE.ravel().astype(bool) if mE is not None else np.zeros(n, bool)
    inH = mH.ravel().astype(bool) if mH is not None else np.zeros(n, bool)
    R = t = None
    if gE <= gH:
        model, inl = "E", inE
        _, R, tt, mP = cv2.recoverPose(E, x1, x2, np.eye(3), mask=inE.astype(np.uint8).copy())
        t = tt.ravel()
    else:
        model, inl = "H", inH
        if R_nominal is not None:
            R, t = _pick_homography_pose(H, R_nominal, t_nominal)
    return RelativeOrientation(model, inl, R, t, E, H, gE, gH, int(inE.sum()), int(inH.sum()))


def _refine_E(E, x1, x2, inl, thr):
    """Minimise the Sampson error of the inliers over (R, t) on the essential manifold."""
    from scipy.optimize import least_squares

    _, R0, t0, _ = cv2.recoverPose(E, x1[inl], x2[inl], np.eye(3))
    t0 = t0.ravel()
    # t on the unit sphere: two tangent coordinates around t0
    b1 = np.cross(t0, [1.0, 0, 0] if abs(t0[0]) < 0.9 else [0, 1.0, 0])
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(t0, b1)

    def make(p):
        R = cv2.Rodrigues(p[:3])[0] @ R0
        t = t0 + p[3] * b1 + p[4] * b2
        t /= np.linalg.norm(t)
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        return tx @ R

    def res(p):
        return np.sqrt(sampson_E(make(p), x1[inl], x2[inl]))

    sol = least_squares(res, np.zeros(5), loss="huber", f_scale=thr / 3, x_scale=thr)
    E2 = make(sol.x)
    return E2, (sampson_E(E2, x1, x2) < thr**2).astype(np.uint8)


def _pick_homography_pose(H, R_nominal, t_nominal):
    _, Rs, ts, _ = cv2.decomposeHomographyMat(H, np.eye(3))
    best, err = None, np.inf
    for R, tt in zip(Rs, ts, strict=True):
        e = np.linalg.norm(cv2.Rodrigues(R @ np.asarray(R_nominal).T)[0])
        if t_nominal is not None:
            tn = np.asarray(t_nominal, float)
            tu = tt.ravel() / (np.linalg.norm(tt) + 1e-300)
            e += 1.0 - float(tu @ tn / (np.linalg.norm(tn) + 1e-300))
        if e < err:
            best, err = (R, tt.ravel() / (np.linalg.norm(tt) + 1e-300)), e
    return best


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees."""
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(np.asarray(R, np.float64))[0])))
