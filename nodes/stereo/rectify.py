"""Epipolar rectification of an along-track pair, and its disparity range from the geometry.

Both rectified cameras share one rotation ``R`` (bin -> rectified camera) whose x axis is
the baseline, from the left (reference) camera centre to the right one, so that a scene
point at left column x appears at right column x - d with d = f B / Z > 0, on the same row.
Its z axis is the two cameras' mean viewing direction made orthogonal to the baseline.
This is Fusiello's construction; cv2.stereoRectify is not used because it keeps the
images' own x axes and returns a vertical (row-disparity) pair when, as for the
along-track pairs of this rig, the baseline runs along the image columns. The remap
tables come from cv2.initUndistortRectifyMap (lens distortion removed at the same time).

The disparity search range is that of the terrain heights ``nominal_height +- relief``
(bin frame, z up) seen in the left rectified image, with a margin for pose errors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Rectification:
    K: np.ndarray  # (3, 3) rectified pinhole of both cameras (dist zero), pixels
    R: np.ndarray  # (3, 3) bin -> rectified camera (both)
    C_left: np.ndarray  # (3,) metres, bin frame
    C_right: np.ndarray
    size: tuple[int, int]  # (width, height) of the rectified images
    maps_left: tuple[np.ndarray, np.ndarray]  # cv2.remap tables (CV_16SC2 + CV_16UC1)
    maps_right: tuple[np.ndarray, np.ndarray]

    @property
    def baseline(self) -> float:
        """Distance between the camera centres, metres."""
        return float(np.linalg.norm(self.C_right - self.C_left))

    @property
    def focal(self) -> float:
        return float(self.K[0, 0])

    def apply(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rectified (left, right) images, bilinear; outside the source image 0."""
        return (
            cv2.remap(left, *self.maps_left, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
            cv2.remap(right, *self.maps_right, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
        )

    def footprints(
        self, shape: tuple[int, int], erode_px: int = 4
    ) -> tuple[np.ndarray, np.ndarray]:
        """(left, right) bool masks of the rectified pixels that come from inside the source
        images of ``shape`` (h, w), eroded by ``erode_px`` (a matching window there would
        straddle the black border)."""
        ones = np.full(shape, 255, np.uint8)
        out = []
        for maps in (self.maps_left, self.maps_right):
            m = cv2.remap(ones, *maps, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT) > 0
            if erode_px > 0:
                k = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8)
                m = (
                    cv2.erode(m.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0)
                    > 0
                )
            out.append(m)
        return out[0], out[1]

    def disparity_range(
        self, z_min: float, z_max: float, margin_px: float = 4.0, multiple: int = 16
    ) -> tuple[int, int]:
        """(min_disparity, n_disparities) covering bin-frame heights ``z_min .. z_max``
        metres over the rectified left image, widened by ``margin_px`` on both sides and
        ``n`` rounded up to a multiple of ``multiple`` (stable sizes: buffers are reused)."""
        if not z_max >= z_min:
            raise ValueError(f"disparity_range: z_max {z_max} < z_min {z_min}")
        w, h = self.size
        u, v = np.meshgrid(np.linspace(0, w - 1, 9), np.linspace(0, h - 1, 9))
        rays = np.linalg.inv(self.K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
        rays_bin = self.R.T @ rays  # (3, N) bin-frame directions
        ds = []
        for z in (z_min, z_max):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (z - self.C_left[2]) / rays_bin[2]
            ok = np.isfinite(t) & (t > 0)
            if not ok.any():
                continue
            depth = t[ok] * rays[2, ok]  # z in the rectified camera
            ds.append(self.focal * self.baseline / depth)
        if not ds:
            raise ValueError(
                "disparity_range: the rectified left camera does not see the "
                f"heights {z_min}..{z_max} (cameras looking away from the terrain?)"
            )
        d = np.concatenate(ds)
        lo = int(math.floor(d.min() - margin_px))
        hi = int(math.ceil(d.max() + margin_px))
        n = max(multiple, int(math.ceil((hi - lo + 1) / multiple)) * multiple)
        return lo, n


def _rotation(
    R_left: np.ndarray, R_right: np.ndarray, C_left: np.ndarray, C_right: np.ndarray
) -> np.ndarray:
    b = C_right - C_left
    nb = np.linalg.norm(b)
    if nb < 1e-9:
        raise ValueError("rectify_pair: the two camera centres coincide (no baseline)")
    x = b / nb
    z = R_left[2] + R_right[2]  # optical axes (bin frame) are the rows 2
    z = z - x * (z @ x)
    if np.linalg.norm(z) < 1e-6:
        raise ValueError("rectify_pair: the baseline runs along the viewing direction")
    z /= np.linalg.norm(z)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def rectify_pair(
    K: np.ndarray,
    dist: np.ndarray,
    R_left: np.ndarray,
    C_left: np.ndarray,
    R_right: np.ndarray,
    C_right: np.ndarray,
    size: tuple[int, int],
    K_right: np.ndarray | None = None,
    dist_right: np.ndarray | None = None,
    scale: float = 1.0,
) -> Rectification:
    """Rectification of a pair of cameras (poses: R bin -> camera, C centre in metres).

    K, dist: the (half-resolution) camera model of the left image, OpenCV's conventions;
    K_right, dist_right: the right camera's if it differs. size: (width, height) of the
    input images. The rectified focal length is the mean of the left fx, fy times
    ``scale``; the rectified image frames the whole left image (the reference) and is
    about its size.
    """
    K = np.asarray(K, np.float64)
    dist = np.asarray(dist, np.float64).ravel()
    Kr = K if K_right is None else np.asarray(K_right, np.float64)
    dr = dist if dist_right is None else np.asarray(dist_right, np.float64).ravel()
    R_left, R_right = np.asarray(R_left, np.float64), np.asarray(R_right, np.float64)
    C_left, C_right = (
        np.asarray(C_left, np.float64).ravel(),
        np.asarray(C_right, np.float64).ravel(),
    )
    for name, a, shape in (
        ("K", K, (3, 3)),
        ("K_right", Kr, (3, 3)),
        ("R_left", R_left, (3, 3)),
        ("R_right", R_right, (3, 3)),
        ("C_left", C_left, (3,)),
        ("C_right", C_right, (3,)),
    ):
        if a.shape != shape or not np.all(np.isfinite(a)):
            raise ValueError(
                f"rectify_pair: {name} must be finite with shape {shape}, got {a.shape}"
            )
    w, h = (int(s) for s in size)
    if w <= 0 or h <= 0:
        raise ValueError(f"rectify_pair: bad image size {size}")
    Rn = _rotation(R_left, R_right, C_left, C_right)
    f = 0.5 * (K[0, 0] + K[1, 1]) * scale
    # where the left image's outline lands on the rectified plane: frame it
    t = np.linspace(0.0, 1.0, 33)
    edge = np.concatenate(
        [
            np.stack([t * (w - 1), np.zeros_like(t)], 1),
            np.stack([t * (w - 1), np.full_like(t, h - 1)], 1),
            np.stack([np.zeros_like(t), t * (h - 1)], 1),
            np.stack([np.full_like(t, w - 1), t * (h - 1)], 1),
        ]
    )
    P1 = np.array([[f, 0, 0], [0, f, 0], [0, 0, 1.0]])
    uv = cv2.undistortPoints(edge.reshape(-1, 1, 2), K, dist, R=Rn @ R_left.T, P=P1).reshape(-1, 2)
    lo, hi = uv.min(0), uv.max(0)
    # keep the rectified image about as large as the input (area), centred on the outline
    wr = int(round(min(hi[0] - lo[0] + 1, 1.5 * max(w, h))))
    hr = int(round(min(hi[1] - lo[1] + 1, 1.5 * max(w, h))))
    mid = 0.5 * (lo + hi)
    Kn = np.array([[f, 0, (wr - 1) / 2.0 - mid[0]], [0, f, (hr - 1) / 2.0 - mid[1]], [0, 0, 1.0]])
    ml = cv2.initUndistortRectifyMap(K, dist, Rn @ R_left.T, Kn, (wr, hr), cv2.CV_16SC2)
    mr = cv2.initUndistortRectifyMap(Kr, dr, Rn @ R_right.T, Kn, (wr, hr), cv2.CV_16SC2)
    return Rectification(Kn, Rn, C_left.copy(), C_right.copy(), (wr, hr), ml, mr)
