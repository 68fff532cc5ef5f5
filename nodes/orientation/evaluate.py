"""Pose errors against a reference: before and after the best similarity alignment."""

from __future__ import annotations

import cv2
import numpy as np


def umeyama(
    src: np.ndarray, dst: np.ndarray, scale: bool = True
) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, Q, d) minimising sum |s Q src + d - dst|^2 (Umeyama 1991); (N, 3) each."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"umeyama needs two (N>=3, 3) point sets, got {src.shape} and {dst.shape}")
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    Q = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (a**2).sum(1).mean()) if scale else 1.0
    return s, Q, md - s * Q @ ms


def rotation_errors_deg(R_est: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
    """(F,) angle of R_est R_ref^T in degrees for (F, 3, 3) stacks."""
    return np.array(
        [
            np.degrees(np.linalg.norm(cv2.Rodrigues(a @ b.T)[0]))
            for a, b in zip(np.asarray(R_est), np.asarray(R_ref), strict=True)
        ]
    )


def pose_errors(R_est, C_est, R_ref, C_ref) -> dict:
    """RMS rotation (deg) and centre (mm) errors, raw and after the similarity that best
    aligns the estimated centres with the reference ones; per-frame arrays included."""
    R_est, C_est = np.asarray(R_est, np.float64), np.asarray(C_est, np.float64)
    R_ref, C_ref = np.asarray(R_ref, np.float64), np.asarray(C_ref, np.float64)
    rot = rotation_errors_deg(R_est, R_ref)
    cen = np.linalg.norm(C_est - C_ref, axis=1) * 1000
    s, Q, d = umeyama(C_est, C_ref)
    C_al = s * C_est @ Q.T + d
    R_al = R_est @ Q.T
    rot_al = rotation_errors_deg(R_al, R_ref)
    cen_al = np.linalg.norm(C_al - C_ref, axis=1) * 1000
    rms = lambda a: float(np.sqrt(np.mean(np.square(a))))  # noqa: E731
    return {
        "rot_rms_deg": rms(rot),
        "centre_rms_mm": rms(cen),
        "rot_rms_deg_aligned": rms(rot_al),
        "centre_rms_mm_aligned": rms(cen_al),
        "scale": s,
        "rot_deg": rot,
        "centre_mm": cen,
        "rot_deg_aligned": rot_al,
        "centre_mm_aligned": cen_al,
    }
