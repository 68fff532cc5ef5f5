"""A textured plane z = 0 seen by down-looking pinhole cameras: exact images and depths."""

from __future__ import annotations

import cv2
import numpy as np

W, H = 320, 240
K = np.array([[400.0, 0, 159.5], [0, 400.0, 119.5], [0, 0, 1]])
TEX_RES = 0.004  # metres per texel
TEX_X0, TEX_Y0 = -1.4, -1.4  # texture origin on the plane (3.2 m square)


def rot(rx, ry, rz):
    return cv2.Rodrigues(np.array([rx, ry, rz], np.float64))[0]


def down_camera(x: float, along_image_y: bool = False, tilt=(0.0, 0.0, 0.0)):
    """(R bin -> camera, C) of a camera 2.5 m above the plane at bin x = ``x``; its image x
    axis along bin x (or, ``along_image_y``, along bin y), slightly rotated by ``tilt`` rad."""
    if along_image_y:
        R0 = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])
    else:
        R0 = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])
    return rot(*tilt) @ R0, np.array([x, 0.1, 2.5])


def texture(seed: int = 0, n: int = 800) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.normal(0, 1, (n, n)).astype(np.float32), (0, 0), 1.2)
    t = (noise - noise.mean()) / noise.std()
    return np.clip(128 + 45 * t, 0, 255).astype(np.uint8)


def render(
    tex: np.ndarray, R: np.ndarray, C: np.ndarray, K_: np.ndarray = K, size=(W, H)
) -> np.ndarray:
    """The image of the textured plane (bilinear, plane-induced homography)."""
    P0 = np.array([TEX_X0, TEX_Y0, 0.0])
    Hm = K_ @ np.column_stack([R[:, 0] * TEX_RES, R[:, 1] * TEX_RES, R @ (P0 - C)])
    return cv2.warpPerspective(tex, Hm, size, flags=cv2.INTER_LINEAR)


def plane_depth(K_: np.ndarray, R: np.ndarray, C: np.ndarray, size) -> np.ndarray:
    """z-depth (metres) of the plane z = 0 at each pixel centre of a pinhole camera."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.linalg.inv(K_) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    d_bin = R.T @ rays
    t = -C[2] / d_bin[2]
    return (t * rays[2]).reshape(h, w).astype(np.float32)
