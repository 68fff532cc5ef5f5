"""The lander camera: a pinhole with OpenCV distortion, and poses that look at a point.

Pose convention (as everywhere in regolab): ``R`` rotates scene-frame vectors into the
camera frame (x right, y down, z forward), ``C`` is the camera centre in the scene frame
(see ``scene``: x east, y north of the tiles' CRS, z up, metres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass(frozen=True)
class PinholeCamera:
    width: int
    height: int
    K: np.ndarray  # 3x3 pixels, pixel centres at integers
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))  # k1 k2 p1 p2 k3
    _rays: list = field(default_factory=list, repr=False, compare=False)

    @classmethod
    def from_fov(
        cls,
        width: int = 1024,
        height: int = 1024,
        fov_deg: float = 50.0,
        dist=(0.0, 0.0, 0.0, 0.0, 0.0),
    ) -> PinholeCamera:
        """Square pixels, principal point at the centre, ``fov_deg`` across the width."""
        if width < 2 or height < 2 or not (1.0 <= fov_deg <= 170.0):
            raise ValueError(
                f"camera needs width, height >= 2 and 1 <= fov <= 170 deg "
                f"(got {width}x{height}, {fov_deg})"
            )
        f = 0.5 * width / math.tan(math.radians(fov_deg) / 2.0)
        K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
        d = np.asarray(dist, dtype=np.float64).reshape(-1)
        if d.shape != (5,):
            raise ValueError(f"dist must have 5 coefficients (k1 k2 p1 p2 k3), got {d.shape}")
        return cls(int(width), int(height), K, d)

    @property
    def pixel_angle(self) -> float:
        """Angle of one pixel at the centre, radians."""
        return 1.0 / float(self.K[0, 0])

    def rays(self) -> np.ndarray:
        """(H, W, 3) float32 unit directions of the pixel centres, camera frame."""
        if not self._rays:
            u, v = np.meshgrid(
                np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64)
            )
            pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
            crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-10)
            xy = cv2.undistortPoints(pts, self.K, self.dist, criteria=crit).reshape(-1, 2)
            d = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            self._rays.append(
                np.ascontiguousarray(d.reshape(self.height, self.width, 3), dtype=np.float32)
            )
        return self._rays[0]

    def project(self, R: np.ndarray, C: np.ndarray, X: np.ndarray) -> np.ndarray:
        """Scene points (N, 3) -> pixels (N, 2) with the distortion."""
        from nodes.lib.calibration import project

        return project(self.K, self.dist, R, C, X)


def look_at(C, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Rotation scene -> camera for a camera at ``C`` whose axis points at ``target``.

    ``up`` is the scene direction that should point to the top of the image (north by
    default); it may not be parallel to the line of sight.
    """
    C = np.asarray(C, float)
    z = np.asarray(target, float) - C
    n = np.linalg.norm(z)
    if n == 0:
        raise ValueError("look_at: target equals the camera centre")
    z /= n
    up = np.asarray(up, float)
    yv = up - (up @ z) * z
    if np.linalg.norm(yv) < 1e-9:
        raise ValueError("look_at: 'up' is parallel to the line of sight")
    y = -yv / np.linalg.norm(yv)
    x = np.cross(y, z)
    return np.stack([x, y, z])
