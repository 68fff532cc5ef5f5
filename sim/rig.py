"""The simulated beam and its cameras: calibration, sensor constants, beam perturbations.

Geometry (bin frame, metres): the cameras hang ``camera_height`` above the sand level, in a
row across the track (along y), each looking straight down with its image rows along the
track: the image x axis points along bin +y and the image y axis along bin +x, so the
sensor's long side (1360 px) spans the bin's width. With f = 1667 px a full-resolution pixel
sees 1.5 mm of sand from 2.5 m, i.e. 3 mm at half resolution. Each camera is mounted with a
small seeded tilt and has its own seeded intrinsics and distortion; the calibration file
records exactly these (the simulation's calibration is perfect).

Per station, the beam comes to rest slightly off: a seeded rigid motion about the beam's
centre (translation ``sigma_t`` metres and rotation ``sigma_r_deg`` degrees per axis, 1
sigma), the same for all cameras of that station.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypedDict

import numpy as np

from nodes.lib.calibration import CameraModel, Rig


#: scale -> (bin length, bin width, cameras, sensor width, height, extra stations at each end)
class Scale(TypedDict):
    bin_length: float  # m
    bin_width: float  # m
    n_cameras: int
    width: int  # px, full resolution
    height: int  # px
    extra: int  # stations beyond each end of the bin (make_plan's extra_stations)


SCALES: dict[str, Scale] = {
    "small": Scale(bin_length=1.2, bin_width=1.0, n_cameras=2, width=640, height=480, extra=0),
    "medium": Scale(bin_length=3.0, bin_width=3.0, n_cameras=3, width=1360, height=1024, extra=2),
    "full": Scale(bin_length=6.0, bin_width=5.0, n_cameras=5, width=1360, height=1024, extra=2),
}


@dataclass(frozen=True)
class SensorModel:
    """Constants of the Bayer sensor and its lens, per camera (seeded differences)."""

    exposure_us: float
    gain: float
    vignetting: float  # relative fall-off at the image corner beyond cos^4
    full_well_e: float = 12000.0
    read_noise_e: float = 6.0
    black_level_dn: float = 3.0
    rggb: tuple = (1.06, 1.0, 1.0, 0.82)  # channel responses of the gravel-sand (R, G, G, B)


def rotation_from_euler(rx: float, ry: float, rz: float) -> np.ndarray:
    """Rotation matrix Rz @ Ry @ Rx from angles in radians."""
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


#: beam -> camera for a camera looking straight down, image x along bin +y, image y along +x
R_NADIR = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def make_rig(
    scale: str = "full",
    seed: int = 0,
    camera_height: float = 2.5,
    sand_level: float = 0.0,
    gsd_half: float = 0.003,
    overlap_across: float = 0.5,
    n_cameras: int | None = None,
) -> tuple[Rig, list[SensorModel]]:
    """The rig calibration and sensor constants for ``scale`` ("small" | "medium" | "full").

    Cameras are spaced across the bin so that neighbouring footprints on the sand overlap by
    ``overlap_across`` and the row is centred on the bin's width. Returns (Rig, sensors).
    """
    if scale not in SCALES:
        raise ValueError(f"scale must be one of {sorted(SCALES)}, got {scale!r}")
    sp = SCALES[scale]
    n = n_cameras or sp["n_cameras"]
    w, h = sp["width"], sp["height"]
    rng = np.random.default_rng([seed, 31337])
    f = camera_height / (gsd_half / 2.0)
    cams, sensors = [], []
    for i in range(n):
        fx = f * (1.0 + rng.normal(0, 0.004))
        fy = fx * (1.0 + rng.normal(0, 0.0005))
        cx = (w - 1) / 2.0 + rng.normal(0, 4.0)
        cy = (h - 1) / 2.0 + rng.normal(0, 4.0)
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        dist = np.array(
            [
                rng.normal(-0.08, 0.01),
                rng.normal(0.06, 0.01),
                rng.normal(0, 2e-4),
                rng.normal(0, 2e-4),
                0.0,
            ]
        )
        tilt = rotation_from_euler(*np.deg2rad(rng.normal(0, 0.4, 3)))
        R_beam = tilt @ R_NADIR
        C_beam = np.array(
            [
                rng.normal(0, 0.002),
                rng.normal(0, 0.002),
                sand_level + camera_height + rng.normal(0, 0.002),
            ]
        )
        cams.append(CameraModel(f"cam{i}", w, h, K, dist, R_beam, C_beam))
        sensors.append(
            SensorModel(
                exposure_us=float(8000.0 * (1 + rng.normal(0, 0.06))),
                gain=float(1.0 + rng.normal(0, 0.05)),
                vignetting=float(rng.uniform(0.15, 0.3)),
            )
        )
    # space the row by the narrowest real footprint (distortion included) for the overlap
    from nodes.lib.scan_plan import camera_footprint, inner_interval

    widths = []
    for c in cams:
        R, C = c.nominal_pose(0.0)
        lo, hi = inner_interval(
            camera_footprint(c.K, c.dist, R, C, c.width, c.height, sand_level), 1
        )
        widths.append(hi - lo)
    spacing = min(widths) * (1.0 - overlap_across)
    y_c = sp["bin_width"] / 2.0 + (np.arange(n) - (n - 1) / 2.0) * spacing
    cams = [
        CameraModel(
            c.name,
            c.width,
            c.height,
            c.K,
            c.dist,
            c.R_beam,
            c.C_beam + np.array([0.0, y_c[i], 0.0]),
        )
        for i, c in enumerate(cams)
    ]
    return Rig(cams), sensors


@dataclass(frozen=True)
class BeamPerturbation:
    """Rigid error of the beam at one station: bin-frame translation and rotation about
    the pivot (the beam's centre at camera height)."""

    t: np.ndarray  # (3,) metres
    R: np.ndarray  # (3, 3)
    pivot: np.ndarray  # (3,) beam frame

    def apply(
        self, cam: CameraModel, x_axis: float, skew_rad: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """True (R bin->camera, C) of ``cam`` with the beam at axis position ``x_axis``."""
        Rp = self.R @ rotation_from_euler(0.0, 0.0, skew_rad)
        C = np.array([x_axis, 0.0, 0.0]) + self.pivot + self.t + Rp @ (cam.C_beam - self.pivot)
        return cam.R_beam @ Rp.T, C


def make_perturbations(
    n_stations: int, rig: Rig, seed: int, sigma_t: float = 0.002, sigma_r_deg: float = 0.02
) -> list[BeamPerturbation]:
    """One seeded ``BeamPerturbation`` per station (normal, independent per axis)."""
    rng = np.random.default_rng([seed, 4242])
    C = np.array([c.C_beam for c in rig.cameras])
    pivot = np.array([0.0, C[:, 1].mean(), C[:, 2].mean()])
    out = []
    for _ in range(n_stations):
        t = rng.normal(0, sigma_t, 3)
        R = rotation_from_euler(*np.deg2rad(rng.normal(0, sigma_r_deg, 3)))
        out.append(BeamPerturbation(t, R, pivot))
    return out
