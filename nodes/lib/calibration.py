"""The rig calibration: each camera's intrinsics and its pose on the beam.

File format (JSON, written by ``save_calibration``, read by ``load_calibration``)::

    {"format": "regolab-calibration", "version": 1,
     "cameras": [{"name": "cam0", "width": 1360, "height": 1024,
                  "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
                  "dist": [k1, k2, p1, p2, k3],
                  "R_beam": 3x3, "C_beam": [x, y, z],
                  "serial": "21345678"}, ...]}

Conventions (OpenCV's): ``K`` and ``dist`` are for the full-resolution sensor, pixel
centres at integer coordinates, ``dist`` in OpenCV's order. ``R_beam`` rotates beam-frame
vectors into the camera frame (x right, y down, z forward); ``C_beam`` is the camera centre
in the beam frame in metres. ``serial`` (optional) is the camera's serial number (or its
user-defined name): the ``genicam`` camera backend opens each camera by it. The beam frame is
the bin frame shifted along x by the axis position: a camera's nominal pose at axis position
``x`` is ``R = R_beam`` and ``C = C_beam + (x, 0, 0)``.

The processing matches at half resolution, the gray image being the 2x2 mean of each
RGGB cell: half-resolution pixel (u, v) is centred on full-resolution (2u + 0.5, 2v + 0.5).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nodes.lib.jsondoc import read_document
from nodes.runtime.atomic import write_text


class CalibrationError(ValueError):
    """A calibration file is missing, unreadable or malformed; the message names it."""


@dataclass(frozen=True)
class CameraModel:
    name: str
    width: int
    height: int
    K: np.ndarray  # 3x3, pixels
    dist: np.ndarray  # (5,) k1 k2 p1 p2 k3
    R_beam: np.ndarray  # 3x3 beam -> camera
    C_beam: np.ndarray  # (3,) metres, beam frame
    serial: str = ""  # of the real camera; "" when none is known (simulation)

    def half(self) -> CameraModel:
        """The same camera at half resolution (2x2 binning of the Bayer cells)."""
        K = self.K.copy()
        K[0, 0] /= 2.0
        K[1, 1] /= 2.0
        K[0, 2] = (K[0, 2] + 0.5) / 2.0 - 0.5
        K[1, 2] = (K[1, 2] + 0.5) / 2.0 - 0.5
        return CameraModel(
            self.name,
            self.width // 2,
            self.height // 2,
            K,
            self.dist.copy(),
            self.R_beam.copy(),
            self.C_beam.copy(),
            self.serial,
        )

    def for_image(self, shape: tuple[int, ...]) -> CameraModel:
        """The model of this camera's images of ``shape`` (rows, cols): full resolution
        (``nodes.lib.debayer.full_gray8``) or half (``half_gray8``); ``ValueError`` for any
        other size."""
        if tuple(shape[:2]) == (self.height, self.width):
            return self
        if tuple(shape[:2]) == (self.height // 2, self.width // 2):
            return self.half()
        raise ValueError(
            f"camera {self.name}: an image of {tuple(shape[:2])} is neither full resolution "
            f"{(self.height, self.width)} nor half {(self.height // 2, self.width // 2)}"
        )

    def nominal_pose(self, x_axis: float) -> tuple[np.ndarray, np.ndarray]:
        """Pose (R bin->camera, C in bin frame) at beam axis position ``x_axis`` metres."""
        return self.R_beam.copy(), self.C_beam + np.array([x_axis, 0.0, 0.0])


@dataclass(frozen=True)
class Rig:
    cameras: list[CameraModel] = field(default_factory=list)

    def camera(self, name: str) -> CameraModel:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise CalibrationError(
            f"no camera named {name!r} in the calibration (has {[c.name for c in self.cameras]})"
        )

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]


def project(
    K: np.ndarray, dist: np.ndarray, R: np.ndarray, C: np.ndarray, X: np.ndarray
) -> np.ndarray:
    """Project bin-frame points ``X`` (N, 3) metres to pixels (N, 2) with OpenCV's model."""
    import cv2

    X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
    rvec, _ = cv2.Rodrigues(np.asarray(R, dtype=np.float64))
    tvec = -np.asarray(R, dtype=np.float64) @ np.asarray(C, dtype=np.float64)
    uv, _ = cv2.projectPoints(
        X, rvec, tvec, np.asarray(K, np.float64), np.asarray(dist, np.float64)
    )
    return uv.reshape(-1, 2)


def _matrix(entry: dict, key: str, shape: tuple[int, ...], where: str) -> np.ndarray:
    if key not in entry:
        raise CalibrationError(f"{where}: missing key {key!r}")
    try:
        a = np.asarray(entry[key], dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise CalibrationError(f"{where}: {key!r} is not numeric ({e})") from None
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise CalibrationError(f"{where}: {key!r} must be finite with shape {shape}, got {a.shape}")
    return a


def load_calibration(path: str | os.PathLike) -> Rig:
    """Read a rig calibration file; raises ``CalibrationError`` naming the file and key."""
    path = Path(path)
    doc = read_document(path, "calibration file", CalibrationError, "regolab-calibration", 1)
    cams = doc.get("cameras")
    if not isinstance(cams, list) or not cams:
        raise CalibrationError(f"{path}: 'cameras' must be a non-empty list")
    out = []
    for i, c in enumerate(cams):
        where = f"{path}: cameras[{i}]"
        if not isinstance(c, dict) or not isinstance(c.get("name"), str):
            raise CalibrationError(f"{where}: missing 'name'")
        for k in ("width", "height"):
            if not isinstance(c.get(k), int) or c[k] <= 0:
                raise CalibrationError(f"{where}: {k!r} must be a positive integer")
        R = _matrix(c, "R_beam", (3, 3), where)
        if not isinstance(c.get("serial", ""), str):
            raise CalibrationError(f"{where}: 'serial' must be a string, got {c['serial']!r}")
        if abs(np.linalg.det(R) - 1.0) > 1e-6 or np.abs(R @ R.T - np.eye(3)).max() > 1e-6:
            raise CalibrationError(f"{where}: 'R_beam' is not a rotation")
        out.append(
            CameraModel(
                c["name"],
                c["width"],
                c["height"],
                _matrix(c, "K", (3, 3), where),
                _matrix(c, "dist", (5,), where),
                R,
                _matrix(c, "C_beam", (3,), where),
                c.get("serial", ""),
            )
        )
    return Rig(out)


def save_calibration(rig: Rig, path: str | os.PathLike) -> None:
    """Write ``rig`` to ``path`` atomically (temporary name, then rename)."""
    path = Path(path)
    doc = {
        "format": "regolab-calibration",
        "version": 1,
        "cameras": [
            {
                "name": c.name,
                "width": c.width,
                "height": c.height,
                "K": c.K.tolist(),
                "dist": c.dist.tolist(),
                "R_beam": c.R_beam.tolist(),
                "C_beam": c.C_beam.tolist(),
                **({"serial": c.serial} if c.serial else {}),
            }
            for c in rig.cameras
        ],
    }
    write_text(path, json.dumps(doc, indent=1))
